"""Test-time rotation search: keypoints found on a turned crop map back to the crop exactly."""

import numpy as np
import pytest

from onepose.localize import LocalizeConfig, Localizer, unrotate_keypoints


@pytest.mark.parametrize("turns", [0, 1, 2, 3, 5])
def test_unrotate_keypoints_undoes_rot90(turns):
    size = 64
    image = np.zeros((size, size), np.uint8)
    image[40, 10] = 255  # (x, y) = (10, 40)
    rotated = np.rot90(image, turns)
    y, x = np.argwhere(rotated == 255)[0]
    assert unrotate_keypoints(np.array([[x, y]], float), turns, size).tolist() == [[10.0, 40.0]]


def test_empty_rotation_list_is_rejected():
    with pytest.raises(ValueError, match="rotations"):
        Localizer.__init__(object.__new__(Localizer), _TinyBundle(), "avg-nn", LocalizeConfig(rotations=()))


class _TinyBundle:
    feature_name = "sift"
    meta = {"features": {"name": "sift", "max_keypoints": 100, "detection_threshold": None}}
