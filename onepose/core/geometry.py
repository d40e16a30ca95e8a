"""Projections, crops and pose algebra. Poses are 4x4 object-to-camera (OpenCV axes)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from onepose.core.sequence import Box3D


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, T_cam_obj: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of object-frame points."""
    p_cam = transform(T_cam_obj, points)
    depth = p_cam[:, 2]
    uv = p_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    return uv, depth


def camera_center(T_cam_obj: np.ndarray) -> np.ndarray:
    """Camera centre in the object frame."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    return -R.T @ t


def inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (float(np.sum(R_a * R_b)) - 1) / 2  # trace(R_a R_b^T), without the matrix product
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def box_from_projection(K: np.ndarray, T_cam_obj: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Tight 2D box [x0, y0, x1, y1] around the projected 3D box corners."""
    uv, _ = project(K, T_cam_obj, corners)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def square_box(box2d: np.ndarray, scale: float = 1.0, min_size: float = 16.0) -> np.ndarray:
    """Square box with the same centre, side = scale * longer side (the crop keeps the aspect)."""
    x0, y0, x1, y1 = box2d
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(x1 - x0, y1 - y0, min_size) * scale / 2
    return np.array([cx - half, cy - half, cx + half, cy + half])


def crop_affine(box2d: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """3x3 affine mapping original pixels into a crop of `size` = (width, height) covering box2d.

    Pixel centres sit at integers, so the box edges x0 and x1 map to -0.5 and width - 0.5.
    """
    x0, y0, x1, y1 = box2d
    w, h = size
    sx, sy = w / (x1 - x0), h / (y1 - y0)
    return np.array([[sx, 0, -sx * x0 - 0.5], [0, sy, -sy * y0 - 0.5], [0, 0, 1.0]])


def crop(
    image: np.ndarray, K: np.ndarray, box2d: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop and resize `image` to the box; returns (crop, K of the crop, 3x3 crop-from-image affine)."""
    A = crop_affine(box2d, size)
    out = cv2.warpAffine(
        image, A[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return out, A @ K, A


def object_crop_box(K: np.ndarray, T_cam_obj: np.ndarray, box: Box3D) -> np.ndarray:
    """Square 2D box around the projected 3D box: the crop used for mapping and for GT-box queries."""
    return square_box(box_from_projection(K, T_cam_obj, box.corners()))
