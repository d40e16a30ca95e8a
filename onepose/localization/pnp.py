"""Absolute pose from 2D-3D correspondences: LO-RANSAC + refinement (pycolmap) or P3P RANSAC + LM (OpenCV)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap


@dataclass(frozen=True)
class PnPConfig:
    backend: str = "pycolmap"  # pycolmap | opencv
    threshold_px: float = 8.0  # in crop pixels
    max_iterations: int = 10000
    confidence: float = 0.9999
    min_inliers: int = 6


@dataclass
class PnPResult:
    T_cam_obj: np.ndarray | None  # 4x4, None when no pose was found
    inliers: np.ndarray  # (M,) bool
    reprojection_error: float | None  # mean over inliers, pixels

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def solve_pnp(
    points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, image_size: tuple[int, int], config: PnPConfig
) -> PnPResult:
    n = len(points2d)
    empty = PnPResult(None, np.zeros(n, bool), None)
    if n < 4:
        return empty
    p2, p3 = np.ascontiguousarray(points2d, np.float64), np.ascontiguousarray(points3d, np.float64)
    if config.backend == "pycolmap":
        camera = pycolmap.Camera(
            model="PINHOLE",
            width=image_size[0],
            height=image_size[1],
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )
        options = pycolmap.AbsolutePoseEstimationOptions()
        options.ransac.max_error = config.threshold_px
        options.ransac.max_num_trials = config.max_iterations
        options.ransac.confidence = config.confidence
        options.ransac.random_seed = 0
        result = pycolmap.estimate_and_refine_absolute_pose(p2, p3, camera, options)
        if result is None:
            return empty
        T = np.eye(4)
        T[:3] = result["cam_from_world"].matrix()
        inliers = np.asarray(result["inlier_mask"], bool)
    elif config.backend == "opencv":
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            p3,
            p2,
            K,
            None,
            iterationsCount=config.max_iterations,
            reprojectionError=config.threshold_px,
            confidence=config.confidence,
            flags=cv2.SOLVEPNP_P3P,
        )
        if not ok or idx is None:
            return empty
        inliers = np.zeros(n, bool)
        inliers[idx.ravel()] = True
        rvec, tvec = cv2.solvePnPRefineLM(p3[inliers], p2[inliers], K, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
    else:
        raise ValueError(f"unknown PnP backend {config.backend!r}")
    if inliers.sum() < config.min_inliers:
        return PnPResult(None, inliers, None)
    p_cam = p3[inliers] @ T[:3, :3].T + T[:3, 3]
    proj = p_cam @ K.T
    err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - p2[inliers], axis=1)
    return PnPResult(T, inliers, float(err.mean()))
