import numpy as np
import pytest

from onepose.core import geometry
from onepose.localization.localizer import LocalizeConfig, crop_pnp
from onepose.localization.pnp import PnPConfig, solve_pnp
from onepose.mapping.pairs import pairs_from_poses
from onepose.mapping.triangulation import (
    TriangulationConfig,
    build_tracks,
    epipolar_distance,
    fundamental_from_poses,
    triangulate_tracks,
)

K = np.array([[600.0, 0, 320], [0, 590.0, 240], [0, 0, 1]])


ORIGIN = np.zeros(3)
Z_UP = np.array([0, 0, 1.0])


def look_at(center: np.ndarray, target=ORIGIN, up=Z_UP) -> np.ndarray:
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ center
    return T


def orbit(n: int, radius=0.6, elevation=0.3) -> np.ndarray:
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([look_at(np.array([radius * np.cos(a), radius * np.sin(a), elevation])) for a in az])


def test_crop_keeps_projection_consistent():
    rng = np.random.default_rng(0)
    T = look_at(np.array([0.5, 0.1, 0.2]))
    points = rng.uniform(-0.05, 0.05, (50, 3))
    uv, _ = geometry.project(K, T, points)
    box = np.array([250.3, 180.7, 390.1, 330.2])
    image = np.zeros((480, 640, 3), np.uint8)
    crop, K_crop, A = geometry.crop(image, K, box, (512, 384))
    assert crop.shape == (384, 512, 3)
    uv_crop, _ = geometry.project(K_crop, T, points)
    np.testing.assert_allclose(uv_crop, uv @ A[:2, :2].T + A[:2, 2], atol=1e-9)
    # box edges land on the crop's outer pixel edges (pixel centres at integers)
    np.testing.assert_allclose(A[:2, :2] @ box[:2] + A[:2, 2], [-0.5, -0.5])
    np.testing.assert_allclose(A[:2, :2] @ box[2:] + A[:2, 2], [511.5, 383.5])


def test_crop_samples_the_right_pixels():
    image = np.zeros((480, 640, 3), np.uint8)
    image[200:210, 300:310] = 255  # a 10x10 white square, pixel centres 200..209
    box = np.array([289.5, 189.5, 329.5, 229.5])  # 40 px around it, edges on pixel borders
    crop, _, _ = geometry.crop(image, K, box, (40, 40))
    ys, xs = np.nonzero(crop[..., 0] > 127)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (10, 19, 10, 19)


def test_square_box_keeps_center_and_takes_longer_side():
    box = geometry.square_box(np.array([10.0, 20.0, 50.0, 30.0]))
    np.testing.assert_allclose(box, [10, 5, 50, 45])


def test_pnp_recovers_known_pose_with_outliers():
    rng = np.random.default_rng(1)
    T = look_at(np.array([0.4, -0.3, 0.25]))
    points = rng.uniform(-0.08, 0.08, (300, 3))
    uv, _ = geometry.project(K, T, points)
    uv += rng.normal(0, 0.5, uv.shape)
    outliers = rng.random(300) < 0.4
    uv[outliers] = rng.uniform(0, 640, (outliers.sum(), 2))
    for backend in ("poselib", "pycolmap", "opencv"):
        result = solve_pnp(uv, points, K, (640, 480), PnPConfig(backend=backend, threshold_px=3.0))
        assert result.T_cam_obj is not None, backend
        t_err = np.linalg.norm(result.T_cam_obj[:3, 3] - T[:3, 3])
        R_err = geometry.rotation_angle_deg(result.T_cam_obj[:3, :3], T[:3, :3])
        assert t_err < 0.003 and R_err < 0.5, (backend, t_err, R_err)
        assert result.inliers[~outliers].mean() > 0.95
        assert result.inliers[outliers].mean() < 0.05


def test_progressive_sampling_finds_a_pose_that_few_uniform_trials_miss_when_scores_rank_it_first():
    """95 % outliers: 100 uniform P3P samples hold an all-inlier one with probability ~1 %; samples drawn
    in score order, where the inliers score highest, hold one at once."""
    rng = np.random.default_rng(3)
    T = look_at(np.array([0.4, -0.3, 0.25]))
    points = rng.uniform(-0.08, 0.08, (400, 3))
    uv, _ = geometry.project(K, T, points)
    inlier = np.zeros(400, bool)
    inlier[rng.choice(400, 20, replace=False)] = True
    uv[~inlier] = rng.uniform(0, 640, ((~inlier).sum(), 2))
    scores = np.where(inlier, rng.uniform(0.8, 1.0, 400), rng.uniform(0.5, 0.9, 400))
    config = PnPConfig(threshold_px=2.0, max_iterations=100)
    ordered = solve_pnp(uv, points, K, (640, 480), config, scores)
    assert ordered.T_cam_obj is not None
    assert geometry.rotation_angle_deg(ordered.T_cam_obj[:3, :3], T[:3, :3]) < 0.5
    assert ordered.inliers[inlier].all()
    uniform = solve_pnp(uv, points, K, (640, 480), config)  # no scores: uniform sampling
    assert uniform.T_cam_obj is None or not uniform.inliers[inlier].all()


def test_crop_threshold_adds_image_pixels_times_the_upsampling_up_to_its_cap():
    config = LocalizeConfig()
    assert crop_pnp(config, 0.8).threshold_px == pytest.approx(4.0 + 1.5 * 0.8)  # a full 640 px frame
    assert crop_pnp(config, 6.0).threshold_px == pytest.approx(13.0)  # a 85 px LM-O object
    assert crop_pnp(config, 25.0).threshold_px == config.max_threshold_px  # a 20 px box
    assert crop_pnp(config, 6.0).max_iterations == config.pnp.max_iterations


def test_pnp_reports_failure_on_too_few_points():
    result = solve_pnp(np.zeros((3, 2)), np.zeros((3, 3)), K, (640, 480), PnPConfig())
    assert result.T_cam_obj is None and result.num_inliers == 0


def test_epipolar_distance_zero_for_true_matches_large_for_wrong():
    rng = np.random.default_rng(2)
    T0, T1 = orbit(8)[[0, 1]]
    points = rng.uniform(-0.05, 0.05, (20, 3))
    x0, _ = geometry.project(K, T0, points)
    x1, _ = geometry.project(K, T1, points)
    F = fundamental_from_poses(K, T0, K, T1)
    assert epipolar_distance(F, x0, x1).max() < 1e-6
    assert np.median(epipolar_distance(F, x0, x1[::-1])) > 1.0


def test_triangulation_recovers_known_points():
    rng = np.random.default_rng(3)
    poses = orbit(6)
    points = rng.uniform(-0.05, 0.05, (40, 3))
    keypoints = [geometry.project(K, T, points)[0] + rng.normal(0, 0.3, (40, 2)) for T in poses]
    keypoints[2][5] += 40  # a gross outlier observation of point 5
    matches = {(i, i + 1): np.stack([np.arange(40), np.arange(40)], 1) for i in range(5)}
    tracks = build_tracks([40] * 6, matches)
    assert len(tracks) == 40 and all(len(t) == 6 for t in tracks)
    tri = triangulate_tracks(
        tracks, keypoints, np.stack([K] * 6), poses, [(640, 480)] * 6, TriangulationConfig()
    )
    assert len(tri.xyz) == 40
    order = [int(t[0, 1]) for t in tri.tracks]
    assert np.abs(tri.xyz - points[order]).max() < 0.001  # < 1 mm at 0.6 m
    outlier_track = tri.tracks[order.index(5)]
    assert 2 not in outlier_track[:, 0]  # the outlier observation was dropped
    assert tri.reprojection_error.max() < 1.5


def test_pairs_respect_rotation_limits():
    poses = orbit(36)  # 10 degrees apart
    pairs = pairs_from_poses(poses, num_neighbors=3, min_rotation_deg=15, max_rotation_deg=45)
    for i, j in pairs:
        angle = geometry.rotation_angle_deg(poses[i, :3, :3], poses[j, :3, :3])
        assert 15 <= angle <= 45
    assert len(pairs) >= 36


@pytest.mark.parametrize("n", [1, 2])
def test_build_tracks_handles_tiny_graphs(n):
    assert build_tracks([5] * n, {}) == []
