"""Online localization of one query image against a bundle: crop -> features -> 2D-3D matches -> PnP."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry
from .bundle import Bundle
from .features import FeatureConfig, load_extractor
from .matchers import Correspondences, load_matcher
from .pnp import PnPConfig, solve_pnp


@dataclass(frozen=True)
class LocalizeConfig:
    crop_size: int = 512
    pnp: PnPConfig = field(default_factory=PnPConfig)
    min_matches: int = 6


@dataclass
class LocalizationResult:
    T_cam_obj: np.ndarray | None  # object-to-camera of the full image; None on failure
    status: str  # ok | too_few_matches | pnp_failed
    num_keypoints: int
    num_matches: int
    num_inliers: int
    reprojection_error: float | None  # crop pixels
    crop_box: np.ndarray  # [x0, y0, x1, y1] in the original image
    timings_ms: dict[str, float]
    correspondences: Correspondences | None = None

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


def full_frame_box(image_shape: tuple[int, ...]) -> np.ndarray:
    h, w = image_shape[:2]
    return geometry.square_box(np.array([-0.5, -0.5, w - 0.5, h - 0.5]))


class Localizer:
    """Localizes images against one bundle with one matcher; holds no per-image state."""

    def __init__(self, bundle: Bundle, method: str = "avg-nn", config: LocalizeConfig = LocalizeConfig()):
        self.bundle = bundle
        self.method = method
        self.config = config
        self.extractor = load_extractor(FeatureConfig(**bundle.meta["features"]))
        self.matcher = load_matcher(method, bundle.feature_name)

    def __call__(self, image: np.ndarray, K: np.ndarray, box2d: np.ndarray | None = None) -> LocalizationResult:
        """box2d: [x0, y0, x1, y1] of the object in `image`; None localizes in the full frame."""
        timings: dict[str, float] = {}
        t0 = tick = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            timings[name] = (now - tick) * 1000
            tick = now

        size = self.config.crop_size
        box = full_frame_box(image.shape) if box2d is None else geometry.square_box(np.asarray(box2d, float))
        crop, K_crop, _ = geometry.crop(image, K, box, (size, size))
        lap("crop")
        features = self.extractor(crop)
        lap("features")
        corr = self.matcher(features, self.bundle)
        lap("matching")
        status, T, inliers, error = "too_few_matches", None, 0, None
        if len(corr) >= self.config.min_matches:
            result = solve_pnp(features.keypoints[corr.keypoint_ids], self.bundle.points3d[corr.point_ids], K_crop, (size, size), self.config.pnp)
            T, inliers, error = result.T_cam_obj, result.num_inliers, result.reprojection_error
            status = "ok" if T is not None else "pnp_failed"
        lap("pnp")
        timings["total"] = (time.perf_counter() - t0) * 1000
        return LocalizationResult(T, status, len(features), len(corr), inliers, error, box, timings, corr)
