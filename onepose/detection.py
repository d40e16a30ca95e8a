"""2D object detection with nothing but the bundle: 2D-3D matching in windows of the frame + coarse PnP.

No per-object training: each window (the whole frame, then overlapping windows at finer scales, since
small objects vanish when the whole frame is resized to the crop) is localized against the bundle's 3D
points; the window whose pose has the most PnP inliers wins, and the box is its projected 3D box.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry
from .bundle import Bundle
from .localize import LocalizationResult, LocalizeConfig, Localizer, full_frame_box
from .pnp import PnPConfig


@dataclass(frozen=True)
class DetectorConfig:
    window_scales: tuple[float, ...] = (1.0, 0.5)  # window side / the image's longer side, coarse to fine
    overlap: float = 0.5  # of neighbouring windows at one scale
    min_inliers: int = 12  # a coarse pose with fewer inliers is no detection
    confident_inliers: int = 40  # stop at the first scale that reaches this many
    max_box_scale: float = 1.5  # reject boxes larger than this times the image's longer side
    # windows without the object give few inliers among many matches: a RANSAC that gives up sooner
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(max_iterations=1000))


@dataclass
class Detection:
    box: np.ndarray | None  # [x0, y0, x1, y1] tight box of the projected 3D box; None when not found
    T_cam_obj: np.ndarray | None  # the coarse pose behind it
    num_inliers: int
    windows: int  # windows localized
    timings_ms: dict[str, float]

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
        return np.linspace(-0.5, length - 0.5 - side, n) if length > side else np.array([(length - side) / 2 - 0.5])

    return [np.array([x, y, x + side, y + side]) for y in starts(h) for x in starts(w)]


def plausible_box(box: np.ndarray, T: np.ndarray, corners: np.ndarray, image_shape: tuple[int, ...], max_scale: float) -> bool:
    """In front of the camera, centred inside the image and not absurdly large."""
    h, w = image_shape[:2]
    depth = geometry.transform(T, corners)[:, 2]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    side = max(box[2] - box[0], box[3] - box[1])
    return bool(depth.min() > 0 and 0 <= cx < w and 0 <= cy < h and 4 <= side <= max_scale * max(w, h))


class Detector:
    """Finds the object's 2D box in a frame with the estimator's features and matcher; holds no per-frame state."""

    def __init__(self, bundle: Bundle, method: str = "avg-nn", config: DetectorConfig = DetectorConfig(), crop_size: int = 512):
        self.localizer = Localizer(bundle, method, LocalizeConfig(crop_size=crop_size, pnp=config.pnp))
        self.config = config
        self.corners = bundle.box.corners()

    def __call__(self, image: np.ndarray, K: np.ndarray) -> Detection:
        t0 = time.perf_counter()
        best: tuple[int, np.ndarray, np.ndarray] | None = None
        count = 0
        for scale in self.config.window_scales:
            for window in windows(image.shape, scale, self.config.overlap):
                result: LocalizationResult = self.localizer(image, K, window)
                count += 1
                if not result.success or result.num_inliers < self.config.min_inliers:
                    continue
                box = geometry.box_from_projection(K, result.T_cam_obj, self.corners)
                if not plausible_box(box, result.T_cam_obj, self.corners, image.shape, self.config.max_box_scale):
                    continue
                if best is None or result.num_inliers > best[0]:
                    best = (result.num_inliers, box, result.T_cam_obj)
                if best[0] >= self.config.confident_inliers:
                    break
            if best is not None and best[0] >= self.config.confident_inliers:
                break
        timings = {"total": (time.perf_counter() - t0) * 1000}
        if best is None:
            return Detection(None, None, 0, count, timings)
        return Detection(best[1], best[2], best[0], count, timings)


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def localize_without_box(detector: Detector, localizer: Localizer, image: np.ndarray, K: np.ndarray) -> tuple[Detection, LocalizationResult | None]:
    """Box-free estimation of one frame: the detector's box, then the estimator in it."""
    detection = detector(image, K)
    return detection, localizer(image, K, geometry.square_box(detection.box)) if detection.success else None
