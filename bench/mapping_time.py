"""Mapping time of a 100-frame scan, per stage, and the map it makes.

    python bench/mapping_time.py --out bench/results/mapping_time [--object 5] [--frames 0:200:2]
        [--runtimes torch onnxruntime]

One LM-O object (scene 2) mapped from 100 frames with the default mapping (XFeat, mutual-NN pairs, turned
views) and with the pair matcher given by --compare (LighterGlue by default), XFeat's network on the first of
--runtimes; the default mapping again on each further runtime. Stage times come from the mapping's own
progress reports. Run it on a quiet machine: it is a timing.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from common import LMO_SCENE, default_root, machine_info, write_results

from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import XFEAT_RUNTIMES, set_xfeat_runtime
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_bop_scene


def timed_mapping(seq, config: MappingConfig) -> dict:
    """Seconds per stage (from the first report of a stage to the first of the next) and map statistics."""
    first_report: dict[str, float] = {}

    def progress(stage: str, fraction: float) -> None:
        first_report.setdefault(stage, time.perf_counter())

    t0 = time.perf_counter()
    bundle = build_bundle(seq, config, progress)
    end = time.perf_counter()
    marks = sorted(first_report.items(), key=lambda kv: kv[1]) + [("end", end)]
    stages = {stage: marks[n + 1][1] - t for n, (stage, t) in enumerate(marks[:-1])}
    stats = bundle.mapping_stats
    return {
        "seconds": end - t0,
        **{f"s {stage}": s for stage, s in stages.items()},
        "points": stats["points"],
        "mean track length": stats["mean_track_length"],
        "mean reprojection px": stats["mean_reprojection_px"],
        "views": len(bundle.views),
    }


def parse_slice(text: str) -> slice:
    start, stop, step = (int(v) for v in text.split(":"))
    return slice(start, stop, step)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--object", type=int, default=5)
    parser.add_argument("--frames", default="0:200:2")
    parser.add_argument(
        "--compare", default="lighterglue", help="another pair matcher to map with ('': none)"
    )
    parser.add_argument(
        "--runtimes", nargs="+", choices=XFEAT_RUNTIMES, default=["torch"], help="what runs XFeat's network"
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/mapping_time"))
    args = parser.parse_args()
    seq = read_bop_scene(args.root, LMO_SCENE, args.object, parse_slice(args.frames))
    configs = {"default (mutual NN pairs, views)": MappingConfig()}
    if args.compare:
        configs[f"{args.compare} pairs, views"] = MappingConfig(pair_matcher=PairMatcherConfig(args.compare))
    configs["mutual NN pairs, no views"] = MappingConfig(views=())
    rows = []
    for n, runtime in enumerate(args.runtimes):
        set_xfeat_runtime(runtime)
        for name, config in list(configs.items())[: len(configs) if n == 0 else 1]:
            rows.append({"mapping": name, "runtime": runtime, **timed_mapping(seq, config)})
    columns = sorted({c for r in rows for c in r}, key=lambda c: [k for r in rows for k in r].index(c))
    table = markdown_table(rows, columns)
    write_results(
        args.out,
        "results",
        f"Mapping time, LM-O scene {LMO_SCENE} object {args.object}, {len(seq)} frames ({args.frames})",
        table,
        {"rows": rows, "frames": len(seq), "runtimes": args.runtimes},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
