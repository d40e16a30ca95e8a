"""Online localization of one query image against a bundle: crop -> features -> 2D-3D matches -> PnP."""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.timings import StageTimings
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.localization.guided import GuidedConfig, guided_resolve
from onepose.localization.matchers import Correspondences, EscalatingMatcher, Matcher2D3D, load_matcher
from onepose.localization.pnp import PnPConfig, solve_pnp
from onepose.localization.upright import MAX_MAP_ROLL_SPREAD_DEG, map_up_roll, upright_turns
from onepose.localization.views import BundleViews


@dataclass(frozen=True)
class LocalizeConfig:
    crop_size: int = 512
    # the inlier threshold is pnp.threshold_px crop pixels (keypoint noise) plus image_threshold_px image
    # pixels (pose and blur noise, which the crop's upsampling magnifies): the mapping's epipolar model
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(threshold_px=4.0))
    image_threshold_px: float = 1.5
    # at most this many crop pixels (3 % of a 512 px crop): looser, chance agreement of wrong matches passes
    # for a pose in a tiny box blown up to the crop
    max_threshold_px: float = 16.0
    min_matches: int = 6
    # Test-time rotation search: quarter turns of the crop to try,
    # keeping the one whose pose has the most inliers.
    # XFeat descriptors are not rotation invariant; (0, 1, 2, 3) covers objects turned in the image at 4x the
    # feature and matching cost.
    rotations: tuple[int, ...] = (0,)
    # match against the bundle's augmented view (turned, smaller) that the query resembles most, when the
    # bundle has views; False matches the scan's own descriptors only (the ablation)
    use_views: bool = True
    # when a turned view wins on fewer confident matches than this, the scan's own descriptors are tried
    # too and the pose with more inliers is kept: weak evidence (an occluded or tiny object) picks a wrong
    # view often enough to cost more than the second PnP
    weak_view_evidence: int = 8
    # RANSAC trials of that second PnP: it only has to show whether the scan explains more matches
    hedge_iterations: int = 300
    # when the view vote picks a view turned by whole quarter turns, the crop turned back by them is described
    # again and matched against the scan's own descriptors, keeping the pose with more inliers: keypoints
    # detected on the turned-back crop fall where the scan's were, which the turned view's descriptors (taken
    # at the scan's keypoints) cannot give. On LM-O turned 90 / 180 deg: 5cm5deg 0.217 -> 0.236, 0.221 ->
    # 0.250 (Avg + NN), at one more extraction on those frames only (bench/results/view_change)
    turn_back_views: bool = True
    # guided re-matching once a pose is found (onepose.localization.guided); None: the first pose stands
    guided: GuidedConfig | None = None
    # frames with gravity: turn the crop by the quarter turns that put the world's up where the scan's was
    # (onepose.localization.upright) instead of `rotations`, when the map has such an up
    gravity_upright: bool = True


def crop_pnp(config: LocalizeConfig, upsampling: float) -> PnPConfig:
    """The PnP of a crop `upsampling` times the image's resolution."""
    threshold = config.pnp.threshold_px + config.image_threshold_px * upsampling
    return replace(config.pnp, threshold_px=min(threshold, config.max_threshold_px))


def unrotate_keypoints(keypoints: np.ndarray, turns: int, size: int) -> np.ndarray:
    """Keypoints of np.rot90(crop, turns) (counter-clockwise quarter turns of a size x size crop)
    in crop pixels."""
    for _ in range(turns % 4):
        keypoints = np.stack([size - 1 - keypoints[:, 1], keypoints[:, 0]], 1)
    return keypoints


class LocalizeStatus(StrEnum):
    """Outcome of one localization; the values are the services' PoseResult.detail."""

    OK = "ok"
    TOO_FEW_MATCHES = "too_few_matches"
    PNP_FAILED = "pnp_failed"
    NOT_DETECTED = "not_detected"  # no box given and the detector found none: the estimator did not run


@dataclass
class LocalizationResult:
    T_cam_obj: np.ndarray | None  # object-to-camera of the full image; None on failure
    status: LocalizeStatus
    num_keypoints: int
    num_matches: int
    num_inliers: int
    reprojection_error: float | None  # crop pixels
    crop_box: np.ndarray  # [x0, y0, x1, y1] in the original image
    timings_ms: StageTimings
    correspondences: Correspondences | None = None
    keypoints_image: np.ndarray | None = (
        None  # (M, 2) matched keypoints in original-image pixels, as correspondences
    )
    inliers: np.ndarray | None = None  # (M,) bool PnP inlier mask over correspondences
    view: int = 0  # the bundle view matched against: 0 the scan itself, v > 0 bundle.views[v - 1]

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


def full_frame_box(image_shape: tuple[int, ...]) -> np.ndarray:
    h, w = image_shape[:2]
    return geometry.square_box(np.array([-0.5, -0.5, w - 0.5, h - 0.5]))


class Localizer:
    """Localizes images against one bundle with one matcher; holds no per-image state."""

    def __init__(self, bundle: Bundle, method: str = "avg-nn", config: LocalizeConfig = LocalizeConfig()):
        if not config.rotations:
            raise ValueError("LocalizeConfig.rotations needs at least one quarter-turn count, e.g. (0,)")
        self.bundle = bundle
        self.method = method
        self.config = config
        self.extractor = load_extractor(FeatureConfig(**bundle.feature_settings))
        self.extractor.prepare(config.crop_size, config.crop_size)  # e.g. the ONNX export, once per process
        self.matcher = load_matcher(method, bundle.feature_name)
        self.views = BundleViews(bundle) if config.use_views and len(bundle.views) else None
        roll, spread = map_up_roll(bundle)
        self.map_up_roll: float | None = roll if spread <= MAX_MAP_ROLL_SPREAD_DEG else None

    def __call__(
        self,
        image: np.ndarray,
        K: np.ndarray,
        box2d: np.ndarray | None = None,
        gravity: np.ndarray | None = None,
    ) -> LocalizationResult:
        """box2d: [x0, y0, x1, y1] of the object in `image`; None localizes in the full frame.
        gravity: the unit down direction in the camera frame, when the device knows it."""
        t0 = time.perf_counter()
        size = self.config.crop_size
        box = full_frame_box(image.shape) if box2d is None else geometry.square_box(np.asarray(box2d, float))
        crop, K_crop, A = geometry.crop(image, K, box, (size, size))
        timings = StageTimings(crop=(time.perf_counter() - t0) * 1000, features=0.0, matching=0.0, pnp=0.0)
        best: tuple | None = None
        crop_config = crop_pnp(self.config, A[0, 0])
        rotations = self.config.rotations
        if gravity is not None and self.config.gravity_upright and self.map_up_roll is not None:
            rotations = (upright_turns(K, box, gravity, self.map_up_roll),)
        best_turns = 0
        for turns in rotations:
            features = self.describe(crop, turns, timings)
            for n, view in enumerate(self.candidate_views(features, timings)):
                pnp = (
                    crop_config
                    if n == 0
                    else replace(crop_config, max_iterations=self.config.hedge_iterations)
                )
                candidate = self.solve(features, view, K_crop, pnp, timings)
                if best is None or candidate[0] > best[0]:
                    best, best_turns = candidate, turns
        assert best is not None  # rotations is non-empty (checked in __init__)
        turns_back = self.turns_back(best[-1])
        if turns_back:
            features = self.describe(crop, best_turns + turns_back, timings)
            candidate = self.solve(features, 0, K_crop, crop_config, timings)
            if candidate[0] > best[0]:
                best = candidate
        _, features, corr, status, T, inliers, error, view = best
        if T is not None and self.config.guided is not None:
            tick = time.perf_counter()
            guided = guided_resolve(
                features.keypoints,
                features.descriptors,
                self.bundle.points3d,
                self.view_bundle(view).point_descriptors,
                K_crop,
                T,
                (size, size),
                self.config.guided,
                int(inliers.sum()),
            )
            if guided is not None:
                corr, pnp = guided
                T, inliers, error = pnp.T_cam_obj, pnp.inliers, pnp.reprojection_error
            timings.pnp += (time.perf_counter() - tick) * 1000
        # crop pixels -> image pixels (the crop is an axis-aligned scale + shift), e.g. for optical flow
        keypoints_image = (features.keypoints[corr.keypoint_ids] - A[:2, 2]) / np.diag(A)[:2]
        timings.total = (time.perf_counter() - t0) * 1000
        return LocalizationResult(
            T,
            status,
            len(features),
            len(corr),
            int(inliers.sum()),
            error,
            box,
            timings,
            corr,
            keypoints_image,
            inliers,
            view,
        )

    def solve(
        self, features: Features, view: int, K_crop: np.ndarray, pnp: PnPConfig, timings: StageTimings
    ) -> tuple:
        """(rank, features, corr, status, T, inliers, error, view) of the features matched against one view.
        The rank prefers the pose that explains the most matches: the match count alone favours wrong turns
        for matchers that always return many (mostly wrong) mutual neighbours (Avg + NN). An escalating
        matcher solves again with its extra matches pooled in when the first pose is weak, and that pose is
        kept."""
        solved = self.solve_with(self.matcher, features, view, K_crop, pnp, timings)
        escalating = self.matcher
        if isinstance(escalating, EscalatingMatcher) and solved[0][1] < escalating.below_inliers:
            pooled = functools.partial(escalating.escalated, first=solved[2])
            solved = self.solve_with(pooled, features, view, K_crop, pnp, timings)
        return solved

    def solve_with(
        self,
        matcher: Matcher2D3D,
        features: Features,
        view: int,
        K_crop: np.ndarray,
        pnp: PnPConfig,
        timings: StageTimings,
    ) -> tuple:
        tick = time.perf_counter()
        corr = matcher(features, self.view_bundle(view))
        timings.matching += (time.perf_counter() - tick) * 1000
        tick = time.perf_counter()
        status, T, inliers, error = LocalizeStatus.TOO_FEW_MATCHES, None, np.zeros(len(corr), bool), None
        if len(corr) >= self.config.min_matches:
            size = self.config.crop_size
            result = solve_pnp(
                features.keypoints[corr.keypoint_ids],
                self.bundle.points3d[corr.point_ids],
                K_crop,
                (size, size),
                pnp,
                corr.scores,
            )
            T, inliers, error = result.T_cam_obj, result.inliers, result.reprojection_error
            status = LocalizeStatus.OK if T is not None else LocalizeStatus.PNP_FAILED
        timings.pnp += (time.perf_counter() - tick) * 1000
        rank = (T is not None, int(inliers.sum()), len(corr))
        return rank, features, corr, status, T, inliers, error, view

    def turns_back(self, view: int) -> int:
        """Quarter turns (np.rot90's) that bring features resembling `view` to the scan's orientation, when
        that view is turned by whole quarter turns and turning back is on; else 0."""
        if not self.config.turn_back_views or view == 0:
            return 0
        roll = self.bundle.views[view - 1]["roll_deg"] % 360
        return 0 if roll % 90 else int(-roll // 90) % 4

    def describe(self, crop: np.ndarray, turns: int, timings: StageTimings) -> Features:
        """Features of the crop turned by `turns` quarter turns, keypoints in unturned crop pixels."""
        t0 = time.perf_counter()
        features = self.extractor(np.ascontiguousarray(np.rot90(crop, turns)) if turns % 4 else crop)
        if turns % 4:
            features = replace(
                features,
                keypoints=unrotate_keypoints(features.keypoints, turns, crop.shape[0]).astype(np.float32),
            )
        timings.features += (time.perf_counter() - t0) * 1000
        return features

    def view_bundle(self, view: int) -> Bundle:
        """The bundle as seen in `view` (0: the scan itself)."""
        return self.views.view(view) if self.views is not None else self.bundle

    def candidate_views(self, features: Features, timings: StageTimings) -> list[int]:
        """The bundle views to match against: the one the query resembles most, and the scan itself too
        when that resemblance rests on little evidence (0: the scan itself)."""
        if self.views is None:
            return [0]
        t0 = time.perf_counter()
        view, evidence = self.views.select(features)
        timings.matching += (time.perf_counter() - t0) * 1000
        return [view, 0] if view and evidence < self.config.weak_view_evidence else [view]
