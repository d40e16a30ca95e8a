"""Cold start of one object on a localizer: bundle bytes -> Bundle, engine (Localizer) built, first frame,
against a warm frame, per matcher. The first frame pays the matcher's per-bundle preparation (Avg + NN's
normalised means, K-Means' centres, GATs' map encoding); the service does that once per (object, version,
matcher) and shares the engine between calls and streams.

    python bench/engine_build.py --bundle outputs/bench-track/box/xfeat.safetensors \
        --video outputs/bench-track/box/video [--methods avg-nn kmeans-nn gats] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import machine_info, write_results

from onepose.core.bundle import bundle_from_bytes
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.readers import read_scan


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--video", type=Path, required=True, help="a scan folder with frames of the object")
    parser.add_argument("--methods", nargs="*", default=["avg-nn", "kmeans-nn", "gats"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("bench/results/engine_build"))
    parser.add_argument("--note", default="")
    args = parser.parse_args()
    data = args.bundle.read_bytes()
    video = read_scan(args.video)
    image, K, box = video.load_image(0), video.K[0], video.boxes2d[0]
    Localizer(bundle_from_bytes(data, "warm-up"), args.methods[0])(image, K, box)  # models loaded once
    rows, runs = [], {}
    for method in args.methods:
        ms = {"load": [], "build": [], "first": [], "warm": []}
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            bundle = bundle_from_bytes(data, str(args.bundle))
            t1 = time.perf_counter()
            localizer = Localizer(bundle, method)
            t2 = time.perf_counter()
            localizer(image, K, box)
            t3 = time.perf_counter()
            localizer(image, K, box)
            t4 = time.perf_counter()
            for key, value in zip(ms, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                ms[key].append(1000 * value)
        median = {k: float(np.median(v)) for k, v in ms.items()}
        cold = median["load"] + median["build"] + median["first"] - median["warm"]
        runs[method] = {"ms": ms, "median": median, "cold_extra_ms": cold}
        rows.append(
            {
                "method": method,
                "points": len(bundle.points3d),
                "load ms": median["load"],
                "build ms": median["build"],
                "first frame ms": median["first"],
                "warm frame ms": median["warm"],
                "cold start ms (load + build + first - warm)": cold,
            }
        )
    table = markdown_table(rows, list(rows[0]))
    print(table)
    write_results(
        args.out,
        "summary",
        "Cold start of an object on a localizer (`bench/engine_build.py`)",
        f"Bundle `{args.bundle}` ({len(data) / 1e6:.1f} MB), frame 0 of `{args.video}`, median of "
        f"{args.repeats}.\n\n{table}",
        {"bundle": str(args.bundle), "bytes": len(data), "runs": runs, "machine": machine_info()},
        note=args.note,
    )


if __name__ == "__main__":
    main()
