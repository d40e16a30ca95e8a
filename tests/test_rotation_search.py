"""Test-time rotation search: keypoints found on a turned crop map back to the crop exactly;
turned views localize."""

import numpy as np
import pytest

from onepose.evaluation import metrics
from onepose.localization.localizer import LocalizeConfig, Localizer, unrotate_keypoints
from tests.helpers.tracking_case import quarter_turned_frame, tracking_case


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
    feature_settings = {"name": "sift", "max_keypoints": 100, "detection_threshold": None}


def test_search_localizes_a_quarter_turned_view_and_keeps_an_upright_one():
    case = tracking_case()
    video = case.video
    search = Localizer(case.bundle, config=LocalizeConfig(rotations=(0, 1, 2, 3), use_views=False))
    for view, view_K, view_T, box in (
        quarter_turned_frame(video),
        (video.load_image(0), video.K[0], video.T_cam_obj[0], video.boxes2d[0]),
    ):
        result = search(view, view_K, box)
        t_err, R_err = metrics.pose_errors(result.T_cam_obj, view_T)
        assert t_err < 2.0 and R_err < 3.0, (t_err, R_err)
