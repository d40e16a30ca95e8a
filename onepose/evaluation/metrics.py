"""Pose accuracy as OnePose and BOP report it.

A frame without a pose (None, or any NaN in it) is a failure: its errors are NaN, it fails every
threshold, and it stays in every denominator, so methods that give up are not flattered.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from onepose.core.geometry import rotation_angle_deg, transform
from onepose.core.sequence import DataError


def has_pose(T: np.ndarray | None) -> bool:
    return T is not None and bool(np.all(np.isfinite(T)))


def pose_errors(T_pred: np.ndarray | None, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in cm, rotation error in degrees); NaN for a failed prediction."""
    if not has_pose(T_pred):
        return np.nan, np.nan
    t_err_cm = float(np.linalg.norm(T_pred[:3, 3] - T_gt[:3, 3]) * 100)
    return t_err_cm, rotation_angle_deg(T_pred[:3, :3], T_gt[:3, :3])


def cmdeg_success(t_err_cm, R_err_deg, k: float):
    """True where both errors are strictly below k; None / NaN errors are failures. Scalars or arrays."""
    t, R = _errors(t_err_cm), _errors(R_err_deg)
    ok = (t < k) & (R < k)  # NaN compares False
    return bool(ok) if ok.ndim == 0 else ok


def add_error(T_pred: np.ndarray | None, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean distance between model points under the two poses (units of the points/poses)."""
    if not has_pose(T_pred):
        return np.nan
    return float(np.linalg.norm(transform(T_pred, points) - transform(T_gt, points), axis=1).mean())


def adds_error(T_pred: np.ndarray | None, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: mean distance from each GT-posed point to the closest predicted-posed point (BOP toolkit)."""
    if not has_pose(T_pred):
        return np.nan
    distances, _ = cKDTree(transform(T_pred, points)).query(transform(T_gt, points), k=1)
    return float(distances.mean())


def load_model_points(
    mesh_path: Path | str, scale: float = 1.0, max_points: int = 4096, seed: int = 0
) -> np.ndarray:
    """Model vertices in metres (times `scale`), at most max_points, chosen by a seeded draw so runs agree."""
    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise DataError(f"{mesh_path}: model file is missing")
    try:
        loaded = trimesh.load(mesh_path, process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise DataError(f"{mesh_path}: cannot read model ({e})") from e
    # a mesh, a point cloud (PLY without faces) or a scene of them (multi-material OBJ)
    geometries = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    vertices = np.concatenate(
        [np.asarray(g.vertices, np.float64).reshape(-1, 3) for g in geometries] or [np.empty((0, 3))]
    )
    if len(vertices) == 0:
        raise DataError(f"{mesh_path}: model has no vertices")
    if not np.all(np.isfinite(vertices)):
        raise DataError(f"{mesh_path}: model vertices contain NaN or infinity")
    if len(vertices) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(vertices), max_points, replace=False))
        vertices = vertices[keep]
    return vertices * scale


def frame_errors(
    records: list[tuple[np.ndarray | None, np.ndarray]],
    points: np.ndarray | None = None,
    symmetric: bool = False,
) -> dict[str, np.ndarray]:
    """Per-frame t_err_cm, R_err_deg and (with model points) add in metres; NaN for failed frames."""
    t_err, R_err = np.array([pose_errors(T_pred, T_gt) for T_pred, T_gt in records], float).reshape(-1, 2).T
    errors = {"t_err_cm": t_err, "R_err_deg": R_err}
    if points is not None:
        distance = adds_error if symmetric else add_error
        errors["add"] = np.array([distance(T_pred, T_gt, points) for T_pred, T_gt in records], float)
    return errors


def summarize(
    records: list[tuple[np.ndarray | None, np.ndarray]],
    diameter: float | None,
    thresholds: tuple[float, ...] = (1, 3, 5),
    points: np.ndarray | None = None,
    symmetric: bool = False,
) -> dict:
    """Success rates over ALL frames, plus medians over the frames that have a pose.

    records: per frame (T_pred or None, T_gt), metres. "add_0.1d" uses ADD-S when `symmetric`,
    and is None without model points or diameter; every rate is None when there are no frames.
    """
    errors = frame_errors(records, points, symmetric)
    t_err, R_err = errors["t_err_cm"], errors["R_err_deg"]
    n = len(records)
    metrics: dict[str, float | None] = {
        f"{k:g}cm{k:g}deg": _fraction(cmdeg_success(t_err, R_err, k), n) for k in thresholds
    }
    add = errors.get("add")
    metrics["add_0.1d"] = None if add is None or diameter is None else _fraction(add < 0.1 * diameter, n)
    return {
        "frames": n,
        "failures": int(np.isnan(t_err).sum()),
        "metrics": metrics,
        "median_t_err_cm": _median(t_err),
        "median_R_err_deg": _median(R_err),
        "median_add_cm": None if add is None else _median(add * 100),
    }


def accuracy_curve(errors, thresholds) -> np.ndarray:
    """Fraction of ALL frames with error strictly below each threshold (NaN / None = failure).

    For the k cm-k deg curve pass np.maximum(t_err_cm, R_err_deg): both are below k iff their max is.
    """
    errors = _errors(errors).reshape(-1)
    thresholds = np.asarray(thresholds, float)
    if len(errors) == 0:
        return np.zeros(len(thresholds))
    return (errors[None, :] < thresholds[:, None]).mean(axis=1)


def percentiles(values_ms) -> dict[str, float | None]:
    """Median and 90th percentile of timings (None when there are none)."""
    values = _errors(values_ms).reshape(-1)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return {"p50": None, "p90": None}
    p50, p90 = np.percentile(values, [50, 90])
    return {"p50": float(p50), "p90": float(p90)}


def _errors(values) -> np.ndarray:
    """Float array with NaN where a value is None."""
    array = np.asarray(values, dtype=object)
    return np.vectorize(lambda v: np.nan if v is None else float(v), otypes=[float])(array)


def _fraction(mask: np.ndarray, n: int) -> float | None:
    return float(np.sum(mask) / n) if n else None


def _median(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else None
