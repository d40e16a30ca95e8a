"""Synthetic AR sessions: device poses with drift, jumps and noise, gravity, moves of the object."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from onepose.core.sequence import DataError
from onepose.readers import read_scan
from onepose.synthetic.ar_session import (
    SESSION_FILE,
    ARSessionConfig,
    ObjectMove,
    ar_video_config,
    read_ar_session,
    render_ar_session,
    session_poses,
)
from onepose.synthetic.video import handheld_poses

FPS = 30.0
QUIET = ARSessionConfig(
    drift_cm_per_min=0.0, drift_deg_per_min=0.0, noise_mm=0.0, noise_deg=0.0, gravity_noise_deg=0.0
)


def _poses(n: int, seed: int = 1) -> np.ndarray:
    return handheld_poses(n, 0.5, ar_video_config(n), seed=seed)[0]


def _yaw_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles of (..., 3, 3) rotations."""
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_true_camera_and_object_reproduce_the_rendered_pose():
    T_cam_obj = _poses(300)
    out = session_poses(T_cam_obj, FPS, ARSessionConfig(), np.random.default_rng(0))
    recovered = np.linalg.inv(out["T_world_cam_true"]) @ out["T_world_obj"]
    np.testing.assert_allclose(recovered, T_cam_obj, atol=1e-12)
    np.testing.assert_allclose(out["timestamps"], np.arange(300) / FPS)
    # the world is z up and the object stands upright in it, 0.5-1 m from the origin
    np.testing.assert_allclose(out["T_world_obj"][:, :3, 2], np.tile([0.0, 0.0, 1.0], (300, 1)), atol=1e-12)
    assert 0.5 <= np.linalg.norm(out["T_world_obj"][0, :3, 3]) <= 1.0
    # the reported pose is the drifted true pose up to the white noise
    D = out["drift"]
    err = np.linalg.inv(D @ out["T_world_cam_true"]) @ out["T_world_cam"]
    assert np.sqrt(np.mean(np.sum(err[:, :3, 3] ** 2, 1))) == pytest.approx(1e-3, rel=0.2)
    assert np.sqrt(np.mean(_angle_deg(err[:, :3, :3]) ** 2)) == pytest.approx(0.05, rel=0.2)


def test_drift_after_a_minute_matches_the_configured_rate():
    config = replace(ARSessionConfig(), jumps=(), moves=(), drift_cm_per_min=3.0, drift_deg_per_min=0.5)
    n = 1801  # frame 1800 is 60 s in
    T_cam_obj = np.tile(_poses(1), (n, 1, 1))
    ends_cm, ends_deg = [], []
    for seed in range(100):
        D = session_poses(T_cam_obj, FPS, config, np.random.default_rng(seed))["drift"]
        np.testing.assert_allclose(D[0], np.eye(4), atol=1e-15)  # no drift at the start
        np.testing.assert_allclose(D[:, :3, 2], np.tile([0.0, 0.0, 1.0], (n, 1)), atol=1e-12)  # yaw only
        ends_cm.append(100 * np.linalg.norm(D[-1, :3, 3]))
        ends_deg.append(_yaw_deg(D[-1, :3, :3]))
    assert np.sqrt(np.mean(np.square(ends_cm))) == pytest.approx(3.0, rel=0.3)
    assert np.sqrt(np.mean(np.square(ends_deg))) == pytest.approx(0.5, rel=0.3)


def test_relocalization_jump_is_a_step_in_the_drift():
    T_cam_obj = _poses(300)
    quiet = replace(QUIET, jumps=((0.5, 0.04, 2.0),))
    out = session_poses(T_cam_obj, FPS, quiet, np.random.default_rng(3))
    D = out["drift"]
    assert out["jump_frames"] == [150]
    np.testing.assert_allclose(D[:150], np.tile(np.eye(4), (150, 1, 1)), atol=1e-15)
    np.testing.assert_allclose(D[150:], np.tile(D[150], (150, 1, 1)), atol=1e-15)  # and stays jumped
    assert np.linalg.norm(D[150, :3, 3]) == pytest.approx(0.04)
    assert _yaw_deg(D[150, :3, :3]) == pytest.approx(2.0)

    # with the random walk: the step at the jump stands out of the walk's steps
    out = session_poses(T_cam_obj, FPS, replace(ARSessionConfig(), moves=()), np.random.default_rng(3))
    D = out["drift"]
    step = np.linalg.inv(D[:-1]) @ D[1:]  # step[i]: frame i -> i + 1, in the frame of D[i]
    move_mm = 1000 * np.linalg.norm((D[1:] @ np.linalg.inv(D[:-1]))[:, :3, 3], axis=1)
    j = out["jump_frames"][0]
    assert j == 165
    assert move_mm[j - 1] == pytest.approx(40.0, abs=3.0)
    assert _angle_deg(step[j - 1, :3, :3]) == pytest.approx(2.0, abs=0.05)
    others = np.delete(np.arange(len(step)), j - 1)
    assert move_mm[others].max() < 3.0 and _angle_deg(step[others, :3, :3]).max() < 0.05


def test_gravity_is_unit_and_close_to_the_true_down():
    T_cam_obj = _poses(600)
    out = session_poses(T_cam_obj, FPS, ARSessionConfig(moves=()), np.random.default_rng(5))
    gravity = out["gravity"]
    np.testing.assert_allclose(np.linalg.norm(gravity, axis=1), 1.0, atol=1e-12)
    down = np.einsum("nji,j->ni", out["T_world_cam_true"][:, :3, :3], [0.0, 0.0, -1.0])
    angle = np.degrees(np.arccos(np.clip(np.sum(gravity * down, 1), -1, 1)))
    assert np.sqrt(np.mean(angle**2)) == pytest.approx(0.5, rel=0.2)
    assert angle.max() < 5 * 0.5
    exact = session_poses(T_cam_obj, FPS, QUIET, np.random.default_rng(5))["gravity"]
    np.testing.assert_allclose(exact, down, atol=1e-12)


def test_moves_carry_the_object_by_exactly_the_move():
    n = 300
    moves = (
        ObjectMove(0.2, duration_s=1.0, translation=(0.15, 0.0, 0.0), yaw_deg=40.0),
        ObjectMove(0.7, duration_s=0.5, translation=(0.0, -0.1, 0.02), yaw_deg=-90.0),
    )
    out = session_poses(_poses(n), FPS, replace(ARSessionConfig(), moves=moves), np.random.default_rng(2))
    T = out["T_world_obj"]
    assert out["move_frames"] == [(60, 90), (210, 225)]
    expected = np.zeros(n, bool)
    expected[60:90] = expected[210:225] = True
    np.testing.assert_array_equal(out["moving"], expected)
    for a, b in [(0, 60), (90, 210), (225, n)]:  # still between the moves
        np.testing.assert_allclose(T[a:b], np.tile(T[a], (b - a, 1, 1)), atol=1e-15)
    for (first, after), m in zip(out["move_frames"], moves, strict=True):
        before, put = T[first - 1], T[after]
        np.testing.assert_allclose(put[:3, 3] - before[:3, 3], m.translation, atol=1e-12)
        np.testing.assert_allclose(put[:3, :3] @ before[:3, :3].T, _rz_deg(m.yaw_deg), atol=1e-12)
        # every frame of the move is on its way, strictly between the two poses
        gone = np.linalg.norm(T[first:after, :3, 3] - before[:3, 3], axis=1)
        assert np.all(gone > 0) and np.all(gone < np.linalg.norm(m.translation))
        assert np.all(np.diff(gone) > 0)
    np.testing.assert_allclose(T[:, :3, 2], np.tile([0.0, 0.0, 1.0], (n, 1)), atol=1e-12)  # upright

    with pytest.raises(ValueError, match="overlap"):
        session_poses(
            _poses(n),
            FPS,
            replace(QUIET, moves=(ObjectMove(0.2), ObjectMove(0.25))),
            np.random.default_rng(0),
        )
    with pytest.raises(ValueError, match="does not fit"):
        session_poses(_poses(20), FPS, ARSessionConfig(), np.random.default_rng(0))


def _rz_deg(yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_config_refuses_a_cut_and_a_still_camera():
    with pytest.raises(ValueError, match="cut_at"):
        ARSessionConfig(video=ar_video_config(cut_at=0.5))
    with pytest.raises(ValueError, match="orbit"):
        ARSessionConfig(video=ar_video_config(motion="held"))
    assert ARSessionConfig().video.frames == 300 and ARSessionConfig().video.cut_at is None


@pytest.fixture(scope="module")
def tiny_session(tmp_path_factory):
    config = ARSessionConfig(
        video=ar_video_config(24, image_size=(160, 120)),
        jumps=((0.25, 0.04, 2.0),),
        moves=(ObjectMove(0.5, duration_s=0.2),),
        seed=4,
    )
    root = tmp_path_factory.mktemp("ar")
    scan, session = render_ar_session(root, "box", seed=1, config=config, n_scan=4)
    return config, scan, session


def test_render_and_read_ar_session(tiny_session):
    config, scan, session = tiny_session
    assert len(read_scan(scan)) == 4
    ar = read_ar_session(session)
    assert len(ar) == len(ar.sequence) == 24 and ar.config == config
    assert ar.sequence.load_image(0).shape == (120, 160, 3)
    assert ar.move_frames == [(12, 18)] and ar.jump_frames == [6]
    assert ar.moving.dtype == bool and ar.moving.sum() == 6
    np.testing.assert_allclose(ar.timestamps, np.arange(24) / 30.0)
    # the rendered ground truth and the world poses agree exactly
    np.testing.assert_allclose(
        np.linalg.inv(ar.T_world_cam_true) @ ar.T_world_obj, ar.sequence.T_cam_obj, atol=1e-12
    )
    # the file holds what session_poses gives for the rendered poses and the seeds
    again = session_poses(ar.sequence.T_cam_obj, 30.0, config, np.random.default_rng([1, config.seed]))
    np.testing.assert_allclose(ar.T_world_cam, again["T_world_cam"], atol=1e-12)
    np.testing.assert_allclose(ar.gravity, again["gravity"], atol=1e-12)
    np.testing.assert_allclose(ar.drift, again["drift"], atol=1e-12)


def test_read_ar_session_rejects_a_corrupt_file(tiny_session, tmp_path):
    _, _, session = tiny_session
    copy = tmp_path / "session"
    shutil.copytree(session, copy)
    path = copy / SESSION_FILE
    good = path.read_text()

    path.write_text(good[: len(good) // 2])
    with pytest.raises(DataError, match=f"{SESSION_FILE}: not valid JSON"):
        read_ar_session(copy)

    doc = json.loads(good)
    doc["frames"][3]["gravity"] = [0.0, 1.0]
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match=f"{SESSION_FILE}: 'gravity' must have shape"):
        read_ar_session(copy)

    doc = json.loads(good)
    doc["frames"][5]["device_pose"][0][3] = float("nan")
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="'device_pose' contains NaN"):
        read_ar_session(copy)

    doc = json.loads(good)
    del doc["frames"][-1]
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="23 frames but the scan has 24"):
        read_ar_session(copy)

    path.unlink()
    with pytest.raises(DataError, match="AR session file is missing"):
        read_ar_session(copy)
