"""ARKit / ARCore camera conventions -> the conventions of `Frame.intrinsics`, `device_pose` and `gravity`.

What a frame carries (the project's convention, OpenCV's):

- camera axes: x right, y down, z forward (the looking direction), right and down as in the image sent;
- pixels: (u, v) with u to the right, v down, pixel centres at integers, (0, 0) the centre of the top-left
  pixel, so a W x H image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]; K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]];
- `device_pose`: T_world_cam, the camera-to-world transform (4x4, metres), p_world = T_world_cam @ p_cam;
  the world is the AR session's own (ARKit and ARCore worlds are gravity aligned, +Y up), passed through;
- `gravity`: the unit vector pointing down (the way things fall) in those camera axes.

ARKit (`ARCamera.transform`) and ARCore (`Camera.getPose()`) give camera-to-world transforms of an
OpenGL-style camera: x right, y up, z backwards (the camera looks along -Z). Both become OpenCV's by
T_world_cv = T_world_gl @ diag(1, -1, -1, 1) (y and z flipped; x, the camera centre and the world unchanged).

This module needs numpy only (it can be copied into an app's tooling). Every function raises ValueError naming
the problem for wrong shapes, NaN or infinite values, rotations that are not orthonormal within 1e-3
(phones report float32) and similar mistakes; rotations are returned re-orthonormalised, in float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "GL_TO_CV",
    "ROTATION_TOL",
    "arcore_camera_to_world",
    "arcore_intrinsics",
    "arkit_camera_to_world",
    "arkit_intrinsics",
    "gravity_in_camera",
    "rotate_image_frame",
    "scale_intrinsics",
]

ROTATION_TOL = 1e-3  # max |R^T R - I|: float32 rotations from phones pass, scaled or sheared ones do not
_ZERO_TOL = 1e-6  # entries that must be 0 or 1 (last row of a transform, K's zeros); float32 keeps them exact
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera (y up, looks along -z) -> OpenCV (y down, +z)

ArrayLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]


# --- validation -----------------------------------------------------------------------------------------


def _finite_array(values: ArrayLike, name: str) -> np.ndarray:
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected numbers, got {type(values).__name__} ({e})") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinity")
    return arr


def _vector(values: ArrayLike, n: int, name: str) -> np.ndarray:
    arr = _finite_array(values, name)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected {n} values, got shape {arr.shape}")
    return arr


def _square(values: ArrayLike, n: int, name: str, column_major: bool) -> np.ndarray:
    """(n, n) matrix from an (n, n) array or n*n values; column_major: the values are column after column
    (simd's and OpenGL's memory order; an (n, n) array then holds one column per row)."""
    arr = _finite_array(values, name)
    if arr.shape not in ((n, n), (n * n,)):
        raise ValueError(f"{name}: expected a ({n}, {n}) matrix or {n * n} values, got shape {arr.shape}")
    M = arr.reshape(n, n)
    return M.T.copy() if column_major else M


def _rigid(T: np.ndarray, name: str) -> np.ndarray:
    """T (4x4) checked as a rigid transform, its rotation re-orthonormalised (nearest rotation)."""
    last = np.array([0.0, 0.0, 0.0, 1.0])
    if not np.allclose(T[3], last, rtol=0, atol=_ZERO_TOL):
        hint = ""
        if np.allclose(T[:, 3], last, rtol=0, atol=_ZERO_TOL):
            hint = " (it looks transposed: column-major values need column_major=True)"
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}{hint}")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_TOL:
        raise ValueError(
            f"{name}: rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {ROTATION_TOL:g}); "
            "scaled or sheared transforms are not camera poses"
        )
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation is a reflection (determinant < 0), not a rotation")
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = U @ Vt
    out[3] = last
    return out


def _pose(T_world_cam: ArrayLike, name: str = "T_world_cam") -> np.ndarray:
    arr = _finite_array(T_world_cam, name)
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) matrix, got shape {arr.shape}")
    return _rigid(arr, name)


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (the proto's Intrinsics has no skew)."""
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=_ZERO_TOL) or abs(K[1, 0]) > _ZERO_TOL:
        hint = ""
        if np.allclose(K[:, 2], [0.0, 0.0, 1.0], rtol=0, atol=_ZERO_TOL):
            hint = " (it looks transposed: column-major values need column_major=True)"
        raise ValueError(f"{name}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}{hint}")
    if abs(K[0, 1]) > _ZERO_TOL * max(abs(K[0, 0]), 1.0):
        raise ValueError(f"{name}: skew K[0, 1] = {K[0, 1]:.6g} is not supported (Intrinsics has none)")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name}: focal lengths must be positive, got fx={K[0, 0]:.6g}, fy={K[1, 1]:.6g}")
    out = K.copy()
    out[0, 1] = out[1, 0] = 0.0
    out[2] = [0.0, 0.0, 1.0]
    return out


def _size(size: Sequence[int], name: str) -> tuple[int, int]:
    """(width, height) in pixels: two positive integers."""
    try:
        w, h = size
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (width, height), got {size!r}") from None
    out = []
    for v in (w, h):
        if isinstance(v, bool) or not isinstance(v, int | np.integer | float | np.floating):
            raise ValueError(f"{name}: width and height must be integers, got {size!r}")
        if not (np.isfinite(v) and float(v).is_integer() and v > 0):
            raise ValueError(f"{name}: width and height must be positive integers, got {size!r}")
        out.append(int(v))
    return out[0], out[1]


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# --- intrinsics -----------------------------------------------------------------------------------------


def scale_intrinsics(K: ArrayLike, image_size: Sequence[int], scale_to: Sequence[int]) -> np.ndarray:
    """K of the image resized from image_size to scale_to, both (width, height) in pixels.

    Pixel centres at integers: the resize maps the image's extent [-0.5, W - 0.5] onto [-0.5, W' - 0.5],
    u' = sx (u + 0.5) - 0.5 with sx = W' / W (v likewise with sy = H' / H), so fx' = sx fx,
    cx' = sx (cx + 0.5) - 0.5, fy' = sy fy, cy' = sy (cy + 0.5) - 0.5. This is the geometry of `cv2.resize`
    (any interpolation) and of any resize that maps the image's corners onto the new image's corners.
    """
    K = _check_K(_square(K, 3, "K", column_major=False), "K")
    (w, h), (w2, h2) = _size(image_size, "image_size"), _size(scale_to, "scale_to")
    sx, sy = w2 / w, h2 / h
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


def _maybe_scaled(
    K: np.ndarray, image_size: Sequence[int] | None, scale_to: Sequence[int] | None, size_name: str
) -> np.ndarray:
    if scale_to is None:
        return K
    if image_size is None:
        raise ValueError(f"scale_to needs {size_name} (the resolution the intrinsics are given for)")
    return scale_intrinsics(K, image_size, scale_to)


def arkit_intrinsics(
    intrinsics: ArrayLike,
    column_major: bool = False,
    *,
    image_resolution: Sequence[int] | None = None,
    scale_to: Sequence[int] | None = None,
) -> np.ndarray:
    """3x3 K from ARKit's `ARCamera.intrinsics` (simd_float3x3).

    The values are for `ARFrame.capturedImage` at `ARCamera.imageResolution` (the sensor's native landscape
    orientation, e.g. 1920x1440), in pixels from the top-left corner. simd matrices are column-major in
    memory: fx = columns.0.x, fy = columns.1.y, cx = columns.2.x, cy = columns.2.y. Pass either the (3, 3)
    matrix as rows (column_major=False: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]) or the columns
    (column_major=True: 9 values columns.0, columns.1, columns.2 flattened, or a (3, 3) array of them).
    The principal point is taken as is, in the pixel-centre convention of this module (Apple does not say
    where in a pixel its origin lies; the difference is at most half a pixel).

    scale_to=(width, height) rescales K for an image resized from image_resolution (`scale_intrinsics`).
    """
    K = _check_K(_square(intrinsics, 3, "ARKit intrinsics", column_major), "ARKit intrinsics")
    return _maybe_scaled(K, image_resolution, scale_to, "image_resolution (ARCamera.imageResolution)")


def arcore_intrinsics(
    focal_length: Sequence[float],
    principal_point: Sequence[float],
    image_dimensions: Sequence[int],
    scale_to: Sequence[int] | None = None,
) -> np.ndarray:
    """3x3 K from ARCore's `Camera.getImageIntrinsics()`: `CameraIntrinsics.getFocalLength()` (fx, fy),
    `getPrincipalPoint()` (cx, cy) and `getImageDimensions()` (width, height), all in pixels of the CPU
    image (`Frame.acquireCameraImage()`), unrotated (sensor readout order). `getTextureIntrinsics()` is for
    the GPU texture, whose resolution differs: do not mix them. The principal point is taken as is (pixel
    centres at integers). scale_to=(width, height) rescales K for a resized image (`scale_intrinsics`).
    """
    fx, fy = _vector(focal_length, 2, "focal_length")
    cx, cy = _vector(principal_point, 2, "principal_point")
    size = _size(image_dimensions, "image_dimensions")
    K = _check_K(_K(fx, fy, cx, cy), "ARCore intrinsics")
    return _maybe_scaled(K, size, scale_to, "image_dimensions")


# --- poses ----------------------------------------------------------------------------------------------


def arkit_camera_to_world(transform: ArrayLike, *, column_major: bool = False) -> np.ndarray:
    """T_world_cam (OpenCV camera axes) from ARKit's `ARFrame.camera.transform` (simd_float4x4).

    ARKit's transform is camera-to-world, in metres, in the session's world (gravity aligned, +Y up, with
    `ARWorldTrackingConfiguration.worldAlignment` `.gravity` or `.gravityAndHeading`). Its camera axes are
    relative to the captured image in the sensor's native landscape orientation (Apple: x along the
    device's long axis, "right" in landscape-right, y up, z out of the screen side, so the camera looks
    along -Z); they are the right and up of `capturedImage`, whatever the interface orientation.

    `transform` is either the (4, 4) matrix as rows (column_major=False), or, with column_major=True, its
    columns: simd_float4x4 is column-major in memory, so 16 values columns.0 .. columns.3 flattened (or a
    (4, 4) array holding one column per row). Returns T_world_arkit @ diag(1, -1, -1, 1).
    """
    T = _rigid(_square(transform, 4, "ARKit camera transform", column_major), "ARKit camera transform")
    return T @ GL_TO_CV


def _quaternion_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q_xyzw)
    if norm < 1e-12:
        raise ValueError("quaternion_xyzw: quaternion has zero norm")
    x, y, z, w = q_xyzw / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def arcore_camera_to_world(
    matrix: ArrayLike | None = None,
    *,
    translation: Sequence[float] | None = None,
    quaternion_xyzw: Sequence[float] | None = None,
    column_major: bool = True,
) -> np.ndarray:
    """T_world_cam (OpenCV camera axes) from ARCore's `Camera.getPose()` (the physical camera).

    `getPose()` is camera-to-world, in metres, in the session's world (gravity aligned, +Y up), of an OpenGL
    camera: +X right, +Y up, -Z the looking direction, right and up relative to the CPU image's readout
    (`Frame.acquireCameraImage()`, `Camera.getImageIntrinsics()`). Not `getDisplayOrientedPose()`, whose
    axes turn with the display. Give either
    - `matrix`: `Pose.toMatrix(float[16], 0)` output, column-major (OpenGL) as the default column_major=True
      expects, or a (4, 4) array of rows with column_major=False; or
    - `translation` (`Pose.tx(), ty(), tz()`) and `quaternion_xyzw` (`Pose.qx(), qy(), qz(), qw()`, a
      Hamilton quaternion rotating camera axes into world axes; normalised here).
    Returns T_world_arcore @ diag(1, -1, -1, 1).
    """
    parts = translation is not None or quaternion_xyzw is not None
    if (matrix is not None) == parts:
        raise ValueError("give either matrix, or translation and quaternion_xyzw (not both, not neither)")
    if matrix is not None:
        T = _square(matrix, 4, "ARCore pose matrix", column_major)
        T = _rigid(T, "ARCore pose matrix")
    else:
        if translation is None or quaternion_xyzw is None:
            raise ValueError("translation and quaternion_xyzw are needed together")
        T = np.eye(4)
        T[:3, 3] = _vector(translation, 3, "translation")
        T[:3, :3] = _quaternion_rotation(_vector(quaternion_xyzw, 4, "quaternion_xyzw"))
    return T @ GL_TO_CV


# --- image rotation and gravity -------------------------------------------------------------------------


def _quarter_turn_cw(K: np.ndarray, T: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """One clockwise quarter turn of a w x h image: pixel (u, v) -> (h - 1 - v, u); camera x' = -y, y' = x."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    K2 = _K(fy, fx, h - 1 - cy, cx)
    R_new_old = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # p_cam2 = R p_cam
    T2 = T.copy()
    T2[:3, :3] = T[:3, :3] @ R_new_old.T
    return K2, T2


def rotate_image_frame(
    K: ArrayLike, T_world_cam: ArrayLike, image_size: Sequence[int], quarter_turns_clockwise: int
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K2, T_world_cam2, (width2, height2)) for the image turned by quarter_turns_clockwise quarter turns.

    Clockwise as displayed (v down): 1 is `cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)` =
    `np.rot90(image, -1)`, 2 is `cv2.ROTATE_180`, 3 (or -1) is `cv2.ROTATE_90_COUNTERCLOCKWISE` =
    `np.rot90(image, 1)`; any integer, taken modulo 4. `np.rot90(image, k)` is counter-clockwise: use
    quarter_turns_clockwise=-k. With pixel centres at integers, a pixel (u, v) of a W x H image lands at
    1: (H - 1 - v, u) in an H x W image, 2: (W - 1 - u, H - 1 - v), 3: (v, W - 1 - u), exactly. K2 and the
    turned camera axes (same centre and optical axis) project every world point to its pixel in the turned
    image. A back camera's image usually needs 1 turn to be upright in portrait (ARKit's capturedImage;
    Android's SENSOR_ORIENTATION 90). Compute the gravity from T_world_cam2.
    """
    if isinstance(quarter_turns_clockwise, bool) or not isinstance(quarter_turns_clockwise, int | np.integer):
        raise ValueError(
            f"quarter_turns_clockwise must be an integer, got {type(quarter_turns_clockwise).__name__} "
            f"{quarter_turns_clockwise!r}"
        )
    K2 = _check_K(_square(K, 3, "K", column_major=False), "K")
    T2 = _pose(T_world_cam)
    w, h = _size(image_size, "image_size")
    for _ in range(int(quarter_turns_clockwise) % 4):
        K2, T2 = _quarter_turn_cw(K2, T2, w, h)
        w, h = h, w
    return K2, T2, (w, h)


def gravity_in_camera(T_world_cam: ArrayLike, world_up: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """Unit vector pointing down (the way things fall), in the camera axes of T_world_cam (OpenCV: x right,
    y down, z forward): R_world_cam^T @ (-world_up / |world_up|).

    Only meaningful when the world is gravity aligned: ARKit's is with `worldAlignment` `.gravity` (the
    default) or `.gravityAndHeading` (+Y up); with `.camera` the world follows the device's initial
    orientation and is NOT gravity aligned (use Core Motion's gravity instead). ARCore's world is always
    gravity aligned with +Y up. An upright camera looking at the horizon gets (0, 1, 0); one looking
    straight down (0, 0, 1).
    """
    T = _pose(T_world_cam)
    up = _vector(world_up, 3, "world_up")
    norm = np.linalg.norm(up)
    if norm < 1e-12:
        raise ValueError("world_up: vector has zero length")
    down_cam = T[:3, :3].T @ (-up / norm)
    return down_cam / np.linalg.norm(down_cam)
