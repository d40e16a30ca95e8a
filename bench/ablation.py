"""The paper's matcher ablation on our data: held-out synthetic objects (never trained on) and LM-O scene 2.

    python bench/ablation.py --out bench/results/ablation [--synthetic 8] [--lmo-objects 1 5 ...]
        [--method gats ...]

Every method localizes the same query frames with GT boxes against the same map per object (XFeat maps built
with mutual-NN pair matching, as the GATs training data; SIFT maps with NN + ratio). Synthetic test objects
are rendered from the "test" seed range of onepose.training.data into OUT/data (skipped when present); LM-O
maps frames 0:200:4 and queries 2:200:4. Per object runs go to OUT/{synthetic,lmo}/..., the tables to
OUT/summary.md and OUT/summary.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import (
    ABLATION_MAPPING,
    LMO_PROTOCOL,
    LMO_SCENE,
    SYNTHETIC_QUERIES,
    default_root,
    lmo_dataset,
    lmo_label,
    lmo_sequences,
    machine_info,
    synthetic_objects,
    write_results,
)

from onepose.core.bundle import load_bundle
from onepose.evaluation.evaluate import EvalConfig, evaluate, parse_method, results_table
from onepose.evaluation.results import EvalResults
from onepose.evaluation.viz import markdown_table
from onepose.readers import list_bop_objects, read_scan

METHODS = ["gats", "avg-attn", "avg-nn", "kmeans-nn", "sift:avg-nn", "2d2d-interval", "2d2d-retrieval"]
LABELS = {
    "gats": "GATs (aggregation + attention)",
    "avg-attn": "Avg + attention, no aggregation",
    "avg-nn": "Avg + NN",
    "kmeans-nn": "K-Means (k=3) + NN",
    "sift:avg-nn": "SIFT + Avg + NN",
    "2d2d-interval": "2D-2D LighterGlue, 5 refs at intervals",
    "2d2d-retrieval": "2D-2D LighterGlue, 5 refs by retrieval",
}


def run(out: Path, map_seq, query, methods: list[str], dataset: dict, bundle_dir: Path | None) -> None:
    """Evaluate the methods not yet in out/results.json, against the bundles of earlier runs when present."""
    path = out / "results.json"
    previous = EvalResults.load(path) if path.is_file() else None
    done = previous.methods if previous else {}
    missing = [m for m in methods if m not in done]
    if not missing:
        print(f"{out}: done already")
        return
    bundles = {}
    for feature in {parse_method(m)[0] for m in missing}:
        # the map an earlier run of this object used, or prebuilt maps of the same mapping config
        for folder in (out / "bundles", bundle_dir):
            if folder is not None and (folder / f"{feature}.safetensors").is_file():
                bundles[feature] = load_bundle(folder / f"{feature}.safetensors")
                break
    t0 = time.perf_counter()
    results = evaluate(
        map_seq,
        query,
        EvalConfig(methods=missing, box="gt", mapping=ABLATION_MAPPING, num_overlays=4),
        out,
        dataset,
        bundles,
    )
    results.methods = {**done, **results.methods}
    results.mapping = {**(previous.mapping if previous else {}), **results.mapping}
    results.save(path)
    (out / "results.md").write_text(results_table(results) + "\n")
    print(f"{out}: {missing} in {time.perf_counter() - t0:.0f} s", flush=True)


def rows_of(folder: Path, methods: list[str], label) -> tuple[list[dict], dict[str, list[dict]]]:
    rows, per_method = [], {m: [] for m in methods}
    for path in sorted(folder.glob("*/results.json")):
        res = EvalResults.load(path)
        for m in methods:
            if m not in res.methods:
                continue
            result = res.methods[m]
            r, t = result.metrics, result.timing_ms
            row = {
                "object": label(path.parent.name),
                "method": m,
                "1cm1deg": r["1cm1deg"],
                "3cm3deg": r["3cm3deg"],
                "5cm5deg": r["5cm5deg"],
                "ADD-0.1d": r["add_0.1d"],
                "match precision": result.match_precision,
                "correct matches": result.median_correct_matches,
                "ms matching": t["matching_p50"],
                "ms total": t["total_p50"],
                "points": res.mapping[parse_method(m)[0]]["points"],
            }
            rows.append(row)
            per_method[m].append(row)
    return rows, per_method


def summarize(out: Path, methods: list[str]) -> tuple[str, dict]:
    columns = [
        "1cm1deg",
        "3cm3deg",
        "5cm5deg",
        "ADD-0.1d",
        "match precision",
        "correct matches",
        "ms matching",
        "ms total",
    ]
    text, summary = [], {"machine": machine_info(), "mean": {}}
    for split, label in (
        ("synthetic", str),
        ("lmo", lambda name: lmo_label(int(name[4:]))),
    ):
        rows, per_method = rows_of(out / split, methods, label)
        if not rows:
            continue
        means = []
        for m, mrows in per_method.items():
            if mrows:
                mean = {
                    c: float(np.mean([r[c] for r in mrows if r[c] is not None] or [np.nan])) for c in columns
                }
                summary["mean"].setdefault(split, {})[m] = {**mean, "objects": len(mrows)}
                means.append({"method": f"{LABELS.get(m, m)} (`{m}`)", "objects": len(mrows), **mean})
        text.append(
            f"## {split}: mean over objects\n\n" + markdown_table(means, ["method", "objects", *columns])
        )
        text.append(
            f"<details><summary>{split}: per object</summary>\n\n"
            + markdown_table(rows, ["object", "method", *columns, "points"])
            + "\n</details>"
        )
    return "\n\n".join(text), summary


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/ablation"))
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects")
    parser.add_argument("--lmo-root", type=Path, default=default_root())
    parser.add_argument(
        "--lmo-objects", type=int, nargs="*", help="default: all of scene 2; pass none to skip: --lmo-objects"
    )
    parser.add_argument(
        "--lmo-bundles",
        type=Path,
        help="folder with obj_XX/bundles/{xfeat,sift}.safetensors built with NN pair matching",
    )
    parser.add_argument("--method", action="append", help=f"default: {' '.join(METHODS)}")
    parser.add_argument("--summary-only", action="store_true")
    parser.add_argument(
        "--note", default="", help="a line for the summary, e.g. the load the machine was under"
    )
    args = parser.parse_args()
    methods = args.method or METHODS
    if not args.summary_only:
        for name, folder in synthetic_objects(args.out / "data", args.synthetic):
            run(
                args.out / "synthetic" / name,
                read_scan(folder / "scan"),
                read_scan(folder / "query"),
                methods,
                {"format": "scan", "object": name},
                None,
            )
        lmo_ok = (args.lmo_root / "test" / f"{LMO_SCENE:06d}").is_dir()
        if not lmo_ok:
            print(
                f"LM-O scene {LMO_SCENE} not found under {args.lmo_root}: "
                "LM-O rows skipped (set ONEPOSE_SHARED_DATA)"
            )
        objects = (
            (list_bop_objects(args.lmo_root, LMO_SCENE) if args.lmo_objects is None else args.lmo_objects)
            if lmo_ok
            else []
        )
        for obj in objects:
            map_seq, query = lmo_sequences(args.lmo_root, obj)
            bundle_dir = args.lmo_bundles / f"obj_{obj:02d}" / "bundles" if args.lmo_bundles else None
            run(
                args.out / "lmo" / f"obj_{obj:02d}",
                map_seq,
                query,
                methods,
                lmo_dataset(obj),
                bundle_dir,
            )
    table, summary = summarize(args.out, methods)
    note = (
        "XFeat maps built with mutual-NN pair matching (as the GATs training data), "
        f"SIFT maps with NN + ratio; synthetic: {SYNTHETIC_QUERIES} query views per object in another scene; "
        f"LM-O: {LMO_PROTOCOL}." + (f"\n\n{args.note}" if args.note else "")
    )
    title = f"Matcher ablation: held-out synthetic objects and LM-O scene {LMO_SCENE} (GT boxes)"
    write_results(args.out, "summary", title, table, summary, summary["machine"], note)
    print(table)


if __name__ == "__main__":
    main()
