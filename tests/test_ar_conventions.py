"""ARKit / ARCore -> OpenCV conventions (services/client/ar.py) on frames whose answer is known by hand."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.client.ar import (
    arcore_camera_to_world,
    arcore_intrinsics,
    arkit_camera_to_world,
    arkit_intrinsics,
    gravity_in_camera,
    rotate_image_frame,
    scale_intrinsics,
)

FX, FY, CX, CY = 1500.0, 1400.0, 960.0, 720.0  # fx != fy and cx != cy catch swapped axes
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
S45 = math.sqrt(0.5)

# ARKit / ARCore camera at (1, 2, 3), turned 90 deg about world +Y (yaw left): it looks along world -X,
# its right (+X) is world -Z, its up (+Y) world +Y. Rows of the camera-to-world matrix, by hand:
T_GL_YAW = np.array([[0.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 2.0], [-1.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
# the same camera in OpenCV axes: x (right) = world -Z, y (down) = world -Y, z (forward) = world -X
T_CV_YAW = np.array(
    [[0.0, 0.0, -1.0, 1.0], [0.0, -1.0, 0.0, 2.0], [-1.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 1.0]]
)


def project(K: np.ndarray, T_world_cam: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points (N, 3) (OpenCV camera, pixel centres at integers)."""
    T_cam_world = np.linalg.inv(T_world_cam)
    p = (T_cam_world[:3, :3] @ np.atleast_2d(X).T).T + T_cam_world[:3, 3]
    assert np.all(p[:, 2] > 0), "points behind the camera"
    uv = (K @ p.T).T
    return uv[:, :2] / uv[:, 2:]


def back_project(K: np.ndarray, T_world_cam: np.ndarray, uv: np.ndarray, depth: float) -> np.ndarray:
    ray = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0])
    return T_world_cam[:3, :3] @ (depth * ray) + T_world_cam[:3, 3]


# --- ARKit ----------------------------------------------------------------------------------------------


def test_arkit_identity_projects_by_hand():
    T = arkit_camera_to_world(np.eye(4))
    np.testing.assert_array_equal(T, np.diag([1.0, -1.0, -1.0, 1.0]))
    # ARKit camera at the origin looks along -Z: (0, 0, -2) is 2 m in front of it
    np.testing.assert_allclose(project(K, T, np.array([0.0, 0.0, -2.0])), [[CX, CY]], atol=1e-9)
    # 0.1 m to the right at 2 m: u = cx + fx * 0.05 = 1035, v = cy
    np.testing.assert_allclose(project(K, T, np.array([0.1, 0.0, -2.0])), [[1035.0, 720.0]], atol=1e-9)
    # 0.1 m up (ARKit +Y) at 2 m: above the principal point, v = cy - fy * 0.05 = 650
    np.testing.assert_allclose(project(K, T, np.array([0.0, 0.1, -2.0])), [[960.0, 650.0]], atol=1e-9)


def test_arkit_translated_and_yawed_camera():
    T = arkit_camera_to_world(T_GL_YAW)
    np.testing.assert_allclose(T, T_CV_YAW, atol=1e-12)
    # 2 m along the looking direction (world -X) from (1, 2, 3): the principal point
    np.testing.assert_allclose(project(K, T, np.array([-1.0, 2.0, 3.0])), [[CX, CY]], atol=1e-9)
    # 0.1 m towards world -Z is the camera's right; 0.1 m world up is image up
    np.testing.assert_allclose(project(K, T, np.array([-1.0, 2.0, 2.9])), [[1035.0, 720.0]], atol=1e-9)
    np.testing.assert_allclose(project(K, T, np.array([-1.0, 2.1, 3.0])), [[960.0, 650.0]], atol=1e-9)


def test_arkit_column_major_input():
    flat_columns = T_GL_YAW.T.reshape(-1)  # simd memory order: columns.0 .. columns.3
    np.testing.assert_array_equal(flat_columns[12:15], [1.0, 2.0, 3.0])  # translation is columns.3
    rows = arkit_camera_to_world(T_GL_YAW)
    np.testing.assert_array_equal(arkit_camera_to_world(flat_columns, column_major=True), rows)
    np.testing.assert_array_equal(arkit_camera_to_world(T_GL_YAW.T, column_major=True), rows)
    np.testing.assert_array_equal(arkit_camera_to_world(T_GL_YAW.reshape(-1)), rows)  # row-major flat
    # float32, as the phone sends it
    np.testing.assert_allclose(
        arkit_camera_to_world(flat_columns.astype(np.float32), column_major=True), rows, atol=1e-7
    )


def test_arkit_intrinsics_columns():
    columns = [[FX, 0.0, 0.0], [0.0, FY, 0.0], [CX, CY, 1.0]]  # columns.0, columns.1, columns.2
    np.testing.assert_array_equal(arkit_intrinsics(columns, column_major=True), K)
    np.testing.assert_array_equal(arkit_intrinsics(np.ravel(columns), column_major=True), K)
    np.testing.assert_array_equal(arkit_intrinsics(K), K)
    K2 = arkit_intrinsics(columns, True, image_resolution=(1920, 1440), scale_to=(640, 480))
    # a third of the size: fx' = fx / 3, cx' = (cx + 0.5) / 3 - 0.5
    np.testing.assert_allclose(
        K2, [[500.0, 0.0, 960.5 / 3 - 0.5], [0.0, 1400.0 / 3, 720.5 / 3 - 0.5], [0.0, 0.0, 1.0]], atol=1e-12
    )


def test_scaled_intrinsics_follow_cv2_resize():
    """A 2x2 block downscaled by 2 (area) becomes one pixel where the scaled K projects its centre."""
    W, H = 16, 12
    K0 = np.array([[20.0, 0.0, 7.3], [0.0, 18.0, 5.1], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    for i, j in [(0, 0), (3, 2), (7, 5)]:
        image = np.zeros((H, W), np.float32)
        image[2 * j : 2 * j + 2, 2 * i : 2 * i + 2] = 1.0
        small = cv2.resize(image, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        v, u = np.unravel_index(np.argmax(small), small.shape)
        assert small[v, u] == 1.0 and small.sum() == 1.0
        X = back_project(K0, T, np.array([2 * i + 0.5, 2 * j + 0.5]), 3.0)  # the block's centre
        K_small = scale_intrinsics(K0, (W, H), (W // 2, H // 2))
        np.testing.assert_allclose(project(K_small, T, X), [[u, v]], atol=1e-9)


# --- ARCore ---------------------------------------------------------------------------------------------


def test_arcore_matrix_and_quaternion_agree_on_known_rotation():
    flat_columns = T_GL_YAW.T.reshape(-1)  # Pose.toMatrix(float[16], 0): column-major
    from_matrix = arcore_camera_to_world(flat_columns)
    from_parts = arcore_camera_to_world(translation=(1.0, 2.0, 3.0), quaternion_xyzw=(0.0, S45, 0.0, S45))
    np.testing.assert_allclose(from_matrix, T_CV_YAW, atol=1e-12)
    np.testing.assert_allclose(from_parts, T_CV_YAW, atol=1e-12)
    np.testing.assert_allclose(arcore_camera_to_world(T_GL_YAW, column_major=False), T_CV_YAW, atol=1e-12)
    # identity pose: looks along -Z, like ARKit's
    np.testing.assert_array_equal(
        arcore_camera_to_world(translation=(0, 0, 0), quaternion_xyzw=(0, 0, 0, 1)), np.diag([1, -1, -1, 1.0])
    )


def test_arcore_quaternion_axis_permutation_and_normalisation():
    # 120 deg about (1, 1, 1): x -> y, y -> z, z -> x; q = (sin 60 / sqrt 3) (1, 1, 1), cos 60 = (0.5 x 4)
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    expected = np.eye(4)
    expected[:3, :3] = R @ np.diag([1.0, -1.0, -1.0])
    expected[:3, 3] = [0.5, -1.0, 4.0]
    for q in [(0.5, 0.5, 0.5, 0.5), (2.0, 2.0, 2.0, 2.0), (-0.5, -0.5, -0.5, -0.5)]:
        T = arcore_camera_to_world(translation=[0.5, -1.0, 4.0], quaternion_xyzw=q)
        np.testing.assert_allclose(T, expected, atol=1e-12)


def test_arcore_intrinsics():
    K0 = arcore_intrinsics(focal_length=(FX, FY), principal_point=(CX, CY), image_dimensions=(1920, 1440))
    np.testing.assert_array_equal(K0, K)
    K1 = arcore_intrinsics((FX, FY), (CX, CY), (1920, 1440), scale_to=(960, 720))
    np.testing.assert_allclose(K1, [[750.0, 0.0, 479.75], [0.0, 700.0, 359.75], [0.0, 0.0, 1.0]], atol=1e-12)


# --- image rotation -------------------------------------------------------------------------------------


def turned_pixel(uv: np.ndarray, W: int, H: int, turns: int) -> np.ndarray:
    u, v = uv[:, 0], uv[:, 1]
    return {
        0: np.stack([u, v], 1),
        1: np.stack([H - 1 - v, u], 1),
        2: np.stack([W - 1 - u, H - 1 - v], 1),
        3: np.stack([v, W - 1 - u], 1),
    }[turns % 4]


@pytest.mark.parametrize("turns", [1, 2, 3, -1, 4, 0, 5, np.int64(-3)])
def test_rotate_image_frame_projects_where_the_pixels_go(turns):
    rng = np.random.default_rng(7)
    W, H = 640, 480
    K0 = np.array([[510.0, 0.0, 331.7], [0.0, 497.0, 228.2], [0.0, 0.0, 1.0]])
    T = arcore_camera_to_world(translation=rng.normal(size=3), quaternion_xyzw=rng.normal(size=4))
    # world points in front of the camera
    p_cam = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 5, 50)])
    X = (T[:3, :3] @ p_cam.T).T + T[:3, 3]
    K2, T2, size2 = rotate_image_frame(K0, T, (W, H), turns)
    assert size2 == ((H, W) if turns % 2 else (W, H))
    np.testing.assert_allclose(project(K2, T2, X), turned_pixel(project(K0, T, X), W, H, turns), atol=1e-9)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3], atol=0)  # same camera centre
    np.testing.assert_allclose(T2[:3, 2], T[:3, 2], atol=0)  # same optical axis
    np.testing.assert_allclose(T2[:3, :3].T @ T2[:3, :3], np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    "turns,cv2_code",
    [(1, cv2.ROTATE_90_CLOCKWISE), (2, cv2.ROTATE_180), (3, cv2.ROTATE_90_COUNTERCLOCKWISE), (-1, None)],
)
def test_rotate_image_frame_on_a_real_image(turns, cv2_code):
    W, H = 7, 5
    K0 = np.array([[6.0, 0.0, 3.2], [0.0, 5.5, 1.9], [0.0, 0.0, 1.0]])
    T = arkit_camera_to_world(T_GL_YAW)
    image = np.zeros((H, W, 3), np.uint8)
    u0, v0 = 5, 1
    image[v0, u0] = (255, 128, 7)
    turned = np.rot90(image, -turns)
    if cv2_code is not None:
        np.testing.assert_array_equal(cv2.rotate(image, cv2_code), turned)
    v1, u1 = np.argwhere(turned[..., 0] == 255)[0]
    np.testing.assert_array_equal(turned_pixel(np.array([[u0, v0]]), W, H, turns), [[u1, v1]])
    K2, T2, size2 = rotate_image_frame(K0, T, (W, H), turns)
    assert size2 == (turned.shape[1], turned.shape[0])
    X = back_project(K0, T, np.array([u0, v0], float), 1.7)  # the world point seen at the marked pixel
    np.testing.assert_allclose(project(K2, T2, X), [[u1, v1]], atol=1e-9)


# --- gravity --------------------------------------------------------------------------------------------


def test_gravity_upright_and_looking_down():
    np.testing.assert_allclose(gravity_in_camera(arkit_camera_to_world(np.eye(4))), [0, 1, 0], atol=1e-12)
    # ARKit camera turned -90 deg about world X: its -Z (looking direction) is world -Y (down)
    T_down = np.eye(4)
    T_down[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    T = arkit_camera_to_world(T_down)
    np.testing.assert_allclose(T[:3, 2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(gravity_in_camera(T), [0, 0, 1], atol=1e-12)
    # the yawed camera still looks horizontally; a z-up world, given as such
    np.testing.assert_allclose(gravity_in_camera(arkit_camera_to_world(T_GL_YAW)), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(gravity_in_camera(np.eye(4), world_up=(0, 0, 5)), [0, 0, -1], atol=1e-12)


def test_gravity_after_portrait_rotation():
    # landscape sensor image turned clockwise to portrait: the old bottom (down) is now on the left
    _, T2, _ = rotate_image_frame(K, arkit_camera_to_world(np.eye(4)), (1920, 1440), 1)
    np.testing.assert_allclose(gravity_in_camera(T2), [-1, 0, 0], atol=1e-12)


# --- validation -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: arkit_camera_to_world(np.eye(3)), r"expected a \(4, 4\) matrix or 16 values"),
        (lambda: arkit_camera_to_world([[np.nan] * 4] * 4), "NaN or infinity"),
        (lambda: arkit_camera_to_world(np.diag([1.01, 1, 1, 1])), "not orthonormal"),
        (lambda: arkit_camera_to_world(np.diag([1.0, 1, -1, 1])), "reflection"),
        (lambda: arkit_camera_to_world(T_GL_YAW.T.reshape(-1)), "column_major=True"),
        (lambda: arkit_camera_to_world("identity"), "expected numbers"),
        (lambda: arkit_intrinsics(K.T), "column_major=True"),
        (lambda: arkit_intrinsics(K, scale_to=(640, 480)), "image_resolution"),
        (lambda: arkit_intrinsics(np.diag([-1.0, 1.0, 1.0])), "focal lengths must be positive"),
        (lambda: arkit_intrinsics([[FX, 2.0, CX], [0, FY, CY], [0, 0, 1]]), "skew"),
        (lambda: arcore_camera_to_world(translation=(0, 0, 0), quaternion_xyzw=(0, 0, 0, 0)), "zero norm"),
        (lambda: arcore_camera_to_world(translation=(0, 0), quaternion_xyzw=(0, 0, 0, 1)), "3 values"),
        (lambda: arcore_camera_to_world(translation=(0, 0, 0)), "needed together"),
        (lambda: arcore_camera_to_world(), "either matrix"),
        (lambda: arcore_camera_to_world(np.eye(4), translation=(0, 0, 0)), "not both"),
        (lambda: arcore_intrinsics((FX, FY), (CX, CY), (1920.5, 1440)), "positive integers"),
        (lambda: arcore_intrinsics((FX, np.inf), (CX, CY), (1920, 1440)), "NaN or infinity"),
        (lambda: rotate_image_frame(K, np.eye(4), (1920, 1440), 1.0), "must be an integer"),
        (lambda: rotate_image_frame(K, np.eye(4), (1920, 1440), True), "must be an integer"),
        (lambda: rotate_image_frame(K, np.eye(4)[:3], (1920, 1440), 1), r"expected a \(4, 4\) matrix"),
        (lambda: rotate_image_frame(K, np.eye(4), (1920,), 1), r"expected \(width, height\)"),
        (lambda: gravity_in_camera(np.eye(4), world_up=(0, 0, 0)), "zero length"),
        (lambda: gravity_in_camera(2 * np.eye(4)), "last row"),
    ],
)
def test_validation_errors(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_float32_rotation_within_tolerance_is_accepted_and_cleaned():
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]) + 2e-4  # off by 2e-4 per entry
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = R
    out = arkit_camera_to_world(T)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-12)
