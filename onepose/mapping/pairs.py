"""Image pairs for mapping, chosen from the known camera poses."""

from __future__ import annotations

import numpy as np

from onepose.core.geometry import camera_center


def pairs_from_poses(
    T_cam_obj: np.ndarray,
    num_neighbors: int = 10,
    min_rotation_deg: float = 10.0,
    max_rotation_deg: float = 75.0,
) -> list[tuple[int, int]]:
    """For each view, its nearest cameras (by centre distance) among views rotated by [min, max] degrees.

    The minimum keeps real baselines on slow sequences; the maximum drops pairs that cannot match.
    """
    centers = np.stack([camera_center(T) for T in T_cam_obj])
    R = T_cam_obj[:, :3, :3]
    cos = (np.einsum("aij,bij->ab", R, R) - 1) / 2  # trace(R_a R_b^T)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    valid = (angle >= min_rotation_deg) & (angle <= max_rotation_deg)
    pairs = set()
    for i in range(len(T_cam_obj)):
        candidates = np.flatnonzero(valid[i])
        for j in candidates[np.argsort(dist[i, candidates])][:num_neighbors]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)
