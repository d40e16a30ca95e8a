"""Tracks from pairwise matches, epipolar verification and triangulation with fixed, known poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def fundamental_from_poses(K0: np.ndarray, T0: np.ndarray, K1: np.ndarray, T1: np.ndarray) -> np.ndarray:
    """F with x1^T F x0 = 0 for object-to-camera poses T0, T1."""
    T10 = T1 @ np.linalg.inv(T0)
    R, t = T10[:3, :3], T10[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)


def epipolar_distance(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels (max of the two images)."""
    h0 = np.hstack([x0, np.ones((len(x0), 1))])
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    l1 = h0 @ F.T  # lines in image 1
    l0 = h1 @ F  # lines in image 0
    num = np.abs(np.sum(h1 * l1, axis=1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0, d1)


def build_tracks(
    num_keypoints: list[int], pair_matches: dict[tuple[int, int], np.ndarray]
) -> list[np.ndarray]:
    """Connected components of the match graph; each track is an (M, 2) array of (image, keypoint)."""
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)])
    rows, cols = [], []
    for (i, j), m in pair_matches.items():
        rows.append(offsets[i] + m[:, 0])
        cols.append(offsets[j] + m[:, 1])
    if not rows:
        return []
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    n = int(offsets[-1])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    nodes = np.unique(np.concatenate([rows, cols]))
    labels = labels[nodes]
    order = np.argsort(labels, kind="stable")
    nodes, labels = nodes[order], labels[order]
    splits = np.flatnonzero(np.diff(labels)) + 1
    image_of = np.searchsorted(offsets, nodes, side="right") - 1
    tracks = []
    for group_nodes, group_images in zip(np.split(nodes, splits), np.split(image_of, splits), strict=True):
        if len(group_nodes) >= 2:
            tracks.append(np.stack([group_images, group_nodes - offsets[group_images]], 1))
    return tracks


@dataclass(frozen=True)
class TriangulationConfig:
    max_reprojection_px: float = 4.0  # crop pixels
    min_angle_deg: float = 1.0
    min_track_length: int = 2


@dataclass
class TriangulatedPoints:
    xyz: np.ndarray  # (P, 3)
    tracks: list[np.ndarray]  # per point (M, 2) image, keypoint (one keypoint per image)
    reprojection_error: np.ndarray  # (P,) mean, pixels


def triangulate_tracks(
    tracks: list[np.ndarray],
    keypoints: list[np.ndarray],
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    image_sizes: list[tuple[int, int]],
    config: TriangulationConfig,
) -> TriangulatedPoints:
    """LO-RANSAC triangulation of every track (pycolmap) with fixed poses and intrinsics.

    Observations that disagree with the consensus are dropped from the track; when a track holds several
    keypoints of one image, the one with the lowest reprojection error stays.
    """
    cameras = [
        pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
        for k, (w, h) in zip(K, image_sizes, strict=True)
    ]
    rigids = [pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3]) for T in T_cam_obj]
    options = pycolmap.EstimateTriangulationOptions()
    options.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    options.ransac.max_error = config.max_reprojection_px
    options.ransac.random_seed = 0
    options.min_tri_angle = np.radians(config.min_angle_deg)
    xyz, kept, errors = [], [], []
    for track in tracks:
        if len(np.unique(track[:, 0])) < config.min_track_length:
            continue
        points2d = np.stack([keypoints[i][k] for i, k in track]).astype(np.float64)
        result = pycolmap.estimate_triangulation(
            points2d, [rigids[i] for i in track[:, 0]], [cameras[i] for i in track[:, 0]], options
        )
        if result is None:
            continue
        X = result["xyz"]
        inl = np.asarray(result["inliers"], bool)
        obs, pts = track[inl], points2d[inl]
        p_cam = np.einsum("nij,j->ni", T_cam_obj[obs[:, 0], :3, :3], X) + T_cam_obj[obs[:, 0], :3, 3]
        if np.any(p_cam[:, 2] <= 0):
            continue
        proj = np.einsum("nij,nj->ni", K[obs[:, 0]], p_cam)
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - pts, axis=1)
        best = {}
        for (img, kp), e in zip(obs, err, strict=True):
            if img not in best or e < best[img][1]:
                best[img] = (kp, e)
        if len(best) < config.min_track_length:
            continue
        xyz.append(X)
        kept.append(np.array([[img, kp] for img, (kp, _) in sorted(best.items())], np.int64))
        errors.append(float(np.mean([e for _, e in best.values()])))
    return TriangulatedPoints(np.array(xyz, np.float64).reshape(-1, 3), kept, np.array(errors, np.float64))
