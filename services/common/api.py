"""Generated gRPC code (produced by `make protos`) and conversions between its messages and library types."""

from __future__ import annotations

import numpy as np

try:
    from services._proto.onepose.v1 import onepose_pb2 as pb
    from services._proto.onepose.v1 import onepose_pb2_grpc as pb_grpc
except ImportError as e:  # pragma: no cover - a checkout that skipped the build step
    raise ImportError("generated gRPC code is missing: run `make protos` (part of `make install`)") from e

from onepose.core.sequence import (
    Box3D,
    DataError,
    check_intrinsics,
    check_pose,
    decode_image,
    encoded_image_size,
)
from onepose.core.timings import StageTimings

from .messages import echo

__all__ = [
    "pb",
    "pb_grpc",
    "frame_label",
    "frame_image",
    "frame_intrinsics",
    "frame_box",
    "pose_to_matrix",
    "matrix_to_pose",
    "box3d_from_proto",
    "box3d_to_proto",
    "stage_timings_to_proto",
]


def _finite(values, n: int, what: str) -> np.ndarray:
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.shape != (n,):
        raise DataError(f"{what}: expected {n} values, got {arr.size}")
    if not np.isfinite(arr).all():
        raise DataError(f"{what}: contains NaN or infinity")
    return arr


MAX_FRAME_ID_CHARS = 256
# Plausible pinhole intrinsics for a frame whose larger side is S px: focal lengths from S/20 (a ~170 degree
# field of view) to 50 S (~1 degree), at most 10x apart, and the principal point no further outside the
# image than its own width (height). Anything else is a unit or sign mix-up, not a camera.
FOCAL_RANGE = (0.05, 50.0)
MAX_FOCAL_RATIO = 10.0
PRINCIPAL_POINT_MARGIN = 1.0


def frame_label(frame: pb.Frame) -> str:
    """How messages name a frame: its id, shortened; DataError for ids over MAX_FRAME_ID_CHARS."""
    if len(frame.frame_id) > MAX_FRAME_ID_CHARS:
        raise DataError(f"frame_id {echo(frame.frame_id)} is longer than {MAX_FRAME_ID_CHARS} characters")
    return echo(frame.frame_id) if frame.frame_id else "(no id)"


def frame_intrinsics(frame: pb.Frame, where: str) -> np.ndarray:
    """K of a frame, checked for plausibility against its declared size (frame_image checks that first)."""
    if not frame.HasField("intrinsics"):
        raise DataError(f"{where}: intrinsics are missing")
    i = frame.intrinsics
    fx, fy, cx, cy = _finite([i.fx, i.fy, i.cx, i.cy], 4, f"{where} intrinsics")
    K = check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), where)
    w, h = frame.width, frame.height
    if w == 0 or h == 0:
        raise DataError(f"{where}: width and height must be set")
    side = max(w, h)
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for name, f in (("fx", fx), ("fy", fy)):
        if not lo <= f <= hi:
            raise DataError(
                f"{where}: intrinsics.{name} = {f:.6g} px is implausible for a {w}x{h} image "
                f"(expected {lo:.6g} to {hi:.6g})"
            )
    if max(fx, fy) > MAX_FOCAL_RATIO * min(fx, fy):
        raise DataError(
            f"{where}: intrinsics.fx = {fx:.6g} and intrinsics.fy = {fy:.6g} px are more than "
            f"{MAX_FOCAL_RATIO:g}x apart"
        )
    for name, c, size in (("cx", cx, w), ("cy", cy, h)):
        margin = PRINCIPAL_POINT_MARGIN * size
        if not -margin <= c <= size + margin:
            raise DataError(
                f"{where}: intrinsics.{name} = {c:.6g} px lies far outside the {w}x{h} image "
                f"(expected {-margin:.6g} to {size + margin:.6g})"
            )
    return K


def frame_image(frame: pb.Frame, where: str, max_side: int) -> np.ndarray:
    """Decoded RGB image, checked against the declared size and the size limit before decoding."""
    checked_frame_size(frame, where, max_side)
    image = decode_image(frame.image, where, max_side)
    if image.shape[1] != frame.width or image.shape[0] != frame.height:
        raise DataError(
            f"{where}: image is {image.shape[1]}x{image.shape[0]} "
            f"but the frame declares {frame.width}x{frame.height}"
        )
    return image


def checked_frame_size(
    frame: pb.Frame, where: str, max_side: int, image_optional: bool = False
) -> tuple[int, int]:
    """(width, height) of a frame, checked against its image's header and the size limit, without decoding.

    The size in the image's own header is what the decoder allocates (a small file can declare a huge
    image), and what anchored frames, whose image may never be decoded, are checked by. image_optional: a
    frame without image bytes is checked by its declared size alone (an anchoring stream's AR frames).
    """
    if frame.width == 0 or frame.height == 0:
        raise DataError(f"{where}: width and height must be set")
    if max(frame.width, frame.height) > max_side:
        raise DataError(
            f"{where}: frame {frame.width}x{frame.height} exceeds the {max_side} px limit per side"
        )
    if not frame.image:
        if image_optional:
            return frame.width, frame.height
        raise DataError(
            f"{where}: image bytes are empty (only frames with a device_pose of an anchoring stream may omit "
            "them)"
        )
    width, height = encoded_image_size(frame.image, where)
    if max(width, height) > max_side:
        raise DataError(f"{where}: image is {width}x{height}, over the {max_side} px limit per side")
    # either orientation: the decoder applies a JPEG's EXIF rotation, checked exactly below
    if (width, height) not in ((frame.width, frame.height), (frame.height, frame.width)):
        raise DataError(
            f"{where}: image is {width}x{height} but the frame declares {frame.width}x{frame.height}"
        )
    return frame.width, frame.height


def frame_device_pose(frame: pb.Frame, where: str) -> np.ndarray | None:
    """The frame's camera-to-world device pose (AR sessions), None when unset."""
    if not frame.HasField("device_pose"):
        return None
    return pose_to_matrix(frame.device_pose, f"{where} device_pose")


def frame_gravity(frame: pb.Frame, where: str) -> np.ndarray | None:
    """The frame's unit gravity direction in the camera frame, None when unset; a vector far from unit
    length is a unit mix-up (m/s^2), not a direction."""
    if not len(frame.gravity):
        return None
    g = _finite(frame.gravity, 3, f"{where} gravity")
    norm = float(np.linalg.norm(g))
    if not 0.9 <= norm <= 1.1:
        raise DataError(f"{where}: gravity must be a unit vector (got length {norm:.3g})")
    return g / norm


def frame_box(frame: pb.Frame, where: str) -> np.ndarray | None:
    if not frame.HasField("box"):
        return None
    b = _finite([frame.box.x0, frame.box.y0, frame.box.x1, frame.box.y1], 4, f"{where} box")
    if b[2] <= b[0] or b[3] <= b[1]:
        raise DataError(f"{where}: box must have x1 > x0 and y1 > y0, got {b.tolist()}")
    if b[2] < 0 or b[3] < 0 or b[0] > frame.width or b[1] > frame.height:
        raise DataError(f"{where}: box {b.tolist()} lies outside the {frame.width}x{frame.height} frame")
    return b


def pose_to_matrix(pose: pb.Pose, where: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _finite(pose.rotation, 9, f"{where} pose rotation").reshape(3, 3)
    T[:3, 3] = _finite(pose.translation, 3, f"{where} pose translation")
    return check_pose(T, where)


def matrix_to_pose(T: np.ndarray) -> pb.Pose:
    return pb.Pose(rotation=T[:3, :3].reshape(-1).tolist(), translation=T[:3, 3].tolist())


def box3d_from_proto(box: pb.Box3D, where: str) -> Box3D:
    lo, hi = _finite(box.min, 3, f"{where} box min"), _finite(box.max, 3, f"{where} box max")
    if np.any(hi <= lo):
        raise DataError(f"{where}: 3D box must have max > min on every axis")
    return Box3D(lo, hi)


def box3d_to_proto(box: Box3D) -> pb.Box3D:
    return pb.Box3D(min=box.min.tolist(), max=box.max.tolist())


def stage_timings_to_proto(timings: StageTimings) -> pb.StageTimings:
    """Stage `x` goes to field `x_ms`; stages that did not run read 0."""
    return pb.StageTimings(**{f"{stage}_ms": ms for stage, ms in timings.measured().items()})
