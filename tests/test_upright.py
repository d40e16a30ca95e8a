"""Gravity-upright crops (onepose.localization.upright): rolls, the map's up, the turn, exact keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from onepose.core.bundle import Bundle
from onepose.core.timings import StageTimings
from onepose.features.extractors import FeatureConfig, load_extractor
from onepose.localization.localizer import Localizer, unrotate_keypoints
from onepose.localization.upright import image_roll_deg, map_up_roll, upright_turns
from onepose.synthetic.cameras import look_at
from services.client.ar import rotate_image_frame

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
CENTRE = np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize(
    ("direction", "roll"),
    [((0, -1, 0), 0.0), ((-1, 0, 0), 90.0), ((1, 0, 0), -90.0), ((0, 1, 0), 180.0), ((-1, -1, 0), 45.0)],
    ids=["up", "left", "right", "down", "up-left"],
)
def test_image_roll_of_a_direction(direction, roll):
    got = image_roll_deg(K, CENTRE, np.asarray(direction, float))
    assert abs((got - roll + 180) % 360 - 180) < 1e-6


def test_upright_turns_undo_a_phone_turned_on_its_side():
    box = np.array([270.0, 190, 370, 290])
    assert upright_turns(K, box, np.array([0.0, 1.0, 0.0]), 0.0) == 0  # held upright: down is +y
    # the camera rolled so that down is +x in the image: up points left (+90), np.rot90 by 3 turns it back
    assert upright_turns(K, box, np.array([1.0, 0.0, 0.0]), 0.0) == 3
    assert upright_turns(K, box, np.array([-1.0, 0.0, 0.0]), 0.0) == 1
    assert upright_turns(K, box, np.array([0.0, -1.0, 0.0]), 0.0) == 2
    # a map whose images saw the object's up at +90 (a scan in landscape): an upright query turns by one
    assert upright_turns(K, box, np.array([0.0, 1.0, 0.0]), 90.0) == 1


def test_turns_from_a_rotated_frame_bring_its_gravity_back_down():
    """A frame turned by rotate_image_frame (as an app sends a portrait image): the turn computed from its
    own gravity is the one that undoes the app's turn."""
    T_world_cam = np.linalg.inv(look_at(np.array([0.6, 0.0, 0.3]), np.zeros(3)))  # z-up world, upright
    gravity = T_world_cam[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    box = np.array([270.0, 190, 370, 290])
    assert upright_turns(K, box, gravity, 0.0) == 0
    for clockwise in (1, 2, 3):
        K2, T2, (w2, h2) = rotate_image_frame(K, T_world_cam, (640, 480), clockwise)
        g2 = T2[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        box2 = np.array([w2 / 2 - 50, h2 / 2 - 50, w2 / 2 + 50, h2 / 2 + 50])
        assert upright_turns(K2, box2, g2, 0.0) == clockwise % 4  # np.rot90 k counter-clockwise undoes it


def bundle_with_views(rolls_deg: list[float]) -> Bundle:
    """A bundle whose mapping images look at the origin with the given camera rolls (nothing else set)."""
    Ts = [
        look_at(np.array([0.5 * np.cos(a), 0.5 * np.sin(a), 0.2]), np.zeros(3), r)
        for a, r in zip(np.linspace(0, 2 * np.pi, len(rolls_deg), endpoint=False), rolls_deg, strict=True)
    ]
    empty = np.zeros((0,))
    return Bundle(
        points3d=np.zeros((0, 3), np.float32),
        point_descriptors=np.zeros((0, 64), np.float32),
        track_offsets=np.zeros(1, np.int64),
        track_images=empty.astype(np.int32),
        track_keypoints=empty.astype(np.int32),
        track_descriptors=np.zeros((0, 64), np.float32),
        view_track_descriptors=np.zeros((0, 0, 64), np.float16),
        image_offsets=np.zeros(len(Ts) + 1, np.int64),
        keypoints=np.zeros((0, 2), np.float32),
        descriptors=np.zeros((0, 64), np.float16),
        keypoint_point3d=empty.astype(np.int32),
        image_K=np.stack([K] * len(Ts)),
        image_T_cam_obj=np.stack(Ts),
        image_global=np.zeros((len(Ts), 8), np.float32),
        vlad_codebook=np.zeros((1, 64), np.float32),
        box_min=np.array([-0.05, -0.05, -0.05]),
        box_max=np.array([0.05, 0.05, 0.05]),
    )


def test_map_up_roll_of_an_upright_and_of_a_turned_scan():
    roll, spread = map_up_roll(bundle_with_views([0.0] * 12))
    assert abs(roll) < 1.0 and spread < 1.0
    roll, spread = map_up_roll(bundle_with_views([0.0, 90.0, 180.0, 270.0] * 3))  # turned in the hand
    assert spread > 30.0


def test_gravity_upright_crop_turns_the_keypoints_exactly():
    """The crop of a frame turned by a phone comes back upright: the features are those of the upright crop,
    and its keypoints land exactly where the turn puts the upright crop's keypoints."""
    rng = np.random.default_rng(0)
    crop = (rng.random((64, 64, 3)) * 255).astype(np.uint8).repeat(8, 0).repeat(8, 1)  # 512 x 512 blocks
    localizer = Localizer.__new__(Localizer)  # describe() needs only the extractor
    localizer.extractor = load_extractor(FeatureConfig())
    timings = StageTimings(features=0.0)
    upright = localizer.describe(crop, 0, timings)
    turned = np.ascontiguousarray(
        np.rot90(crop, -1)
    )  # the phone turned: the crop is upright turned clockwise
    back = localizer.describe(turned, 1, timings)  # the turn upright_turns gives for it (tested above)
    np.testing.assert_array_equal(back.descriptors, upright.descriptors)
    expected = unrotate_keypoints(upright.keypoints, 1, 512)  # upright keypoints, in the turned crop's pixels
    np.testing.assert_allclose(back.keypoints, expected, atol=1e-4)
    # and that is where the turn sends each pixel: (u, v) of the upright crop is (511 - v, u) turned clockwise
    np.testing.assert_allclose(
        expected, np.stack([511 - upright.keypoints[:, 1], upright.keypoints[:, 0]], 1), atol=1e-4
    )
