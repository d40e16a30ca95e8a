"""2D object detection with nothing but the bundle: 2D-3D matching + coarse PnP in windows of the frame.

No per-object training. Windows of one scale tile the frame (the whole frame first, then overlapping finer
windows: a small object vanishes when the whole frame is resized to one crop, and its inliers drown among
the whole frame's wrong matches). For each scale the frame is described once, at the resolution where a
window has the estimator's crop scale; the keypoints inside each window are matched to the bundle's 3D
points and go through PnP. The pose with the most inliers wins, scanning stops at the first scale with a
confident pose, and the box is the pose's projected 3D box.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.timings import StageTimings
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.localization.localizer import LocalizationResult, Localizer, full_frame_box
from onepose.localization.matchers import load_matcher
from onepose.localization.pnp import PnPConfig, solve_pnp


@dataclass(frozen=True)
class DetectorConfig:
    # window side / the image's longer side, coarse to fine. On LM-O (objects 30-140 px in 640 x 480 frames)
    # adding 0.25 raised detection success on 4 objects from 0.46 / 0.08 / 0 / 0 to 0.85 / 0.42 / 0.25 / 0.23
    # at 5x the cost (1.5 s against 0.3 s a frame on 2 CPU cores), paid only when coarser scales find nothing
    window_scales: tuple[float, ...] = (1.0, 0.5, 0.25)
    overlap: float = 0.5  # of neighbouring windows at one scale
    max_resolution: int = 2048  # cap on the resized frame's longer side, pixels
    keypoints_per_crop: int | None = (
        None  # per crop_size^2 of resized frame; None: the bundle's extraction budget
    )
    min_inliers: int = 12  # a coarse pose with fewer inliers is no detection
    confident_inliers: int = 40  # stop at the first scale that reaches this many
    max_box_scale: float = 1.5  # reject boxes larger than this times the image's longer side
    # windows without the object give few inliers among many matches: a RANSAC that gives up sooner;
    # the threshold is in resized-frame pixels, i.e. crop pixels
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(max_iterations=1000))


@dataclass
class Detection:
    box: np.ndarray | None  # [x0, y0, x1, y1] tight box of the projected 3D box; None when not found
    T_cam_obj: np.ndarray | None  # the coarse pose behind it
    num_inliers: int
    windows: int  # windows with enough matches for PnP
    timings_ms: StageTimings

    @property
    def success(self) -> bool:
        return self.box is not None


def windows(image_shape: tuple[int, ...], scale: float, overlap: float) -> list[np.ndarray]:
    """Square windows of side scale * longer side tiling the image with the given overlap."""
    h, w = image_shape[:2]
    if scale >= 1.0:
        return [full_frame_box(image_shape)]
    side = scale * max(w, h)
    step = side * (1 - overlap)

    def starts(length: float) -> np.ndarray:
        n = max(1, int(np.ceil((length - side) / step)) + 1)
        return (
            np.linspace(-0.5, length - 0.5 - side, n)
            if length > side
            else np.array([(length - side) / 2 - 0.5])
        )

    return [np.array([x, y, x + side, y + side]) for y in starts(h) for x in starts(w)]


def plausible_box(
    box: np.ndarray, T: np.ndarray, corners: np.ndarray, image_shape: tuple[int, ...], max_scale: float
) -> bool:
    """In front of the camera, centred inside the image and not absurdly large."""
    h, w = image_shape[:2]
    depth = geometry.transform(T, corners)[:, 2]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    side = max(box[2] - box[0], box[3] - box[1])
    return bool(depth.min() > 0 and 0 <= cx < w and 0 <= cy < h and 4 <= side <= max_scale * max(w, h))


class Detector:
    """Finds the object's 2D box in a frame with the estimator's features and matcher;
    holds no per-frame state."""

    def __init__(
        self,
        bundle: Bundle,
        method: str = "avg-nn",
        config: DetectorConfig = DetectorConfig(),
        crop_size: int = 512,
    ):
        self.bundle = bundle
        self.config = config
        self.corners = bundle.box.corners()
        self.resolutions = {
            scale: min(config.max_resolution, round(crop_size / scale)) for scale in config.window_scales
        }
        features = FeatureConfig(**bundle.feature_settings)
        per_crop = config.keypoints_per_crop or features.max_keypoints
        # the budget grows with the area so that every window keeps the estimator's keypoint density
        self.extractors = {
            r: load_extractor(replace(features, max_keypoints=round(per_crop * (r / crop_size) ** 2)))
            for r in set(self.resolutions.values())
        }
        self.matcher = load_matcher(method, bundle.feature_name)

    def describe(
        self, image: np.ndarray, K: np.ndarray, resolution: int
    ) -> tuple[Features, np.ndarray, np.ndarray, tuple[int, int]]:
        """Features of the frame resized to `resolution` (longer side): (features, their keypoints in image
        pixels, K of the resized frame, its size)."""
        h, w = image.shape[:2]
        s = resolution / max(h, w)
        size = (max(1, round(w * s)), max(1, round(h * s)))
        frame, K_frame, A = geometry.crop(image, K, np.array([-0.5, -0.5, w - 0.5, h - 0.5]), size)
        features = self.extractors[resolution](frame)
        return features, (features.keypoints - A[:2, 2]) / np.diag(A)[:2], K_frame, size

    def __call__(self, image: np.ndarray, K: np.ndarray) -> Detection:
        t0 = time.perf_counter()
        described: dict[int, tuple] = {}
        features_ms = 0.0
        best: tuple[int, np.ndarray, np.ndarray] | None = None
        tried, matching_ms = 0, 0.0
        for scale in self.config.window_scales:
            resolution = self.resolutions[scale]
            if resolution not in described:
                tf = time.perf_counter()
                described[resolution] = self.describe(image, K, resolution)
                features_ms += (time.perf_counter() - tf) * 1000
            features, keypoints, K_frame, size = described[resolution]
            for window in windows(image.shape, scale, self.config.overlap):
                inside = np.flatnonzero((keypoints >= window[:2]).all(1) & (keypoints <= window[2:]).all(1))
                if len(inside) < self.config.min_inliers:
                    continue
                # matched per window: mutual matching among the whole frame's keypoints would let background
                # clutter take a small object's 3D points
                tm = time.perf_counter()
                window_features = features.select(inside)
                corr = self.matcher(window_features, self.bundle)
                matching_ms += (time.perf_counter() - tm) * 1000
                if len(corr) < self.config.min_inliers:
                    continue
                tried += 1
                uv = window_features.keypoints[corr.keypoint_ids]
                result = solve_pnp(uv, self.bundle.points3d[corr.point_ids], K_frame, size, self.config.pnp)
                if result.T_cam_obj is None or result.num_inliers < self.config.min_inliers:
                    continue
                box = geometry.box_from_projection(K, result.T_cam_obj, self.corners)
                if not plausible_box(
                    box, result.T_cam_obj, self.corners, image.shape, self.config.max_box_scale
                ):
                    continue
                if best is None or result.num_inliers > best[0]:
                    best = (result.num_inliers, box, result.T_cam_obj)
            if best is not None and best[0] >= self.config.confident_inliers:
                break
        total = (time.perf_counter() - t0) * 1000
        timings = StageTimings(
            features=features_ms, matching=matching_ms, pnp=total - features_ms - matching_ms, total=total
        )
        if best is None:
            return Detection(None, None, 0, tried, timings)
        return Detection(best[1], best[2], best[0], tried, timings)


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def localize_without_box(
    detector: Detector,
    localizer: Localizer,
    image: np.ndarray,
    K: np.ndarray,
    gravity: np.ndarray | None = None,
) -> tuple[Detection, LocalizationResult | None]:
    """Box-free estimation of one frame: the detector's box, then the estimator in it."""
    detection = detector(image, K)
    if not detection.success:
        return detection, None
    return detection, localizer(image, K, geometry.square_box(detection.box), gravity)
