"""Camera intrinsics and trajectories for synthetic scans (poses object-to-camera, OpenCV axes)."""

from __future__ import annotations

import numpy as np


def camera_matrix(image_size: tuple[int, int] = (640, 480), fov_deg: float = 60.0) -> np.ndarray:
    """Pinhole K (OpenCV, pixel centres at integers) with the given horizontal field of view."""
    w, h = image_size
    f = w / 2 / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def look_at(
    eye: np.ndarray,
    target: np.ndarray,
    roll_deg: float = 0.0,
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """Object-to-camera pose (OpenCV axes) of a camera at `eye` looking at `target`, image up ~ `up`,
    then rolled."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    roll = np.radians(roll_deg)
    x, y = np.cos(roll) * x + np.sin(roll) * y, -np.sin(roll) * x + np.cos(roll) * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def orbit_poses(
    n: int,
    radius: float | tuple[float, float] = 0.6,
    elevation_deg: tuple[float, float] = (20.0, 50.0),
    rings: int = 2,
    waves: float = 2.0,
    azimuth_offset_deg: float = 0.0,
    elevation_jitter_deg: float = 0.0,
    roll_deg: float = 0.0,
    look_jitter: float = 0.0,
    center: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    seed: int = 0,
) -> np.ndarray:
    """(n, 4, 4) object-to-camera poses on orbits around `center`, each ring a full 360 deg turn.

    rings >= 2: rings at elevations evenly spaced over the elevation_deg range, frames split evenly and
    interleaved in azimuth. rings == 1: one turn whose elevation oscillates over the range `waves` times.
    Per frame: radius uniform in the range (or fixed), elevation jitter, roll uniform in +-roll_deg, and
    a look-at point offset by up to look_jitter metres per axis.
    """
    rng = np.random.default_rng(seed)
    lo, hi = elevation_deg
    counts = [n // rings + (r < n % rings) for r in range(rings)]
    azimuth, elevation = [], []
    for r, m in enumerate(counts):
        turn = np.arange(m) / m
        azimuth.append(360 * turn + azimuth_offset_deg + r * 360 / max(m, 1) / rings)
        if rings == 1:
            elevation.append((lo + hi) / 2 + (hi - lo) / 2 * np.sin(2 * np.pi * waves * turn))
        else:
            elevation.append(np.full(m, lo + (hi - lo) * r / (rings - 1)))
    azimuth, elevation = np.radians(np.concatenate(azimuth)), np.concatenate(elevation)
    elevation = np.radians(np.clip(elevation + rng.uniform(-1, 1, n) * elevation_jitter_deg, -85, 85))
    dist = np.full(n, float(radius)) if np.ndim(radius) == 0 else rng.uniform(*radius, n)
    center = np.asarray(center, float)
    direction = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1
    )
    targets = center + rng.uniform(-1, 1, (n, 3)) * look_jitter
    rolls = rng.uniform(-1, 1, n) * roll_deg
    return np.stack([look_at(center + d * direction[i], targets[i], rolls[i]) for i, d in enumerate(dist)])
