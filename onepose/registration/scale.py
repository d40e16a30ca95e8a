"""Metric scale of a reconstruction: from a ChArUco marker board in view, or from one known dimension.

Board: its inner corners are detected (OpenCV ArUco) in every registered frame, triangulated with the
reconstruction's poses, and a similarity from the board's known corner layout to the triangulated corners
gives metres per reconstruction unit. Each frame's own board pose (PnP against the metric layout) gives a
per-frame estimate, whose spread is reported as the scale's uncertainty.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from onepose.core.geometry import camera_center
from onepose.core.scan import BoardSpec
from onepose.core.sequence import Box3D, DataError

MIN_BOARD_FRAMES = 3
MIN_CORNERS = 6  # per frame


@dataclass(frozen=True)
class ScaleEstimate:
    metres_per_unit: float
    spread: float  # relative: std / estimate over the frames that saw the board (0 for a given dimension)
    frames: int  # frames that saw the board


def detect_board(image: np.ndarray, spec: BoardSpec, detector: cv2.aruco.CharucoDetector | None = None):
    """(corner ids (M,), pixel positions (M, 2)) of the board's inner corners found in an RGB image."""
    detector = detector or cv2.aruco.CharucoDetector(spec.board())
    corners, ids, _, _ = detector.detectBoard(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    if ids is None:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    return ids.reshape(-1).astype(np.int64), corners.reshape(-1, 2).astype(np.float64)


def triangulate_linear(K: np.ndarray, T_cam_world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """DLT triangulation of one point from its pixels in several posed views."""
    rows = []
    for K_i, T, (u, v) in zip(K, T_cam_world, pixels, strict=True):
        P = K_i @ T[:3]
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    X = np.linalg.svd(np.array(rows))[2][-1]
    return X[:3] / X[3]


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising |target - (s R source + t)|^2 (Umeyama 1991)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    U, S, Vt = np.linalg.svd(b.T @ a / len(source))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, mu_t - s * R @ mu_s


def board_scale(
    load_image: Callable[[int], np.ndarray],
    K: np.ndarray,
    T_cam_world: np.ndarray,
    frames: list[int],
    spec: BoardSpec,
) -> ScaleEstimate:
    """Metres per reconstruction unit from the board seen in `frames` (registered frame indices)."""
    board = spec.board()
    layout = board.getChessboardCorners().astype(np.float64)  # (C, 3) metres, board frame
    detector = cv2.aruco.CharucoDetector(board)
    seen: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i in frames:
        ids, pixels = detect_board(load_image(i), spec, detector)
        if len(ids) >= MIN_CORNERS:
            seen[i] = (ids, pixels)
    if len(seen) < MIN_BOARD_FRAMES:
        raise DataError(
            f"marker board: found in {len(seen)} registered frames, at least {MIN_BOARD_FRAMES} are needed "
            f"(a {spec.squares_x}x{spec.squares_y} {spec.dictionary} board was promised)"
        )
    observations: dict[int, list[tuple[int, np.ndarray]]] = {}
    for i, (ids, pixels) in seen.items():
        for c, px in zip(ids, pixels, strict=True):
            observations.setdefault(int(c), []).append((i, px))
    corner_ids, world = [], []
    for c, obs in observations.items():
        if len(obs) >= 2:
            views = [i for i, _ in obs]
            corner_ids.append(c)
            world.append(triangulate_linear(K[views], T_cam_world[views], np.stack([p for _, p in obs])))
    if len(corner_ids) < MIN_CORNERS:
        raise DataError(f"marker board: only {len(corner_ids)} corners were seen in two frames or more")
    s, R, t = umeyama(layout[corner_ids], np.stack(world))  # reconstruction = s R board + t
    per_frame = []
    for i, (ids, pixels) in seen.items():
        spread_2d = np.linalg.svd(layout[ids, :2] - layout[ids, :2].mean(0), compute_uv=False)
        if spread_2d[-1] < 0.5 * spec.square_length_m:  # corners along one line: no pose from them
            continue
        ok, rvec, tvec = cv2.solvePnP(layout[ids], pixels, K[i], None, flags=cv2.SOLVEPNP_IPPE)
        if not ok or not np.all(np.isfinite(tvec)):
            continue
        R_cb = cv2.Rodrigues(rvec)[0]
        metric = np.linalg.norm(-R_cb.T @ tvec.reshape(3))  # camera to the board's origin, metres
        in_board = R.T @ (camera_center(T_cam_world[i]) - t) / s  # the same, in metres if s is right
        units = np.linalg.norm(in_board) * s
        per_frame.append(metric / units)
    estimate = 1.0 / s
    spread = float(np.std(per_frame) / estimate) if per_frame else float("nan")
    return ScaleEstimate(estimate, spread, len(seen))


def dimension_scale(box: Box3D, axis: str, length_m: float) -> ScaleEstimate:
    """Metres per unit from one known dimension of the found box: its longer side ("length"), its shorter
    side ("width") or its height."""
    size = box.max - box.min
    length, width = max(size[0], size[1]), min(size[0], size[1])
    measured = {"length": length, "width": width, "height": size[2]}[axis]
    return ScaleEstimate(length_m / float(measured), 0.0, 0)
