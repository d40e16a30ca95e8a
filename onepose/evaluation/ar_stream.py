"""Accuracy of a stream over an AR session, overall and by pose source; how fast a moved object is found.

Ground truth: the session's rendered object-to-camera poses. Used by `bench/ar_session.py` and by the
client's `stream --ar-session`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from onepose.evaluation import metrics
from onepose.evaluation.track import jitter
from onepose.synthetic.ar_session import ARSession

LOST = "lost"
REACQUIRED_FRAMES = 10  # a moved object counts as found again once this many frames in a row are right


@dataclass
class StreamFrame:
    T_cam_obj: np.ndarray | None
    source: str  # estimated | tracked | anchored | predicted | lost
    server_ms: float | None = None


def correct(T: np.ndarray | None, T_gt: np.ndarray, k: float = 5.0) -> bool:
    return bool(metrics.cmdeg_success(*metrics.pose_errors(T, T_gt), k))


def reacquisition(frames: list[StreamFrame], session: ARSession) -> list[dict]:
    """Per move (the object picked up, carried for about a second, put down): how long the stream's poses are
    wrong. `wrong_frames`: frames off by 5cm5deg from the move's start to REACQUIRED_FRAMES frames after its
    end; `right_again_s`: seconds from the move's start to the frame from which every pose is right up to
    that point (0: followed throughout; None: not right again by then)."""
    out = []
    gt, t = session.sequence.T_cam_obj, session.timestamps
    ok = [correct(f.T_cam_obj, gt[i]) for i, f in enumerate(frames)]
    for first, after in session.move_frames:
        stop = min(after + REACQUIRED_FRAMES, len(frames))
        wrong = [i for i in range(first, stop) if not ok[i]]
        right_from = first if not wrong else wrong[-1] + 1
        out.append(
            {
                "move_frames": [first, after],
                "wrong_frames": len(wrong),
                "right_again_s": None if right_from >= stop else float(t[right_from] - t[first]),
            }
        )
    return out


def summarize_ar_stream(frames: list[StreamFrame], session: ARSession) -> dict:
    gt = session.sequence.T_cam_obj
    poses = [f.T_cam_obj for f in frames]
    summary = metrics.summarize(list(zip(poses, gt, strict=True)), session.sequence.diameter)
    summary["jitter"] = jitter(poses, gt)
    counts = Counter(f.source for f in frames)
    by_source = {}
    for source, n in sorted(counts.items()):
        idx = [i for i, f in enumerate(frames) if f.source == source]
        ms = [frames[i].server_ms for i in idx if frames[i].server_ms is not None]
        by_source[source] = {
            "frames": n,
            "share": n / len(frames),
            "5cm5deg": float(np.mean([correct(poses[i], gt[i]) for i in idx])),
            "server_ms": metrics.percentiles(ms) | {"p99": float(np.percentile(ms, 99)) if ms else None},
        }
    summary["by_source"] = by_source
    ms = [f.server_ms for f in frames if f.server_ms is not None]
    summary["server_ms"] = metrics.percentiles(ms) | {"p99": float(np.percentile(ms, 99)) if ms else None}
    summary["reacquisition"] = reacquisition(frames, session)
    # the object still: the frames before the first move (drift, the jump and the occluder included)
    still = session.move_frames[0][0] if session.move_frames else len(frames)
    summary["5cm5deg_before_move"] = float(np.mean([correct(poses[i], gt[i]) for i in range(still)]))
    # drift over the session: the share of right poses in each 10 s window
    window = int(round(10 * session.fps))
    summary["5cm5deg_per_10s"] = [
        float(np.mean([correct(poses[i], gt[i]) for i in range(s, min(s + window, len(frames)))]))
        for s in range(0, len(frames), window)
    ]
    return summary


def source_line(summary: dict) -> str:
    """One line: frames and 5cm5deg per source."""
    return ", ".join(
        f"{s} {v['frames']} ({v['5cm5deg']:.2f})" for s, v in sorted(summary["by_source"].items())
    )
