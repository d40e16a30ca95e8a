"""The paper's matcher ablation on our data: held-out synthetic objects (never trained on) and LM-O scene 2.

    python bench/ablation.py --out bench/results/ablation [--synthetic 8] [--lmo-objects 1 5 ...] [--method gats ...]

Every method localizes the same query frames with GT boxes against the same map per object (XFeat maps built
with mutual-NN pair matching, as the GATs training data; SIFT maps with NN + ratio). Synthetic test objects
are rendered from the "test" seed range of onepose.training.data into OUT/data (skipped when present); LM-O maps
frames 0:200:4 and queries 2:200:4. Per object runs go to OUT/{synthetic,lmo}/..., the tables to
OUT/summary.md and OUT/summary.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from lmo import NAMES, default_root  # noqa: E402

from onepose.core.bundle import load_bundle
from onepose.evaluation.evaluate import (
    EvalConfig,
    evaluate,
    machine_info,
    parse_method,
    results_table,
)
from onepose.evaluation.viz import markdown_table
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig
from onepose.readers import list_bop_objects, read_bop_scene, read_scan
from onepose.training.data import TrainingDataConfig, object_seed, render_object_scans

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
MAPPING = MappingConfig(pair_matcher=PairMatcherConfig("nn"))
SYNTHETIC_QUERIES = 16


def synthetic_objects(data: Path, count: int) -> list[tuple[str, Path]]:
    objects = []
    for i in range(count):
        folder = data / f"test_{i:03d}"
        if not (folder / "query" / "scan.json").is_file():
            render_object_scans(object_seed("test", i), folder, TrainingDataConfig(n_query=SYNTHETIC_QUERIES))
        objects.append((f"test_{i:03d}", folder))
    return objects


def run(out: Path, map_seq, query, methods: list[str], dataset: dict, bundle_dir: Path | None) -> None:
    """Evaluate the methods not yet in out/results.json, against the bundles of earlier runs when present."""
    path = out / "results.json"
    previous = json.loads(path.read_text()) if path.is_file() else {"methods": {}, "mapping": {}}
    done = previous["methods"]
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
        EvalConfig(methods=missing, box="gt", mapping=MAPPING, num_overlays=4),
        out,
        dataset,
        bundles,
    )
    results["methods"] = {**done, **results["methods"]}
    results["mapping"] = {**previous["mapping"], **results["mapping"]}
    path.write_text(json.dumps(results, indent=1, default=float))
    (out / "results.md").write_text(results_table(results) + "\n")
    print(f"{out}: {missing} in {time.perf_counter() - t0:.0f} s", flush=True)


def rows_of(folder: Path, methods: list[str], label) -> tuple[list[dict], dict[str, list[dict]]]:
    rows, per_method = [], {m: [] for m in methods}
    for path in sorted(folder.glob("*/results.json")):
        res = json.loads(path.read_text())
        for m in methods:
            if m not in res["methods"]:
                continue
            r, t = res["methods"][m]["metrics"], res["methods"][m]["timing_ms"]
            row = {
                "object": label(path.parent.name),
                "method": m,
                "1cm1deg": r["1cm1deg"],
                "3cm3deg": r["3cm3deg"],
                "5cm5deg": r["5cm5deg"],
                "ADD-0.1d": r["add_0.1d"],
                "match precision": res["methods"][m]["match_precision"],
                "correct matches": res["methods"][m]["median_correct_matches"],
                "ms matching": t["matching_p50"],
                "ms total": t["total_p50"],
                "points": res["mapping"][parse_method(m)[0]]["points"],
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
        ("lmo", lambda name: f"{int(name[4:])} {NAMES.get(int(name[4:]), '')}"),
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
        lmo_ok = (args.lmo_root / "test" / "000002").is_dir()
        if not lmo_ok:
            print(
                f"LM-O scene 2 not found under {args.lmo_root}: LM-O rows skipped (set ONEPOSE_SHARED_DATA)"
            )
        objects = (
            (list_bop_objects(args.lmo_root, 2) if args.lmo_objects is None else args.lmo_objects)
            if lmo_ok
            else []
        )
        for obj in objects:
            map_seq = read_bop_scene(args.lmo_root, 2, obj, slice(0, 200, 4))
            query = read_bop_scene(args.lmo_root, 2, obj, slice(2, 200, 4))
            bundle_dir = args.lmo_bundles / f"obj_{obj:02d}" / "bundles" if args.lmo_bundles else None
            run(
                args.out / "lmo" / f"obj_{obj:02d}",
                map_seq,
                query,
                methods,
                {"format": "bop", "scene": 2, "object": obj},
                bundle_dir,
            )
    table, summary = summarize(args.out, methods)
    header = (
        "# Matcher ablation: held-out synthetic objects and LM-O scene 2 (GT boxes)\n\n"
        "Command: `python bench/ablation.py --out bench/results/ablation --lmo-bundles bench/results/lmo-nn-mapping`\n\n"
        f"Machine: {summary['machine']}\n\nXFeat maps built with mutual-NN pair matching (as the GATs training data), "
        f"SIFT maps with NN + ratio; synthetic: {SYNTHETIC_QUERIES} query views per object in another scene; LM-O: map 0:200:4, query 2:200:4.\n\n"
        + (f"{args.note}\n\n" if args.note else "")
    )
    (args.out / "summary.md").write_text(header + table + "\n")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print(table)


if __name__ == "__main__":
    main()
