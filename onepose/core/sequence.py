"""The in-memory posed sequence that every reader produces and every pipeline step consumes."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np


class DataError(ValueError):
    """Invalid input data; the message names the offending file and the problem."""


@dataclass(frozen=True)
class Box3D:
    """Axis-aligned 3D box in the object frame, metres."""

    min: np.ndarray  # (3,)
    max: np.ndarray  # (3,)

    @classmethod
    def from_corners(cls, corners: np.ndarray) -> Box3D:
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
        return cls(corners.min(0), corners.max(0))

    def corners(self) -> np.ndarray:
        """8x3 corners in the OnePose order:
        [-,-,-],[+,-,-],[+,-,+],[-,-,+],[-,+,-],[+,+,-],[+,+,+],[-,+,+]."""
        lo, hi = self.min, self.max
        signs = np.array(
            [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1], [0, 1, 0], [1, 1, 0], [1, 1, 1], [0, 1, 1]],
            dtype=np.float64,
        )
        return lo + signs * (hi - lo)

    @property
    def center(self) -> np.ndarray:
        return (self.min + self.max) / 2

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.max - self.min))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of points strictly inside the box."""
        return np.all((points > self.min) & (points < self.max), axis=-1)


@dataclass(frozen=True)
class PosedSequence:
    """Images with intrinsics and object-to-camera poses of one object.

    Images stay on disk and are decoded on demand so that long scans fit in memory.
    """

    name: str
    image_paths: list[Path]
    K: np.ndarray  # (N, 3, 3) pixel intrinsics, OpenCV convention (pixel centres at integers)
    T_cam_obj: np.ndarray  # (N, 4, 4) object-to-camera, metres
    box: Box3D
    frame_ids: list[str]
    boxes2d: np.ndarray | None = None  # (N, 4) x0, y0, x1, y1 in pixels; NaN rows where unknown
    mesh_path: Path | None = None  # object model, for ADD metrics and rendering
    mesh_scale: float = 1.0  # multiplies mesh coordinates to get metres
    diameter: float | None = None  # metres; from the model when known
    symmetric: bool = False  # ADD-S instead of ADD
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)

    def __len__(self) -> int:
        return len(self.image_paths)

    def load_image(self, i: int) -> np.ndarray:
        """RGB uint8 image of frame i."""
        return read_image(self.image_paths[i])

    def subset(self, indices: list[int] | np.ndarray) -> PosedSequence:
        indices = [int(i) for i in indices]
        return replace(
            self,
            image_paths=[self.image_paths[i] for i in indices],
            K=self.K[indices],
            T_cam_obj=self.T_cam_obj[indices],
            frame_ids=[self.frame_ids[i] for i in indices],
            boxes2d=None if self.boxes2d is None else self.boxes2d[indices],
            extra={
                k: v[indices] if isinstance(v, np.ndarray) and len(v) == len(self) else v
                for k, v in self.extra.items()
            },
        )


def read_image(path: Path) -> np.ndarray:
    if not Path(path).is_file():
        raise DataError(f"{path}: image file is missing")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{path}: image cannot be decoded (corrupt or unsupported format)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def decode_image(data: bytes, what: str = "image") -> np.ndarray:
    """RGB uint8 image from encoded bytes (JPEG/PNG)."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{what}: bytes cannot be decoded as an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{where}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise DataError(f"{where}: intrinsics contain NaN or infinity")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{where}: non-positive focal length fx={K[0, 0]} fy={K[1, 1]}")
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise DataError(f"{where}: intrinsics last row must be [0, 0, 1] and K[1,0] zero")
    return K


def check_pose(T: np.ndarray, where: str, tol: float = 0.02) -> np.ndarray:
    """Validated 4x4 pose with its rotation re-orthonormalised.

    The tolerance admits rotations stored with few digits (BOP's have errors up to 0.01) and rejects
    scaled, sheared or reflected transforms.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4):
        raise DataError(f"{where}: pose must be 4x4 or 3x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{where}: pose contains NaN or infinity")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise DataError(f"{where}: pose rotation is not a proper rotation (non-rigid transform)")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise DataError(f"{where}: pose last row must be [0, 0, 0, 1]")
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ Vt
    return T


def validate(seq: PosedSequence) -> None:
    n = len(seq.image_paths)
    if n == 0:
        raise DataError(f"{seq.name}: sequence has no frames")
    for what, count in (
        ("intrinsics", len(seq.K)),
        ("poses", len(seq.T_cam_obj)),
        ("frame ids", len(seq.frame_ids)),
    ):
        if count != n:
            raise DataError(f"{seq.name}: frame-count mismatch, {n} images but {count} {what}")
    if seq.boxes2d is not None and len(seq.boxes2d) != n:
        raise DataError(f"{seq.name}: frame-count mismatch, {n} images but {len(seq.boxes2d)} 2D boxes")
    for i in range(n):
        check_intrinsics(seq.K[i], f"{seq.name} frame {seq.frame_ids[i]}")
        check_pose(seq.T_cam_obj[i], f"{seq.name} frame {seq.frame_ids[i]}")
    if not (np.all(np.isfinite(seq.box.min)) and np.all(np.isfinite(seq.box.max))):
        raise DataError(f"{seq.name}: 3D box contains NaN or infinity")
    if np.any(seq.box.max <= seq.box.min):
        raise DataError(f"{seq.name}: 3D box has non-positive extent {seq.box.max - seq.box.min}")
