"""Estimated-frame cost with glibc's default allocator and with freed memory kept (ONEPOSE_MALLOC_KEEP_MB).

    python bench/allocator.py [--object 5] [--frames 20] [--rounds 4] [--out bench/results/allocator]

One LM-O object's default map (cached like bench/pnp.py's maps, in outputs/bench-pnp) and its first query
frames with GT boxes, localized with Avg + NN and GATs frame by frame in turn. The setting is process-wide,
so each round runs one process per setting (0: glibc's defaults, then the default), one after the other:
a noisy machine slows both alike over the rounds. Per setting and method: p50 over every round's frames per
stage, minor page faults per frame (ru_minflt) and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import REPO, default_root, lmo_cases, machine_info, write_results

from onepose.core.geometry import object_crop_box
from onepose.core.memory import DEFAULT_KEEP_MB
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer

METHODS = ("avg-nn", "gats")
STAGES = ("total", "features", "matching", "pnp")


def measure(root: Path, obj: int, frames: int, cache: Path) -> dict:
    """This process's per-frame stage times and page faults per method (its allocator as the environment
    set it: `common` applies ONEPOSE_MALLOC_KEEP_MB on import)."""
    case = next(iter(lmo_cases(root, [obj], cache).values()))
    bundle, query = case.bundle(), case.query
    localizers = {method: Localizer(bundle, method) for method in METHODS}
    images = [query.load_image(i) for i in range(frames + 1)]
    boxes = [object_crop_box(query.K[i], query.T_cam_obj[i], query.box) for i in range(frames + 1)]
    for localizer in localizers.values():  # warm-up: map encodings, first allocations
        localizer(images[0], query.K[0], boxes[0])
    out = {method: {stage: [] for stage in STAGES} | {"faults": 0} for method in METHODS}
    for i in range(1, frames + 1):
        for method, localizer in localizers.items():
            faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.perf_counter()
            result = localizer(images[i], query.K[i], boxes[i])
            total = (time.perf_counter() - t0) * 1000
            out[method]["faults"] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
            out[method]["total"].append(total)
            for stage in STAGES[1:]:
                out[method][stage].append(getattr(result.timings_ms, stage) or 0.0)
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--object", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--cache", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "allocator")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(args.root, args.object, args.frames, args.cache)))
        return
    settings = (0, DEFAULT_KEEP_MB)
    runs: dict[int, list[dict]] = {keep: [] for keep in settings}
    for round_ in range(args.rounds):
        for keep in settings:
            command = [sys.executable, __file__, "--worker", *sys.argv[1:]]
            env = {**os.environ, "ONEPOSE_MALLOC_KEEP_MB": str(keep)}
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
            runs[keep].append(json.loads(done.stdout.strip().splitlines()[-1]))
            total = np.median(runs[keep][-1]["gats"]["total"])
            print(f"round {round_ + 1}, keep {keep} MB: gats frame p50 {total:.1f} ms", flush=True)
    rows = []
    for keep in settings:
        for method in METHODS:
            row = {"ONEPOSE_MALLOC_KEEP_MB": keep, "method": method}
            for stage in STAGES:
                row[f"ms {stage} p50"] = float(np.median([t for r in runs[keep] for t in r[method][stage]]))
            faults = [r[method]["faults"] / args.frames for r in runs[keep]]
            row["page faults / frame"] = float(np.mean(faults))
            row["peak RSS MB"] = float(np.max([r["max_rss_mb"] for r in runs[keep]]))
            rows.append(row)
    table = markdown_table(rows, list(rows[0]))
    title = (
        f"Estimated frames with glibc's default allocator and with freed memory kept: LM-O object "
        f"{args.object}, {args.frames} frames x {args.rounds} rounds, GT boxes"
    )
    data = {"rows": rows, "runs": {str(k): v for k, v in runs.items()}, "machine": machine_info()}
    write_results(args.out, "results", title, table, data)
    print(table)


if __name__ == "__main__":
    main()
