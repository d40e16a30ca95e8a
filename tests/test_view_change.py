"""The novel-views protocol changes real frames by a known amount: the turned and downscaled image is
exactly what the changed K and pose project."""

import cv2
import numpy as np
import pytest

from onepose.core import geometry
from onepose.core.sequence import Box3D, PosedSequence
from onepose.evaluation.view_change import change_view


def dots_sequence(tmp_path, n: int = 2) -> tuple[PosedSequence, np.ndarray]:
    """Frames of white dots on black where 3D points project (fx != fy, an off-centre principal point)."""
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.15, 0.15, (25, 3))
    K = np.array([[500.0, 0, 300.3], [0, 540.0, 210.7], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.6]
    paths = []
    for i in range(n):
        image = np.zeros((480, 640, 3), np.uint8)
        for u, v in geometry.project(K, T, xyz)[0]:
            centre = (round(16 * u), round(16 * v))  # sub-pixel: 4 fractional bits
            cv2.circle(image, centre, 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), image)
    box = geometry.box_from_projection(K, T, xyz)
    seq = PosedSequence(
        name="dots",
        image_paths=paths,
        K=np.stack([K] * n),
        T_cam_obj=np.stack([T] * n),
        box=Box3D(xyz.min(0), xyz.max(0)),
        frame_ids=[str(i) for i in range(n)],
        boxes2d=np.stack([box] * n),
    )
    return seq, xyz


def dot_centres(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    count, labels = cv2.connectedComponents((gray > 40).astype(np.uint8))
    ys, xs = np.mgrid[: gray.shape[0], : gray.shape[1]]
    return np.array(
        [
            [
                np.average(xs[labels == k], weights=gray[labels == k]),
                np.average(ys[labels == k], weights=gray[labels == k]),
            ]
            for k in range(1, count)
        ]
    )


@pytest.mark.parametrize(
    ("roll", "scale", "whole_frame"),
    [
        (37.0, 1.0, False),
        (180.0, 1.0, False),
        (0.0, 0.5, False),
        (-75.0, 0.5, False),
        (90.0, 1.0, True),
        (-75.0, 0.5, True),
    ],
)
def test_changed_frames_are_what_the_changed_camera_sees(tmp_path, roll, scale, whole_frame):
    seq, xyz = dots_sequence(tmp_path)
    changed = change_view(seq, roll, scale, whole_frame=whole_frame)
    image = changed.load_image(0)
    expected, depth = geometry.project(changed.K[0], changed.T_cam_obj[0], xyz)
    if whole_frame:  # nothing turns out of the canvas: every dot of the frame is in it
        assert (expected >= 0).all() and (expected < np.array(image.shape[1::-1]) - 1).all()
        if roll == 90:  # portrait: the frame's 640 / fx by 480 / fy normalised extent, turned, in pixels
            assert image.shape[:2] == (np.ceil(640 / 500 * 540), np.ceil(480 / 540 * 500))
    else:
        assert image.shape[:2] == (round(480 * scale), round(640 * scale))
    found = dot_centres(image)
    inside = (
        (expected >= 3).all(1) & (expected[:, 0] < image.shape[1] - 3) & (expected[:, 1] < image.shape[0] - 3)
    )
    gaps = np.linalg.norm(expected[:, None] - expected[None], axis=2) + np.eye(len(expected)) * 1e9
    inside &= gaps.min(1) > 20 * scale  # dots that touch no other
    distance = np.linalg.norm(expected[inside, None] - found[None], axis=2).min(1)
    assert inside.sum() >= 10 and np.median(distance) < 0.5 and distance.max() < 1.5, distance
    x0, y0, x1, y1 = changed.boxes2d[0]  # the box holds what it held
    assert (expected[:, 0] >= x0 - 1).all() and (expected[:, 0] <= x1 + 1).all()
    assert (expected[:, 1] >= y0 - 1).all() and (expected[:, 1] <= y1 + 1).all()
    # the object's distance is unchanged, its rotation about the optical axis is the roll
    assert np.linalg.norm(changed.T_cam_obj[0, :3, 3]) == pytest.approx(
        np.linalg.norm(seq.T_cam_obj[0, :3, 3])
    )
    assert geometry.rotation_angle_deg(
        changed.T_cam_obj[0, :3, :3], seq.T_cam_obj[0, :3, :3]
    ) == pytest.approx(abs((roll + 180) % 360 - 180), abs=1e-6)


def test_random_rolls_are_per_frame_and_reproducible(tmp_path):
    seq, _ = dots_sequence(tmp_path, n=4)
    a, b = change_view(seq, "random", seed=3), change_view(seq, "random", seed=3)
    np.testing.assert_allclose(a.rolls_deg, b.rolls_deg)
    assert len(set(np.round(a.rolls_deg))) == 4
    assert change_view(seq) is seq  # no change asked: the sequence itself
    with pytest.raises(ValueError, match="scale"):
        change_view(seq, 0.0, 1.5)


def test_a_subset_keeps_each_frame_its_own_change(tmp_path):
    seq, _ = dots_sequence(tmp_path, n=3)
    changed = change_view(seq, "random", 0.5, seed=1)
    sub = changed.subset([2])
    np.testing.assert_array_equal(sub.load_image(0), changed.load_image(2))
    np.testing.assert_allclose(sub.T_cam_obj[0], changed.T_cam_obj[2])
    assert sub.rolls_deg[0] == changed.rolls_deg[2]
