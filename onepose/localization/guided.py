"""Guided re-matching: once a pose is found, match again where the map's points project, and re-solve.

The first match is global: each query keypoint against every 3D point, so a point whose descriptor is
nearly tied with another's is lost, and the PnP threshold must be loose enough for the outliers' spread.
With a pose, each point's image position is known to a few pixels: the best-described keypoint within
`radius_px` of it is a far surer match, and the denser, cleaner set gives the refined pose its precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from onepose.localization.matchers import Correspondences
from onepose.localization.pnp import PnPConfig, PnPResult, solve_pnp


@dataclass(frozen=True)
class GuidedConfig:
    radius_px: float = 6.0  # crop pixels around each projected point
    min_similarity: float = 0.6  # descriptor cosine similarity a guided match needs
    threshold_px: float = 3.0  # the re-solve's RANSAC threshold, crop pixels
    max_iterations: int = 1000  # the guided set is mostly inliers: RANSAC ends in a few trials


def project(points3d: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels of the points and (N,) whether each lies in front of the camera."""
    cam = points3d @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    front = cam[:, 2] > 1e-6
    uv = cam @ K.T
    return uv[:, :2] / np.where(front, uv[:, 2], 1.0)[:, None], front


def guided_matches(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    points3d: np.ndarray,
    point_descriptors: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    image_size: tuple[int, int],
    config: GuidedConfig,
) -> Correspondences:
    """Each projected point's most similar keypoint within the radius, one point per keypoint (its most
    similar), both above min_similarity."""
    uv, front = project(points3d, K, T_cam_obj)
    w, h = image_size
    visible = np.flatnonzero(
        front & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
    )
    if not len(visible) or not len(keypoints):
        return Correspondences.empty()
    near = cKDTree(keypoints).query_ball_point(uv[visible], config.radius_px)
    pairs = [(k, p) for p, ks in zip(visible, near, strict=True) for k in ks]
    if not pairs:
        return Correspondences.empty()
    kp, pt = np.array(pairs).T
    score = np.einsum("nd,nd->n", descriptors[kp], point_descriptors[pt])
    keep = score > config.min_similarity
    kp, pt, score = kp[keep], pt[keep], score[keep]
    order = np.argsort(-score, kind="stable")
    # greedy one-to-one by similarity: a point keeps its best keypoint, a keypoint its best point
    _, first_point = np.unique(pt[order], return_index=True)
    best = order[first_point]
    _, first_kp = np.unique(kp[best], return_index=True)
    best = best[first_kp]
    return Correspondences(
        kp[best].astype(np.int64), pt[best].astype(np.int64), score[best].astype(np.float32)
    )


def guided_resolve(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    points3d: np.ndarray,
    point_descriptors: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    image_size: tuple[int, int],
    config: GuidedConfig,
    min_inliers: int,
) -> tuple[Correspondences, PnPResult] | None:
    """Guided matches and the pose re-solved on them; None when they explain fewer than min_inliers."""
    corr = guided_matches(
        keypoints, descriptors, points3d, point_descriptors, K, T_cam_obj, image_size, config
    )
    if len(corr) < max(min_inliers, 4):
        return None
    pnp = PnPConfig(threshold_px=config.threshold_px, max_iterations=config.max_iterations)
    result = solve_pnp(
        keypoints[corr.keypoint_ids], points3d[corr.point_ids], K, image_size, pnp, corr.scores
    )
    if result.T_cam_obj is None or result.num_inliers < min_inliers:
        return None
    return corr, result
