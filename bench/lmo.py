"""LM-O benchmark: every object of test scene 2, mapped from frames 0:200:4, queried on 2:200:4 with GT boxes.

    python bench/lmo.py --out bench/results/lmo [--objects 5 8] [--method avg-nn ...]

Each object's run is kept in OUT/obj_XX/ (results.json, overlays, plot); a finished object is not rerun
unless --force. The summary table (per object and mean) goes to OUT/summary.md and OUT/summary.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from common import (
    LMO_PROTOCOL,
    LMO_SCENE,
    default_root,
    lmo_dataset,
    lmo_label,
    lmo_sequences,
    machine_info,
    write_results,
)

from onepose.evaluation.evaluate import EvalConfig, evaluate, parse_method
from onepose.evaluation.results import EvalResults
from onepose.evaluation.viz import markdown_table
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig
from onepose.readers import list_bop_objects

DEFAULT_METHODS = ["avg-nn", "2d2d-interval", "2d2d-retrieval", "sift:avg-nn"]
# slower extras, run with --method: "sift:2d2d-retrieval", "aliked-n16:2d2d-retrieval"
# (ALIKED + LightGlue, ~1 s per query)


def summarize(out: Path, objects: list[int], methods: list[str]) -> tuple[str, dict]:
    rows, summary = [], {"objects": {}, "mean": {}, "machine": machine_info()}
    columns = [
        "object",
        "method",
        "1cm1deg",
        "3cm3deg",
        "5cm5deg",
        "ADD-0.1d",
        "ms total",
        "ms features",
        "ms matching",
        "ms pnp",
        "points",
    ]
    per_method: dict[str, list[dict]] = {m: [] for m in methods}
    for obj in objects:
        path = out / f"obj_{obj:02d}" / "results.json"
        if not path.is_file():
            continue
        res = EvalResults.load(path)
        summary["objects"][obj] = res.to_json()
        for m in methods:
            if m not in res.methods:
                continue
            r = res.methods[m]
            row = {
                "object": lmo_label(obj),
                "method": m,
                "1cm1deg": r.metrics["1cm1deg"],
                "3cm3deg": r.metrics["3cm3deg"],
                "5cm5deg": r.metrics["5cm5deg"],
                "ADD-0.1d": r.metrics["add_0.1d"],
                "ms total": r.timing_ms["total_p50"],
                "ms features": r.timing_ms["features_p50"],
                "ms matching": r.timing_ms["matching_p50"],
                "ms pnp": r.timing_ms["pnp_p50"],
                "points": res.mapping[parse_method(m)[0]]["points"],
            }
            rows.append(row)
            per_method[m].append(row)
    for m, mrows in per_method.items():
        if mrows:
            mean = {c: float(np.mean([r[c] for r in mrows if r[c] is not None])) for c in columns[2:]}
            summary["mean"][m] = {**mean, "objects": len(mrows)}
            rows.append({"object": f"mean ({len(mrows)})", "method": m, **mean})
    return markdown_table(rows, columns), summary


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--out", type=Path, default=Path("bench/results/lmo"))
    parser.add_argument("--objects", type=int, nargs="*")
    parser.add_argument("--method", action="append")
    parser.add_argument("--force", action="store_true")
    parser.add_argument(
        "--pair-matcher",
        choices=["lighterglue", "nn"],
        help="XFeat mapping pair matcher (default: LighterGlue)",
    )
    args = parser.parse_args()
    if not (args.root / "test" / f"{LMO_SCENE:06d}").is_dir():
        sys.exit(
            f"LM-O scene {LMO_SCENE} not found under {args.root}: set ONEPOSE_SHARED_DATA or pass --root"
        )
    methods = args.method or DEFAULT_METHODS
    objects = args.objects or list_bop_objects(args.root, LMO_SCENE)
    for obj in objects:
        out = args.out / f"obj_{obj:02d}"
        if (out / "results.json").is_file() and not args.force:
            print(f"object {obj}: done already ({out})")
            continue
        t0 = time.perf_counter()
        map_seq, query = lmo_sequences(args.root, obj)
        mapping = MappingConfig(
            pair_matcher=PairMatcherConfig(args.pair_matcher) if args.pair_matcher else None
        )
        evaluate(
            map_seq,
            query,
            EvalConfig(methods=methods, box="gt", mapping=mapping),
            out,
            lmo_dataset(obj),
        )
        print(f"object {obj}: {time.perf_counter() - t0:.0f} s", flush=True)
    table, summary = summarize(args.out, objects, methods)
    matcher = args.pair_matcher or "lighterglue"
    title = f"LM-O scene {LMO_SCENE}, GT boxes, {LMO_PROTOCOL}, XFeat mapping pairs matched with {matcher}"
    write_results(args.out, "summary", title, table, summary, summary["machine"])
    print(table)


if __name__ == "__main__":
    main()
