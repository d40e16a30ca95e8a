"""Localization latency while a mapping job shares the CPUs, under thread and priority settings.

A localizer process estimates frames of a video back to back (Avg + NN, the scan's boxes) for --seconds;
in the shared scenarios a second process maps a scan over and over meanwhile, as an embedded deployment's
mapper does next to its localizer. Each scenario sets the processes' torch threads, OpenMP wait policy
(ACTIVE threads spin while their partner is descheduled) and the mapper's nice value.

    python bench/cpu_sharing.py --bundle outputs/bench-track/box/xfeat.safetensors \
        --video outputs/bench-track/box/video --scan outputs/bench-track/box/scan [--seconds 40]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import machine_info, write_results

# (name, localizer env, mapper env or None, mapper nice)
SCENARIOS = [
    ("alone", {"OMP_NUM_THREADS": "2"}, None, 0),
    ("shared: 2 + 2 threads, spinning waits", {"OMP_NUM_THREADS": "2"}, {"OMP_NUM_THREADS": "2"}, 0),
    (
        "shared: 2 + 2 threads, passive waits, mapper nice 10",
        {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
        {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
        10,
    ),
    (
        "shared: 2 + 1 threads, passive waits, mapper nice 10",
        {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
        {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
        10,
    ),
    (
        "shared: 1 + 1 threads, passive waits, mapper nice 10",
        {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
        {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
        10,
    ),
]


def localize_for(bundle_path: str, video_dir: str, seconds: float, out: str) -> None:
    import torch

    from onepose.core.bundle import load_bundle
    from onepose.localization.localizer import Localizer
    from onepose.readers import read_scan

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    video = read_scan(video_dir)
    localizer = Localizer(load_bundle(bundle_path), "avg-nn")
    frames = [(video.load_image(i), video.K[i], video.boxes2d[i]) for i in range(min(len(video), 60))]
    for image, K, box in frames[:3]:  # warm-up
        localizer(image, K, box)
    ms, end, i = [], time.monotonic() + seconds, 0
    while time.monotonic() < end:
        image, K, box = frames[i % len(frames)]
        t0 = time.perf_counter()
        localizer(image, K, box)
        ms.append(1000 * (time.perf_counter() - t0))
        i += 1
    Path(out).write_text(json.dumps(ms))


def map_forever(scan_dir: str) -> None:
    import torch

    from onepose.features.matching import PairMatcherConfig
    from onepose.mapping.build import MappingConfig, build_bundle
    from onepose.readers import read_scan

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    scan = read_scan(scan_dir)
    while True:
        build_bundle(scan, MappingConfig(pair_matcher=PairMatcherConfig("nn")))


def run_scenario(args, localizer_env: dict, mapper_env: dict | None, nice: int, out: Path) -> list[float]:
    me = [sys.executable, __file__]
    mapper = None
    if mapper_env is not None:
        mapper = subprocess.Popen(
            [*me, "--role", "mapper", "--scan", str(args.scan)],
            env={**os.environ, **mapper_env},
            preexec_fn=lambda: os.nice(nice),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(args.mapper_head_start)  # its models loaded and mapping under way
    try:
        subprocess.run(
            [
                *me,
                "--role",
                "localizer",
                "--bundle",
                str(args.bundle),
                "--video",
                str(args.video),
                "--seconds",
                str(args.seconds),
                "--samples",
                str(out),
            ],
            env={**os.environ, **localizer_env},
            check=True,
            stderr=subprocess.DEVNULL,
        )
    finally:
        if mapper is not None:
            mapper.kill()
            mapper.wait()
    return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--role", choices=["bench", "localizer", "mapper"], default="bench")
    parser.add_argument("--bundle", type=Path)
    parser.add_argument("--video", type=Path)
    parser.add_argument("--scan", type=Path)
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--mapper-head-start", type=float, default=8.0)
    parser.add_argument("--samples", type=Path)
    parser.add_argument("--out", type=Path, default=Path("bench/results/cpu_sharing"))
    parser.add_argument("--note", default="")
    args = parser.parse_args()
    if args.role == "localizer":
        return localize_for(str(args.bundle), str(args.video), args.seconds, str(args.samples))
    if args.role == "mapper":
        return map_forever(str(args.scan))
    args.out.mkdir(parents=True, exist_ok=True)
    rows, data = [], {}
    idle_p99 = None
    for name, localizer_env, mapper_env, nice in SCENARIOS:
        ms = run_scenario(args, localizer_env, mapper_env, nice, args.out / "samples.tmp.json")
        p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
        idle_p99 = idle_p99 or p99
        rows.append(
            {"scenario": name, "frames": len(ms), "ms p50": p50, "ms p99": p99, "p99 / alone": p99 / idle_p99}
        )
        data[name] = {"localizer_env": localizer_env, "mapper_env": mapper_env, "mapper_nice": nice, "ms": ms}
        print(rows[-1], flush=True)
    (args.out / "samples.tmp.json").unlink(missing_ok=True)
    from onepose.evaluation.viz import markdown_table

    table = markdown_table(rows, list(rows[0]))
    print(table)
    body = (
        f"Localizer: Avg + NN on frames of `{args.video}` with the scan's boxes, back to back for "
        f"{args.seconds:.0f} s; mapper: `{args.scan}` mapped over and over (mutual-NN pairs), started "
        f"{args.mapper_head_start:.0f} s before.\n\n{table}"
    )
    write_results(
        args.out,
        "summary",
        "Localization while mapping shares the CPUs (`bench/cpu_sharing.py`)",
        body,
        {"rows": rows, "runs": data, "machine": machine_info()},
        note=args.note,
    )


if __name__ == "__main__":
    main()
