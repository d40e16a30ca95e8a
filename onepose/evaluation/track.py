"""`onepose eval --track`: query frames in order, no GT box anywhere;
tracking against box-free per-frame estimation.

Two runs over the same frames: the Tracker (estimator keyframes + optical flow), and "per-frame" estimation
with the bundle-only detector's box on every frame. GT poses are used only for the metrics: cm-deg,
ADD-0.1d, jitter (how far each frame-to-frame pose change is from the GT change), detection success
(IoU >= 0.5 between the detector's box and the GT box, both the tight 2D box of the projected 3D box).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from onepose.core import geometry
from onepose.core.bundle import Bundle, load_bundle, save_bundle
from onepose.core.sequence import PosedSequence
from onepose.evaluation import metrics, viz
from onepose.evaluation.evaluate import machine_info, mapping_for, parse_method
from onepose.evaluation.results import PER_FRAME_RUN, TRACKING_RUN, PerFrameRun, TrackingRun, TrackResults
from onepose.localization.detection import Detector, box_iou, localize_without_box
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.tracking.tracker import Tracker, TrackerConfig, TrackState

BASELINE = PER_FRAME_RUN  # detector box + estimator on every frame, no tracking


@dataclass
class TrackEvalConfig:
    method: str = "avg-nn"
    mapping: MappingConfig = field(default_factory=MappingConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    baseline: bool = True  # also run box-free per-frame estimation


def gt_box(seq: PosedSequence, i: int) -> np.ndarray:
    return geometry.box_from_projection(seq.K[i], seq.T_cam_obj[i], seq.box.corners())


def jitter(
    poses: list[np.ndarray | None], gt: np.ndarray, breaks: set[int] = frozenset()
) -> dict[str, float | None]:
    """Frame-to-frame pose change against the GT change, over consecutive frames that both have a pose.

    Rotation: angle between the predicted and the GT relative rotation; translation: distance between the
    predicted and the GT change of the object's position in the camera, cm. `breaks`: frames that start a
    new shot (a cut), whose change from the previous frame is not motion.
    """
    rot, trans = [], []
    for i in range(1, len(poses)):
        if poses[i] is None or poses[i - 1] is None or i in breaks:
            continue
        dR_pred = poses[i][:3, :3] @ poses[i - 1][:3, :3].T
        dR_gt = gt[i][:3, :3] @ gt[i - 1][:3, :3].T
        rot.append(geometry.rotation_angle_deg(dR_pred, dR_gt))
        trans.append(
            100 * np.linalg.norm((poses[i][:3, 3] - poses[i - 1][:3, 3]) - (gt[i][:3, 3] - gt[i - 1][:3, 3]))
        )
    out: dict[str, float | None] = {"pairs": len(rot)}
    for name, values in (("deg", rot), ("cm", trans)):
        out[f"{name}_p50"] = float(np.median(values)) if values else None
        out[f"{name}_p95"] = float(np.percentile(values, 95)) if values else None
    return out


def longest_wrong_tracked(states: list[str], R_err_deg: np.ndarray, max_deg: float = 10.0) -> int:
    """Longest run of consecutive tracked frames whose rotation is more than max_deg off: how long the
    tracker can hold a wrong pose and call it tracked."""
    longest = run = 0
    for state, err in zip(states, R_err_deg, strict=True):
        run = run + 1 if state == TrackState.TRACKED and err > max_deg else 0
        longest = max(longest, run)
    return longest


def timing(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "count": 0}
    return {"p50": float(np.median(values)), "p95": float(np.percentile(values, 95)), "count": len(values)}


def summarize_run(poses, query: PosedSequence, points, breaks: set[int]) -> dict:
    summary = metrics.summarize(
        list(zip(poses, query.T_cam_obj, strict=True)),
        query.diameter,
        points=points,
        symmetric=query.symmetric,
    )
    summary["jitter"] = jitter(poses, query.T_cam_obj, breaks)
    return summary


def run_tracker(tracker: Tracker, query: PosedSequence) -> tuple[dict, list]:
    # frame costs by the work done: flow only ("tracked"), flow + the estimator checking the track
    # ("keyframe", whatever it decided), a new track ("estimated"), nothing found ("lost")
    poses, states, detections, box_ious = [], [], [], []
    ms: dict[str, list[float]] = {"tracked": [], "keyframe": [], "estimated": [], "lost": []}
    for i in tqdm(range(len(query)), desc="track", unit="frame", leave=False):
        result = tracker(query.load_image(i), query.K[i])
        poses.append(result.T_cam_obj)
        states.append(result.state)
        ms["keyframe" if result.keyframe else result.state].append(result.timings_ms.total)
        if result.detection is not None:
            detections.append(
                box_iou(result.detection.box, gt_box(query, i)) if result.detection.success else 0.0
            )
        box_ious.append(box_iou(result.box, gt_box(query, i)) if result.success else 0.0)
    n = len(query)
    # per state: how many of its frames are right (a tracker that drifts shows as wrong "tracked" frames)
    errors = metrics.frame_errors(list(zip(poses, query.T_cam_obj, strict=True)))
    t_err, R_err = errors["t_err_cm"], errors["R_err_deg"]
    good = metrics.cmdeg_success(t_err, R_err, 5)
    run = {
        "states": {s: states.count(s) / n for s in TrackState} if n else {},
        "5cm5deg_by_state": {
            s: float(np.mean([g for g, st in zip(good, states, strict=True) if st == s]))
            if s in states
            else None
            for s in TrackState
        },
        "errors_per_frame": {"t_err_cm": t_err.tolist(), "R_err_deg": R_err.tolist()},
        "timing_ms": {s: timing(v) for s, v in ms.items()},
        "detections": len(detections),
        "detection_success": float(np.mean(np.array(detections) >= 0.5)) if detections else None,
        "box_success": float(np.mean(np.array(box_ious) >= 0.5)) if n else None,
        "state_per_frame": states,
        "longest_wrong_tracked": longest_wrong_tracked(states, R_err),
    }
    return run, poses


def run_per_frame(detector: Detector, localizer: Localizer, query: PosedSequence) -> tuple[dict, list]:
    poses, ms, detect_ms, ious = [], [], [], []
    for i in tqdm(range(len(query)), desc=BASELINE, unit="frame", leave=False):
        image = query.load_image(i)
        t0 = time.perf_counter()
        detection, result = localize_without_box(
            detector, partial(localizer, image, query.K[i]), image, query.K[i]
        )
        T = None if result is None else result.T_cam_obj
        ms.append((time.perf_counter() - t0) * 1000)
        detect_ms.append(detection.timings_ms.total)
        ious.append(box_iou(detection.box, gt_box(query, i)) if detection.success else 0.0)
        poses.append(T)
    run = {
        "timing_ms": {"estimated": timing(ms), "detect": timing(detect_ms)},
        "detections": len(ious),
        "detection_success": float(np.mean(np.array(ious) >= 0.5)) if ious else None,
        "detection_iou_p50": float(np.median(ious)) if ious else None,
    }
    return run, poses


def obtain_bundle(
    map_seq: PosedSequence, config: TrackEvalConfig, bundle_path: Path | None, out_dir: Path
) -> tuple[Bundle, dict]:
    """The bundle at bundle_path when it exists (saves mapping time), else mapped now (and saved there)."""
    feature, _ = parse_method(config.method)
    if bundle_path is not None and bundle_path.is_file():
        bundle = load_bundle(bundle_path)
        if bundle.feature_name != feature:
            raise ValueError(
                f"{bundle_path}: bundle has {bundle.feature_name} features, "
                f"method {config.method!r} needs {feature}"
            )
        return bundle, {"bundle": str(bundle_path), "reused": True, **bundle.mapping_stats}
    mapping = mapping_for(feature, config.mapping)
    t0 = time.perf_counter()
    bundle = build_bundle(map_seq, mapping)
    path = bundle_path or out_dir / "bundles" / f"{feature}.safetensors"
    save_bundle(bundle, path)
    return bundle, {
        "bundle": str(path),
        "reused": False,
        "seconds": time.perf_counter() - t0,
        "config": asdict(mapping),
        **bundle.mapping_stats,
    }


def evaluate_track(
    map_seq: PosedSequence,
    query: PosedSequence,
    config: TrackEvalConfig,
    out_dir: Path | str,
    dataset: dict | None = None,
    bundle_path: Path | None = None,
    breaks: set[int] = frozenset(),
) -> TrackResults:
    """breaks: query positions that start a new shot (excluded from jitter)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle, mapping_info = obtain_bundle(map_seq, config, bundle_path, out_dir)
    _, matcher = parse_method(config.method)
    points = metrics.load_model_points(query.mesh_path, query.mesh_scale) if query.mesh_path else None
    runs: dict[str, TrackingRun | PerFrameRun] = {}
    tracker = Tracker(bundle, matcher, config.tracker)
    track_run, poses = run_tracker(tracker, query)
    runs[TRACKING_RUN] = TrackingRun.from_json(
        {**summarize_run(poses, query, points, breaks), **track_run}, TRACKING_RUN
    )
    if config.baseline:
        base_run, poses = run_per_frame(tracker.detector, tracker.localizer, query)
        runs[BASELINE] = PerFrameRun(**summarize_run(poses, query, points, breaks), **base_run)
    results = TrackResults(
        runs=runs,
        method=config.method,
        dataset={
            **(dataset or {}),
            "map_frames": len(map_seq),
            "query_frames": len(query),
            "object": query.name,
            "breaks": sorted(breaks),
        },
        mapping=mapping_info,
        tracker_config=asdict(config.tracker),
        machine=machine_info(),
        gt_box="none: boxes come from the detector or the tracked pose; GT only scores",
    )
    results.save(out_dir / "results.json")
    (out_dir / "results.md").write_text(track_table(results) + "\n")
    return results


def track_rows(results: TrackResults, label: str | None = None) -> list[dict]:
    rows = []
    for name, r in results.runs.items():
        m, j, t = r.metrics, r.jitter, r.timing_ms
        tracking = isinstance(r, TrackingRun)
        # per-frame estimation: every frame is estimated, or lost when it gives no pose
        lost = r.failures / r.frames if r.frames else None
        states = (
            r.states
            if tracking
            else {"tracked": 0.0, "estimated": None if lost is None else 1 - lost, "lost": lost}
        )
        row = {} if label is None else {"object": label}
        row.update(
            {
                "run": name,
                "frames": r.frames,
                "1cm1deg": m["1cm1deg"],
                "3cm3deg": m["3cm3deg"],
                "5cm5deg": m["5cm5deg"],
                "ADD-0.1d": m["add_0.1d"],
                "jitter deg p50": j["deg_p50"],
                "jitter cm p50": j["cm_p50"],
                "tracked": states["tracked"],
                "estimated": states["estimated"],
                "lost": states.get("lost"),
                "tracked 5cm5deg": r.by_state_5cm5deg.get("tracked") if tracking else None,
                "wrong tracked run": r.longest_wrong_tracked if tracking else None,
                "detect ok": r.detection_success,
                "detections": r.detections,
                "ms tracked p50": t.get("tracked", {}).get("p50"),
                "ms tracked p95": t.get("tracked", {}).get("p95"),
                "ms keyframe p50": t.get("keyframe", {}).get("p50"),
                "ms estimated p50": t["estimated"]["p50"],
                "ms estimated p95": t["estimated"]["p95"],
            }
        )
        rows.append(row)
    return rows


def track_table(results: TrackResults) -> str:
    rows = track_rows(results)
    return viz.markdown_table(rows, list(rows[0]) if rows else ["run"])
