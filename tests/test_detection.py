"""Bundle-only detector: window tiling, IoU, and box accuracy on rendered frames."""

import cv2
import numpy as np
import pytest

from onepose.core import geometry
from onepose.localization.detection import Detector, DetectorConfig, box_iou, windows
from tests.helpers.tracking_case import tracking_case


def test_windows_tile_the_image():
    assert len(windows((480, 640), 1.0, 0.5)) == 1
    tiles = windows((480, 640), 0.5, 0.5)
    covered = np.zeros((480, 640), bool)
    for x0, y0, x1, y1 in tiles:
        assert x1 - x0 == pytest.approx(320) and y1 - y0 == pytest.approx(320)
        covered[max(0, int(np.ceil(y0))) : int(y1) + 1, max(0, int(np.ceil(x0))) : int(x1) + 1] = True
    assert covered.all()
    assert len(tiles) == 6  # 3 across, 2 down at half overlap


def test_box_iou():
    a = np.array([0, 0, 10, 10.0])
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, np.array([5, 0, 15, 10.0])) == pytest.approx(50 / 150)
    assert box_iou(a, np.array([20, 20, 30, 30.0])) == 0.0


def test_detector_finds_the_rendered_object():
    case = tracking_case()
    video, events = case.video, case.events
    detector = Detector(case.bundle)
    frames = [i for i in range(0, len(video), 6) if events["occluded_share"][i] == 0][:6]
    ious = []
    for i in frames:
        detection = detector(video.load_image(i), video.K[i])
        gt = geometry.box_from_projection(video.K[i], video.T_cam_obj[i], video.box.corners())
        ious.append(box_iou(detection.box, gt) if detection.success else 0.0)
    assert np.mean(np.array(ious) >= 0.5) >= 5 / 6, ious
    assert np.median(ious) > 0.7, ious


def test_detector_reports_no_box_without_the_object():
    case = tracking_case()
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    detection = Detector(case.bundle)(noise, case.video.K[0])
    every_window = sum(len(windows(noise.shape, scale, 0.5)) for scale in DetectorConfig().window_scales)
    assert not detection.success and detection.box is None and detection.windows == every_window == 42


def test_detector_finds_the_object_off_centre_in_a_larger_cluttered_frame():
    """The frame pasted into a corner of a 4x larger canvas of clutter: the object covers ~5 % of it."""
    case = tracking_case()
    video = case.video
    rng = np.random.default_rng(1)
    canvas = cv2.resize(
        rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (1280, 960), interpolation=cv2.INTER_NEAREST
    )
    ious = []
    for i in [i for i in range(0, len(video), 6) if case.events["occluded_share"][i] == 0][:3]:
        x, y = 600, 440
        canvas[y : y + 480, x : x + 640] = video.load_image(i)
        K = video.K[i].copy()
        K[:2, 2] += [x, y]
        detection = Detector(case.bundle)(canvas, K)
        gt = geometry.box_from_projection(K, video.T_cam_obj[i], video.box.corners())
        ious.append(box_iou(detection.box, gt) if detection.success else 0.0)
    assert min(ious) > 0.5, ious
