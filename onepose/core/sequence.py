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


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (SOF0-3, 5-7, 9-11, 13-15); C4 (DHT), C8 (JPG) and CC (DAC) are not frames
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


def encoded_image_size(data: bytes, what: str = "image") -> tuple[int, int]:
    """(width, height) that a JPEG or PNG header declares, read without decoding a pixel.

    This is the size the decoder allocates, so checking it first bounds the memory and time a decode can
    take whatever the bytes claim. The JPEG walk is strict (every segment must start where the previous
    one's length says), so the first frame header found here is the one libjpeg uses; anything this does
    not accept, including every other format, raises DataError.
    """
    data = memoryview(data)
    if bytes(data[:8]) == _PNG_SIGNATURE:
        # the IHDR chunk must come first: length 13, type, width, height (big-endian)
        if len(data) < 24 or bytes(data[8:16]) != b"\x00\x00\x00\x0dIHDR":
            raise DataError(f"{what}: bytes cannot be decoded as an image (PNG without a valid IHDR header)")
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    elif bytes(data[:2]) == b"\xff\xd8":
        width, height = _jpeg_frame_size(data, what)
    else:
        raise DataError(f"{what}: bytes cannot be decoded as an image (only JPEG and PNG are accepted)")
    if not (0 < width < 2**31 and 0 < height < 2**31):
        raise DataError(f"{what}: bytes cannot be decoded as an image (header declares {width}x{height})")
    return width, height


def _jpeg_frame_size(data: memoryview, what: str) -> tuple[int, int]:
    def bad(problem: str) -> DataError:
        return DataError(f"{what}: bytes cannot be decoded as an image (JPEG {problem})")

    i, n = 2, len(data)
    while True:
        if i >= n or data[i] != 0xFF:
            raise bad("truncated or corrupt before its frame header")
        while i < n and data[i] == 0xFF:  # a marker may be preceded by any number of fill bytes
            i += 1
        if i >= n:
            raise bad("truncated before its frame header")
        marker = data[i]
        i += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no payload
            continue
        if marker in (0x00, 0xD8, 0xD9, 0xDA):  # stuffed byte, SOI again, EOI or scan data before a frame
            raise bad("has no frame header before its image data")
        if i + 2 > n:
            raise bad("truncated before its frame header")
        length = int.from_bytes(data[i : i + 2], "big")
        if length < 2:
            raise bad("has a segment of invalid length")
        if marker in _JPEG_SOF:
            if length < 8 or i + 7 > n:
                raise bad("frame header is truncated")
            height, width = (
                int.from_bytes(data[i + 3 : i + 5], "big"),
                int.from_bytes(data[i + 5 : i + 7], "big"),
            )
            if width == 0 or height == 0:
                raise bad("frame header declares no size (DNL is not supported)")
            return width, height
        i += length


def decode_image(data: bytes, what: str = "image", max_side: int | None = None) -> np.ndarray:
    """RGB uint8 image from encoded JPEG or PNG bytes.

    The header is read first: other formats, and with `max_side` images larger than that on a side, are
    refused before the decoder allocates anything.
    """
    width, height = encoded_image_size(data, what)
    if max_side is not None and max(width, height) > max_side:
        raise DataError(f"{what}: image is {width}x{height}, over the {max_side} px limit per side")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{what}: bytes cannot be decoded as an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def parse_intrinsics(text: str, what: str) -> np.ndarray:
    """K from command-line text "fx,fy,cx,cy" (OpenCV convention), checked."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise DataError(f"{what}: expected fx,fy,cx,cy, got {text!r}") from None
    return check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), what)


_IDENTITY3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{where}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise DataError(f"{where}: intrinsics contain NaN or infinity")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{where}: non-positive focal length fx={K[0, 0]} fy={K[1, 1]}")
    if np.abs(K[2] - _LAST_ROW[1:]).max() > 1e-5 or abs(K[1, 0]) > 1e-9:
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
    # plain comparisons and the 3x3 determinant by hand: this runs on every streamed frame's device pose
    if not np.isfinite(T).all():
        raise DataError(f"{where}: pose contains NaN or infinity")
    R = T[:3, :3]
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    determinant = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    orthonormality_error = np.abs(R @ R.T - _IDENTITY3).max()
    if orthonormality_error > tol or determinant < 0:
        raise DataError(f"{where}: pose rotation is not a proper rotation (non-rigid transform)")
    if np.abs(T[3] - _LAST_ROW).max() > 1e-5:
        raise DataError(f"{where}: pose last row must be [0, 0, 0, 1]")
    T = T.copy()
    if orthonormality_error > 1e-12:  # already a rotation to double precision: nothing an SVD would change
        U, _, Vt = np.linalg.svd(R)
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
