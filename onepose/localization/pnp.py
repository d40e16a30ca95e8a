"""Absolute pose from 2D-3D correspondences: LO-RANSAC + refinement (pycolmap, poselib) or P3P RANSAC + LM
(OpenCV). poselib can sample confidence-ordered (PROSAC): the most similar matches are tried first."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import poselib
import pycolmap


@dataclass(frozen=True)
class PnPConfig:
    backend: str = "poselib"  # poselib | pycolmap | opencv
    threshold_px: float = 8.0  # in the pixels of the image the points lie in
    # with progressive sampling a right sample comes early when the scores rank right matches high: on LM-O
    # 1000 trials were as accurate as 10000 uniform ones at 1/16 of the time (bench/results/pnp)
    max_iterations: int = 1000
    # poselib only: trials before the confidence may stop early (the estimator's PROSAC runs them all)
    min_iterations: int = 1000
    confidence: float = 0.9999
    min_inliers: int = 6
    # poselib only: when scores are given, draw samples from the matches in decreasing score order (PROSAC)
    progressive: bool = True


@dataclass
class PnPResult:
    T_cam_obj: np.ndarray | None  # 4x4, None when no pose was found
    inliers: np.ndarray  # (M,) bool
    reprojection_error: float | None  # mean over inliers, pixels

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def solve_pnp(
    points2d: np.ndarray,
    points3d: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    config: PnPConfig,
    scores: np.ndarray | None = None,
) -> PnPResult:
    """scores: (N,) the matches' confidences, higher better; the order progressive sampling follows."""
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
    elif config.backend == "poselib":
        progressive = config.progressive and scores is not None
        order = np.argsort(-np.asarray(scores), kind="stable") if progressive else np.arange(n)
        camera = {
            "model": "PINHOLE",
            "width": image_size[0],
            "height": image_size[1],
            "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        }
        ransac = {
            "max_reproj_error": config.threshold_px,
            "max_iterations": config.max_iterations,
            "min_iterations": min(config.min_iterations, config.max_iterations),
            "success_prob": config.confidence,
            "progressive_sampling": progressive,
            "max_prosac_iterations": config.max_iterations,
            "seed": 0,
        }
        pose, info = poselib.estimate_absolute_pose(p2[order], p3[order], camera, ransac, {})
        inliers = np.zeros(n, bool)
        inliers[order] = np.asarray(info["inliers"], bool)
        if not inliers.any():
            return empty
        T = np.eye(4)
        T[:3] = pose.Rt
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
    if inliers.sum() < config.min_inliers or not np.isfinite(T).all():
        return PnPResult(None, inliers, None)
    p_cam = p3[inliers] @ T[:3, :3].T + T[:3, 3]
    proj = p_cam @ K.T
    err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - p2[inliers], axis=1)
    return PnPResult(T, inliers, float(err.mean()))
