"""Cheap checks of an anchored pose: follow the estimator's last inliers into the frame by optical flow.

An anchored object (onepose.tracking.anchor) is checked every half second. A full estimate costs tens of
milliseconds of both cores; most checks only confirm that the object is still where the anchor says. So the
2D keypoints of the last estimate's inliers (the reference) are followed from the reference frame into the
checked frame by pyramidal Lucas-Kanade, seeded where the anchored pose projects their 3D points, and the pose
is refined on them: a few milliseconds.

The check only ever confirms. Points lost by the flow, failing the forward-backward check, whose patch no
longer looks like the reference's (the object gone, an occluder), or too few of them fitting one pose close to
the anchored one: the result is inconclusive and the caller runs the estimator, which decides about moves,
occlusions and drops as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from onepose.core import geometry
from onepose.localization.localizer import LocalizationResult
from onepose.tracking.tracker import pose_change


@dataclass(frozen=True)
class FlowCheckConfig:
    window: int = 21
    levels: int = 3
    max_fb_error_px: float = 1.0  # forward-backward flow disagreement
    # LK's mean absolute grey-level difference between a point's reference patch and where it ended: a patch
    # that now shows the background or an occluder differs by far more than lighting and viewpoint make it
    max_patch_error: float = 20.0
    max_residual_px: float = 3.0  # reprojection error of a point under the refined pose
    min_points: int = 20  # fitting points a confirmation needs ...
    min_share: float = 0.5  # ... and this share of the reference's points
    # a refined pose farther than this from the anchored one is not confirmed: the estimator looks
    max_change_deg: float = 5.0
    max_change_diameters: float = 0.1


@dataclass(frozen=True)
class FlowReference:
    """The estimator's inliers on the frame it last confirmed the anchor on."""

    gray: np.ndarray  # (H, W) uint8
    uv: np.ndarray  # (N, 2) float32, pixels of that frame
    xyz: np.ndarray  # (N, 3) float64, their 3D points in the object frame


@dataclass(frozen=True)
class FlowCheck:
    T_cam_obj: np.ndarray | None  # the confirmed pose refined on the followed points; None: inconclusive
    followed: int  # points the flow followed (forward-backward and patch checks passed)
    fitting: int  # ... that fit the refined pose


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def flow_reference(
    image: np.ndarray, estimate: LocalizationResult, points3d: np.ndarray, config: FlowCheckConfig
) -> FlowReference | None:
    """The reference of an estimate's inliers on its image; None when it has too few to confirm anything
    with."""
    if estimate.correspondences is None or estimate.inliers is None or estimate.keypoints_image is None:
        return None
    inliers = estimate.inliers
    if inliers.sum() < config.min_points:
        return None
    return FlowReference(
        to_gray(image),
        estimate.keypoints_image[inliers].astype(np.float32),
        points3d[estimate.correspondences.point_ids[inliers]].astype(np.float64),
    )


def flow_check(
    reference: FlowReference,
    gray: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    diameter: float,
    config: FlowCheckConfig = FlowCheckConfig(),
) -> FlowCheck:
    """Confirm (and refine) the anchored pose T_cam_obj on `gray` from the reference's points."""
    guess, depth = geometry.project(K, T_cam_obj, reference.xyz)
    h, w = gray.shape[:2]
    seen = (depth > 0) & np.isfinite(guess).all(1)
    seen &= (guess[:, 0] >= 0) & (guess[:, 0] < w) & (guess[:, 1] >= 0) & (guess[:, 1] < h)
    if seen.sum() < config.min_points:
        return FlowCheck(None, 0, 0)
    p0 = reference.uv[seen]
    params = {
        "winSize": (config.window, config.window),
        "maxLevel": config.levels,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
        "flags": cv2.OPTFLOW_USE_INITIAL_FLOW,
    }
    p1, status, error = cv2.calcOpticalFlowPyrLK(
        reference.gray, gray, p0, guess[seen].astype(np.float32).copy(), **params
    )
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(gray, reference.gray, p1, p0.copy(), **params)
    followed = (
        (status[:, 0] == 1)
        & (status_back[:, 0] == 1)
        & (np.linalg.norm(back - p0, axis=1) <= config.max_fb_error_px)
        & (error[:, 0] <= config.max_patch_error)
    )
    xyz, uv = reference.xyz[seen][followed], p1[followed].astype(np.float64)
    needed = max(config.min_points, config.min_share * len(reference.uv))
    if len(uv) < needed:
        return FlowCheck(None, len(uv), 0)
    rvec, _ = cv2.Rodrigues(T_cam_obj[:3, :3])
    tvec = T_cam_obj[:3, 3].reshape(3, 1).copy()
    fitting = np.ones(len(uv), bool)
    for _ in range(2):  # refine, drop the points that do not fit, refine on the rest
        rvec, tvec = cv2.solvePnPRefineLM(xyz[fitting], uv[fitting], K, None, rvec, tvec)
        projected, _ = cv2.projectPoints(xyz, rvec, tvec, K, None)
        fitting = np.linalg.norm(projected[:, 0] - uv, axis=1) <= config.max_residual_px
        if fitting.sum() < needed:
            return FlowCheck(None, len(uv), int(fitting.sum()))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
    rot, trans = pose_change(T, T_cam_obj)
    if rot > config.max_change_deg or trans > config.max_change_diameters * diameter:
        return FlowCheck(None, len(uv), int(fitting.sum()))
    return FlowCheck(T, len(uv), int(fitting.sum()))
