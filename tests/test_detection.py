"""Bundle-only detector: window tiling, IoU, and box accuracy on rendered frames."""

import cv2
import numpy as np
import pytest
import torch

from onepose.core import geometry
from onepose.features.extractors import set_xfeat_runtime
from onepose.features.matching import mutual_nn
from onepose.localization.detection import (
    DescribedFrame,
    Detector,
    DetectorConfig,
    box_iou,
    localize_without_box,
    mutual_matches,
    windows,
)
from onepose.localization.localizer import Localizer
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
    detector = Detector(case.bundle)
    detection = detector(noise, case.video.K[0])
    config = DetectorConfig()
    assert detector.cropped == {0.25}  # 4x the crop scale would need a 2048 px description of the frame
    # per scale, the most promising windows go through PnP: 1 + 6 of the 1 + 6 windows of scales 1 and 1/2;
    # all 35 windows of 1/4 (their coarse poses rank the windows that are cropped and described)
    tried = sum(
        len(windows(noise.shape, s, 0.5))
        if s in detector.cropped
        else min(len(windows(noise.shape, s, 0.5)), config.max_windows)
        for s in config.window_scales
    )
    assert not detection.success and detection.box is None and detection.windows == tried == 42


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


def test_window_matches_are_the_mutual_nearest_neighbours_of_the_window_alone():
    """Sharing one frame-to-points similarity between windows changes no match: the same pairs as mutual
    nearest neighbours computed on the window's keypoints alone."""
    rng = np.random.default_rng(0)

    def unit(n: int) -> np.ndarray:
        d = rng.normal(size=(n, 16)).astype(np.float32)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    frame_desc, point_desc = unit(300), unit(120)
    similarity = frame_desc @ point_desc.T
    nearest = similarity.argmax(1)
    frame = DescribedFrame(
        None,
        torch.from_numpy(frame_desc),
        torch.from_numpy(point_desc),
        None,
        None,
        None,
        nearest,
        None,
    )
    for inside in (np.arange(300), np.sort(rng.choice(300, 80, replace=False)), np.arange(10, 40)):
        keypoints, points, scores = mutual_matches(frame, inside)
        expected, expected_scores = mutual_nn(frame_desc[inside], point_desc)
        assert sorted(zip(keypoints.tolist(), points.tolist(), strict=True)) == sorted(
            zip(inside[expected[:, 0]].tolist(), expected[:, 1].tolist(), strict=True)
        )
        order, expected_order = np.argsort(keypoints), np.argsort(expected[:, 0])
        np.testing.assert_allclose(scores[order], expected_scores[expected_order], atol=1e-6)


def test_box_free_estimation_stops_at_the_first_accepted_estimate():
    case = tracking_case()
    video = case.video
    detector, localizer = Detector(case.bundle), Localizer(case.bundle)
    image, K = video.load_image(0), video.K[0]
    boxes = []

    def estimate(box):
        boxes.append(box)
        return localizer(image, K, box)

    detection, result = localize_without_box(detector, estimate, image, K)
    assert result.success and result.num_inliers >= 15 and len(boxes) == 1
    gt = geometry.box_from_projection(K, video.T_cam_obj[0], video.box.corners())
    assert box_iou(detection.box, gt) > 0.5
    boxes.clear()
    # nothing is good enough: every scale's candidate is estimated, and the best estimate is kept
    _, best = localize_without_box(detector, estimate, image, K, accept_inliers=10**6)
    assert len(boxes) == len(detector.config.window_scales)
    assert best.num_inliers >= result.num_inliers


def test_prepare_makes_ready_every_network_input_a_frame_of_that_size_needs():
    """Under ONNX Runtime, a detector prepared for a frame size runs its first frame of that size on no
    size that is still to be exported (frame sides that are no multiples of 32 included)."""
    pytest.importorskip("onnxruntime")
    set_xfeat_runtime("onnxruntime")
    case = tracking_case()
    # small descriptions and crops keep the exports short: 64 / 128 px, the 1/4 windows cropped at 64 px
    detector = Detector(case.bundle, DetectorConfig(resolutions=(64, 128)), crop_size=64)
    image = cv2.resize(case.video.load_image(0), (130, 90), interpolation=cv2.INTER_AREA)
    K = case.video.K[0] * np.array([[130 / 640], [90 / 480], [1]])
    network = detector.extractors[64].onnx
    detector.prepare(*image.shape[:2])
    expected = {(32, 64), (64, 128), (64, 64)}  # 64 x 44 and 128 x 89 frames, 64 x 64 crops
    assert expected <= {size for size, session in network.sessions.items() if session is not None}
    exporting = set(network.exporting)
    detector(image, K)
    assert network.exporting == exporting  # nothing was left to export in the background
