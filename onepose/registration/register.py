"""Registration: an unposed or box-less scan -> a posed scan in the object's own frame, ready for mapping.

sfm    camera poses and points (pycolmap); posed scans keep their poses and use the model's points only
box    the object's box and frame from the points (onepose.registration.box)
scale  metres per unit: the poses' own (posed), a marker board, a known dimension, or object units
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from onepose.core.geometry import camera_center
from onepose.core.scan import ScaleSource, ScanInput, ScanKind
from onepose.core.sequence import Box3D, DataError, PosedSequence, read_image
from onepose.registration.box import BoxConfig, convergence_point, find_box, points_in_boxes
from onepose.registration.scale import ScaleEstimate, board_scale, dimension_scale, umeyama
from onepose.registration.sfm import SfMConfig, SfMResult, reconstruct

Progress = Callable[[str, float], None]  # (stage, fraction of the registration in [0, 1])
MIN_FRAMES = 8  # fewer frames cannot be registered reliably


@dataclass(frozen=True)
class RegistrationConfig:
    sfm: SfMConfig = SfMConfig()
    box: BoxConfig = field(default_factory=BoxConfig)
    max_pose_residual: float = 0.05  # posed scans: SfM centres off the given ones, share of camera distance
    # registered frames whose optical axis misses what the others look at by more than this are dropped:
    # repeated textures can register a frame turned half around
    max_off_axis_deg: float = 35.0


@dataclass
class Registration:
    sequence: PosedSequence  # the registered frames, object frame, metres (object units when unscaled)
    report: dict  # what the API reports: frames, registered share, scale source and its spread, units


def register_scan(
    scan: ScanInput, config: RegistrationConfig = RegistrationConfig(), progress: Progress | None = None
) -> Registration:
    if scan.kind == ScanKind.POSED:
        raise DataError("a posed scan with a box needs no registration")
    if len(scan.image_paths) < MIN_FRAMES:
        raise DataError(
            f"{scan.kind.value} scan: {len(scan.image_paths)} frames; at least {MIN_FRAMES} are needed"
        )
    t0 = time.perf_counter()
    if progress:
        progress("sfm", 0.0)
    sfm = reconstruct(scan.image_paths, scan.K, config.sfm)
    return register_model(scan, sfm, config, progress, {"sfm_s": time.perf_counter() - t0})


def register_model(
    scan: ScanInput,
    sfm: SfMResult,
    config: RegistrationConfig = RegistrationConfig(),
    progress: Progress | None = None,
    times: dict | None = None,
) -> Registration:
    """Registration of `scan` from its reconstruction (the steps after SfM): one reconstruction of a scene
    can register each of its objects, told apart by their 2D boxes (scan.boxes2d)."""
    times = dict(times or {})
    t0 = time.perf_counter() - sum(times.values())
    registered = looking_at_the_object(sfm.T_cam_world, np.flatnonzero(sfm.registered), config)
    share = len(registered) / len(scan.image_paths)
    if share < config.sfm.min_registered_share:
        raise DataError(
            f"structure from motion registered {len(registered)} of {len(scan.image_paths)} frames "
            f"({share:.0%}, in {sfm.num_models} separate models); too little parallax or texture, or frames "
            "that do not overlap"
        )
    points = sfm.points
    report: dict = {
        "kind": scan.kind.value,
        "frames": len(scan.image_paths),
        "registered_frames": int(len(registered)),
        "dropped_frames": int(sfm.registered.sum() - len(registered)),
        "registered_share": share,
        "models": sfm.num_models,
        "sfm_points": int(len(points)),
        "sfm_reprojection_px": sfm.mean_reprojection_px,
    }
    if scan.kind == ScanKind.POSED_NO_BOX:
        T_cam_world, K = scan.T_cam_world, scan.K
        # the model's points into the given world: the similarity taking its cameras onto the given ones
        given = np.stack([camera_center(T) for T in T_cam_world[registered]])
        found = np.stack([camera_center(T) for T in sfm.T_cam_world[registered]])
        s, R, t = umeyama(found, given)
        points = s * points @ R.T + t
        residual = np.linalg.norm(s * found @ R.T + t - given, axis=1)
        reach = np.median(np.linalg.norm(given - given.mean(0), axis=1))
        report["pose_residual"] = float(np.median(residual) / reach)
        if report["pose_residual"] > config.max_pose_residual:
            raise DataError(
                "the given camera poses disagree with structure from motion by "
                f"{report['pose_residual']:.0%} of "
                "the camera distance; check their convention (world-to-camera, OpenCV axes, metres)"
            )
    else:
        T_cam_world, K = sfm.T_cam_world, sfm.K
    if progress:
        progress("box", 0.8)
    t1 = time.perf_counter()
    cue = None
    if scan.boxes2d is not None and not np.isnan(scan.boxes2d[registered]).all():
        cue = points_in_boxes(points, K[registered], T_cam_world[registered], scan.boxes2d[registered])
        report["points_in_2d_boxes"] = int(cue.sum())
    up = world_up(T_cam_world[registered], None if scan.gravity is None else scan.gravity[registered])
    report["up"] = "support plane" if up is None else "gravity"
    box = find_box(points, T_cam_world[registered], config.box, up=up, cue=cue)
    times["box_s"] = time.perf_counter() - t1
    if progress:
        progress("scale", 0.9)
    scale = _scale(scan, box.tight, K, T_cam_world, registered)
    metres_per_unit = scale.metres_per_unit
    T_cam_obj = T_cam_world[registered] @ box.T_world_obj
    T_cam_obj[:, :3, 3] *= metres_per_unit
    box_m = Box3D(box.box.min * metres_per_unit, box.box.max * metres_per_unit)
    tight_m = Box3D(box.tight.min * metres_per_unit, box.tight.max * metres_per_unit)
    report.update(
        scale_source="metric" if scan.kind == ScanKind.POSED_NO_BOX else scan.scale.kind,
        metres_per_unit=metres_per_unit,
        scale_spread=scale.spread,
        scale_frames=scale.frames,
        units="object units" if scan.kind == ScanKind.UNPOSED and scan.scale.kind == "none" else "metres",
        box_points=box.num_points,
        box={"min": box_m.min.tolist(), "max": box_m.max.tolist()},
        object_size=(tight_m.max - tight_m.min).tolist(),
        seconds={**times, "total_s": time.perf_counter() - t0},
    )
    sequence = PosedSequence(
        name=scan.name,
        image_paths=[scan.image_paths[i] for i in registered],
        K=K[registered],
        T_cam_obj=T_cam_obj,
        box=box_m,
        frame_ids=[scan.frame_ids[i] for i in registered],
        extra={"units": report["units"]},
    )
    return Registration(sequence, report)


def looking_at_the_object(
    T_cam_world: np.ndarray, registered: np.ndarray, config: RegistrationConfig
) -> np.ndarray:
    """The registered frames that look at the point the scan converges on (found again without the others)."""
    keep = registered
    for _ in range(3):
        target = convergence_point(T_cam_world[keep])
        axes = T_cam_world[registered, 2, :3]
        to_target = target - np.stack([camera_center(T) for T in T_cam_world[registered]])
        cos = np.einsum("ij,ij->i", axes, to_target) / np.linalg.norm(to_target, axis=1)
        keep = registered[cos > np.cos(np.radians(config.max_off_axis_deg))]
        if len(keep) < 2:
            return keep
    return keep


def world_up(T_cam_world: np.ndarray, gravity: np.ndarray | None) -> np.ndarray | None:
    """Up in the world frame from the frames' gravity in their cameras (None when no frame has it)."""
    if gravity is None or np.isnan(gravity).all():
        return None
    known = ~np.isnan(gravity).any(axis=1)
    down = np.einsum("nji,nj->ni", T_cam_world[known, :3, :3], gravity[known])  # R^T g: into the world
    up = -down.mean(axis=0)
    return up / np.linalg.norm(up)


def _scale(
    scan: ScanInput, box, K: np.ndarray, T_cam_world: np.ndarray, registered: np.ndarray
) -> ScaleEstimate:
    source: ScaleSource = scan.scale
    if scan.kind == ScanKind.POSED_NO_BOX:
        return ScaleEstimate(1.0, 0.0, 0)
    if source.kind == "board":
        return board_scale(
            lambda i: read_image(scan.image_paths[i]), K, T_cam_world, list(registered), source.board
        )
    if source.kind == "dimension":
        return dimension_scale(box, source.dimension_axis, source.dimension_m)
    return ScaleEstimate(1.0 / box.diagonal, float("nan"), 0)  # object units: the object's diagonal is 1
