"""AR-session streams: world-anchored tracking against flow tracking and per-frame estimation.

    python bench/ar_session.py [--kinds box composite] [--seconds 20] [--long-seconds 120]
        [--out bench/results/ar_session] [--runs NAME ...]

Each object gets a rendered mapping scan and a synthetic AR session (onepose.synthetic.ar_session: a
hand-held orbit with VIO-like device poses that drift 3 cm/min, a relocalization jump at 55 %, an occluder
at 25-33 %, the object picked up and put down 15 cm away, turned by 40 deg, at 75 %), under
outputs/bench-ar-session/. `--long-seconds` adds one longer session of the first kind for drift.
Per session, the same frames through:

- anchored: AnchoredTracker, checks on the frame (their cost lands on the frame that asks);
- anchored, estimator checks: the same with every check by the estimator (no flow checks);
- anchored-background: the same with checks on one background worker, as the localizer service runs
  them, frames at the session's 30 fps: the frame's own cost, what a client waits for;
- anchored-background, located there: the same, and the object located on that worker too while the frames
  go on without a pose (`AnchorConfig.locate_in_background`), as the localizer runs live streams with
  ONEPOSE_LOCATE_WORKERS;
- tracked: the flow Tracker alone (what a stream without device poses gets);
- estimated: the estimator on every 3rd frame, in the box of the ground-truth pose (an upper bound of
  per-frame estimation: no detector misses).

Per-frame server cost is the library call's wall time (the service adds decoding and gRPC; see
bench/loadtest.py --ar for streams through the service). Runs one after another on this machine: never
next to another heavy job.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from common import machine_info, write_results

from onepose.core.bundle import load_bundle, save_bundle
from onepose.core.geometry import object_crop_box
from onepose.evaluation.ar_stream import StreamFrame, source_line, summarize_ar_stream
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.synthetic.ar_session import (
    ARSession,
    ARSessionConfig,
    ar_video_config,
    read_ar_session,
    render_ar_session,
)
from onepose.tracking.anchor import AnchorConfig, AnchoredTracker, DeviceFrame
from onepose.tracking.tracker import Tracker, TrackState

FPS = 30.0


def prepare(kind: str, seconds: float, root: Path, seed: int) -> tuple[ARSession, object]:
    case = root / f"{kind}-{seconds:g}s-{seed}"
    if not (case / "session" / "ar_session.json").is_file():
        config = ARSessionConfig(video=ar_video_config(frames=int(round(seconds * FPS))))
        render_ar_session(case, kind, seed=seed, config=config)
    bundle_path = case / "bundle.safetensors"
    if not bundle_path.is_file():
        save_bundle(build_bundle(read_scan(case / "scan"), MappingConfig()), bundle_path)
    return read_ar_session(case / "session"), load_bundle(bundle_path)


def run_anchored(
    bundle, session: ARSession, pool: ThreadPoolExecutor | None, config: AnchorConfig | None = None
) -> list[StreamFrame]:
    localizer = Localizer(bundle, "avg-nn")
    submit = None if pool is None else lambda job, kind: pool.submit(job)
    anchored = AnchoredTracker(Tracker(bundle, localizer=localizer), config or AnchorConfig(), submit=submit)
    seq = session.sequence
    w, h = seq.load_image(0).shape[1::-1]
    out = []
    start = time.perf_counter()
    for i in range(len(seq)):
        if pool is not None:  # background checks take wall time: frames come at the session's pace
            time.sleep(max(0.0, start + session.timestamps[i] - time.perf_counter()))
        image = seq.load_image(i)  # read before the clock: a client sends a frame, not a file
        frame = DeviceFrame(
            session.timestamps[i],
            seq.K[i],
            (w, h),
            session.T_world_cam[i],
            lambda im=image: im,
            gravity=session.gravity[i],
        )
        t0 = time.perf_counter()
        r = anchored(frame)
        out.append(StreamFrame(r.T_cam_obj, r.source or "lost", (time.perf_counter() - t0) * 1000))
    return out


def run_tracked(bundle, session: ARSession) -> list[StreamFrame]:
    tracker = Tracker(bundle, "avg-nn")
    seq = session.sequence
    out = []
    for i in range(len(seq)):
        image = seq.load_image(i)
        t0 = time.perf_counter()
        r = tracker(image, seq.K[i])
        source = "lost" if r.state == TrackState.LOST else str(r.state)
        out.append(StreamFrame(r.T_cam_obj, source, (time.perf_counter() - t0) * 1000))
    return out


def run_estimated(bundle, session: ARSession, every: int = 3) -> tuple[list[StreamFrame], ARSession]:
    localizer = Localizer(bundle, "avg-nn")
    seq = session.sequence
    idx = list(range(0, len(seq), every))
    out = []
    for i in idx:
        image = seq.load_image(i)
        box = object_crop_box(seq.K[i], seq.T_cam_obj[i], seq.box)
        t0 = time.perf_counter()
        r = localizer(image, seq.K[i], box)
        out.append(
            StreamFrame(r.T_cam_obj, "estimated" if r.success else "lost", (time.perf_counter() - t0) * 1000)
        )
    return out, subsample(session, idx)


def subsample(session: ARSession, idx: list[int]) -> ARSession:
    seq = session.sequence
    sub = replace(
        seq,
        image_paths=[seq.image_paths[i] for i in idx],
        K=seq.K[idx],
        T_cam_obj=seq.T_cam_obj[idx],
        frame_ids=[seq.frame_ids[i] for i in idx],
        boxes2d=None if seq.boxes2d is None else seq.boxes2d[idx],
    )
    # a move's frames: the first kept frame at or after each
    moves = [(int(np.searchsorted(idx, a)), int(np.searchsorted(idx, b))) for a, b in session.move_frames]
    return replace(
        session,
        sequence=sub,
        timestamps=session.timestamps[idx],
        T_world_cam=session.T_world_cam[idx],
        T_world_cam_true=session.T_world_cam_true[idx],
        gravity=session.gravity[idx],
        T_world_obj=session.T_world_obj[idx],
        moving=session.moving[idx],
        drift=session.drift[idx],
        move_frames=moves,
        fps=session.fps * len(idx) / len(seq),
    )


def row(label: str, run: str, summary: dict) -> dict:
    moves = summary["reacquisition"]
    ms = summary["server_ms"]
    return {
        "session": label,
        "run": run,
        "5cm5deg": summary["metrics"]["5cm5deg"],
        "5cm5deg before the move": summary["5cm5deg_before_move"],
        "median cm": summary["median_t_err_cm"],
        "median deg": summary["median_R_err_deg"],
        "jitter deg p50": summary["jitter"]["deg_p50"],
        "jitter cm p50": summary["jitter"]["cm_p50"],
        "ms p50": ms["p50"],
        "ms p99": ms["p99"],
        # a move carries the object for 1 s: seconds from its start until every pose is right again
        "moved: right again after s (wrong frames)": ", ".join(
            ("never" if m["right_again_s"] is None else f"{m['right_again_s']:.2f}")
            + f" ({m['wrong_frames']})"
            for m in moves
        ),
        "frames by source (5cm5deg)": source_line(summary),
    }


def run_background(bundle, session: ARSession, config: AnchorConfig | None = None) -> list[StreamFrame]:
    with ThreadPoolExecutor(1) as pool:
        return run_anchored(bundle, session, pool, config)


ESTIMATED = "estimated (every 3rd frame, GT box)"
RUNS = {
    "anchored": lambda bundle, session: run_anchored(bundle, session, None),
    # every check by the estimator, none by flow (the checks before flow checks)
    "anchored, estimator checks": lambda bundle, session: run_anchored(
        bundle, session, None, AnchorConfig(flow_checks=False)
    ),
    "anchored-background": run_background,
    "anchored-background, located there": lambda bundle, session: run_background(
        bundle, session, AnchorConfig(locate_in_background=True)
    ),
    "tracked": run_tracked,
    ESTIMATED: None,  # run_estimated, on every 3rd frame
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--kinds", nargs="*", default=["box", "composite"])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--long-seconds", type=float, default=0.0, help="also one session this long (drift)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--root", type=Path, default=Path("outputs/bench-ar-session"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/ar_session"))
    parser.add_argument("--runs", nargs="*", choices=RUNS, default=list(RUNS), help="of the runs, these")
    args = parser.parse_args()
    cases = [(kind, args.seconds) for kind in args.kinds]
    if args.long_seconds:
        cases.append((args.kinds[0], args.long_seconds))
    rows, data = [], {"sessions": {}}
    for kind, seconds in cases:
        session, bundle = prepare(kind, seconds, args.root, args.seed)
        label = f"{kind} {seconds:g} s"
        runs = {name: RUNS[name](bundle, session) for name in args.runs if name != ESTIMATED}
        summaries = {name: summarize_ar_stream(frames, session) for name, frames in runs.items()}
        if seconds == args.seconds and ESTIMATED in args.runs:
            estimated, sub = run_estimated(bundle, session)
            summaries[ESTIMATED] = summarize_ar_stream(estimated, sub)
        for name, summary in summaries.items():
            rows.append(row(label, name, summary))
            print(rows[-1], flush=True)
        data["sessions"][label] = {
            "frames": len(session.timestamps),
            "move_frames": session.move_frames,
            "jump_frames": session.jump_frames,
            "runs": summaries,
        }
    write_table(args.out, rows, data)


def write_table(out: Path, rows: list[dict], data: dict) -> None:
    body = markdown_table(rows, list(rows[0]))
    print(body)
    machine = data.setdefault("machine", machine_info())
    write_results(out, "results", "AR-session streams: anchored vs tracked vs estimated", body, data, machine)


if __name__ == "__main__":
    main()
