"""Cost of a tracked stream, frame by frame, in one process: what a localizer spends per frame of a video.

    python bench/track_cost.py [--before DIR] [--rounds 3] [--step 1 2] [--keyframes on-frame background]
        [--keyframe-interval 10 20] [--xfeat-runtime auto] [--out bench/results/track_cost]

The load test's hand-held video (150 frames, no cut) and its map, rendered and mapped once under
outputs/bench-track-cost, tracked twice over in a loop (the loop's jump back is a cut) with the `avg-nn`
estimator: wall ms per frame by kind (tracked by flow, keyframe check, re-initialisation, lost), the mean over
all frames, the process CPU ms per frame, and 5cm5deg over the frames. --step 2 feeds every second frame (a
15 fps stream of the 30 fps video, or a loaded server that skips). --keyframes: where the tracker's keyframe
checks run: on their frame, or in the background (one worker thread, as the localizer's keyframe workers;
frames then come at the video's pace, 30 fps / step, so that the background has the time a stream leaves
it; the wall ms are the frame's own, the CPU ms include the background's). --before DIR also times the code
of another checkout (e.g. `git worktree add /tmp/base HEAD~1`), in alternating subprocesses, round by round,
so that both see the same machine. --keyframe-interval: the tracker's keyframe interval (each one in turn).
Run alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from common import REPO, write_results

from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import XFEAT_RUNTIMES
from onepose.tracking.tracker import TrackerConfig

DATA = REPO / "outputs" / "bench-track-cost"
KINDS = ("tracked", "keyframe", "estimated", "lost")
KEYFRAMES = ("on-frame", "background")


def worker(step: int, keyframes: str, runtime: str, keyframe_interval: int) -> dict:
    """Times the tracker of whichever `onepose` this process imports (PYTHONPATH decides)."""
    from onepose.core.bundle import load_bundle, save_bundle
    from onepose.evaluation.metrics import cmdeg_success, pose_errors
    from onepose.features.extractors import set_xfeat_runtime
    from onepose.mapping.build import MappingConfig, build_bundle
    from onepose.readers import read_scan
    from onepose.synthetic.video import VideoConfig, render_video_case
    from onepose.tracking import Tracker

    if not (DATA / "bundle.safetensors").is_file():
        scan_dir, _ = render_video_case(DATA / "data", "box", 0, VideoConfig(frames=150, cut_at=None))
        save_bundle(build_bundle(read_scan(scan_dir), MappingConfig()), DATA / "bundle.safetensors")
    set_xfeat_runtime(runtime)
    bundle = load_bundle(DATA / "bundle.safetensors")
    video = read_scan(DATA / "data" / "video")
    frames = list(range(0, len(video), step)) * 2
    images = {i: video.load_image(i) for i in set(frames)}
    background = ThreadPoolExecutor(1) if keyframes == "background" else None
    config = TrackerConfig(keyframe_interval=keyframe_interval)
    tracker = Tracker(bundle, "avg-nn", config, **({"submit": background.submit} if background else {}))
    tracker(images[frames[0]], video.K[frames[0]])  # warm-up: the estimator's first call
    tracker.detector.prepare(*images[frames[0]].shape[:2])  # no frame runs torch while its export runs
    tracker.reset()
    kinds, wall, right = [], [], []
    period = step / 30.0
    cpu0 = time.process_time()
    start = time.perf_counter()
    for n, i in enumerate(frames):
        if background:  # the stream's pace
            time.sleep(max(0.0, start + n * period - time.perf_counter()))
        t0 = time.perf_counter()
        result = tracker(images[i], video.K[i])
        wall.append((time.perf_counter() - t0) * 1000)
        kind = result.state if result.state in ("tracked", "lost") else "estimated"
        kinds.append("keyframe" if result.keyframe else kind)
        right.append(cmdeg_success(*pose_errors(result.T_cam_obj, video.T_cam_obj[i]), 5))
    cpu_ms = (time.process_time() - cpu0) * 1000 / len(frames)
    return {"kinds": kinds, "wall_ms": wall, "cpu_ms_per_frame": cpu_ms, "5cm5deg": float(np.mean(right))}


def run_worker(step: int, keyframes: str, runtime: str, interval: int, before: Path | None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(before)) if before else dict(os.environ)
    command = [sys.executable, __file__, "--worker", str(step), keyframes, runtime, str(interval)]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def summarize(runs: list[dict]) -> dict:
    kinds = np.concatenate([r["kinds"] for r in runs])
    wall = np.concatenate([r["wall_ms"] for r in runs])
    row = {f"{k} ms p50": float(np.median(wall[kinds == k])) if (kinds == k).any() else None for k in KINDS}
    row.update({f"{k} share": float(np.mean(kinds == k)) for k in KINDS})
    # where a stream's time goes: each kind's ms summed over the frames, per frame
    row.update({f"{k} ms per frame": float(wall[kinds == k].sum() / len(wall)) for k in KINDS})
    row["ms per frame (mean)"] = float(wall.mean())
    row["CPU ms per frame"] = float(np.mean([r["cpu_ms_per_frame"] for r in runs]))
    row["5cm5deg"] = float(np.mean([r["5cm5deg"] for r in runs]))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/track_cost"))
    parser.add_argument("--before", type=Path, help="another checkout to time against this one")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--step", type=int, nargs="+", default=[1])
    parser.add_argument("--keyframes", nargs="+", choices=KEYFRAMES, default=["on-frame"])
    parser.add_argument(
        "--xfeat-runtime", choices=XFEAT_RUNTIMES, default="auto", help="as the services run (default auto)"
    )
    parser.add_argument(
        "--keyframe-interval",
        type=int,
        nargs="+",
        default=[TrackerConfig.keyframe_interval],
        help="tracked frames between the tracker's estimator keyframes",
    )
    parser.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        step, keyframes, runtime, interval = args.worker
        print(json.dumps(worker(int(step), keyframes, runtime, int(interval))))
        return
    versions = {"this checkout": None, **({f"before ({args.before})": args.before} if args.before else {})}
    runs: dict[tuple[str, int, str, int], list[dict]] = {}
    for _ in range(args.rounds):
        for step in args.step:
            for keyframes in args.keyframes:
                for interval in args.keyframe_interval:
                    for name, path in versions.items():
                        run = run_worker(step, keyframes, args.xfeat_runtime, interval, path)
                        runs.setdefault((name, step, keyframes, interval), []).append(run)
    rows = [
        {"code": name, "step": step, "keyframes": keyframes, "keyframe interval": interval, **summarize(r)}
        for (name, step, keyframes, interval), r in sorted(runs.items())
    ]
    body = (
        f"{args.rounds} rounds per code, step, keyframe mode and keyframe interval, alternating; each round"
        f" tracks the video twice over. XFeat on {args.xfeat_runtime}.\n\n"
        + markdown_table(rows, list(rows[0]))
    )
    write_results(args.out, "results", "Per-frame cost of a tracked video stream", body, {"rows": rows})
    print(body)


if __name__ == "__main__":
    main()
