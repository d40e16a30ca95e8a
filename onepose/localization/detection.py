"""2D object detection with nothing but the bundle: 2D-3D matching + coarse PnP in windows of the frame.

No per-object training. Windows of one scale tile the frame (the whole frame first, then overlapping finer
windows: a small object vanishes when the whole frame is resized to one crop, and its inliers drown among
the whole frame's wrong matches). Each window is matched at (at least) the estimator's crop scale: the
frame is described at a few `resolutions`, and a scale's windows use the smallest that gives them the
crop's scale. Finer windows would need a description of the whole frame at 4x the crop scale (1.2-1.7 s
on 2 CPU cores); instead they are ranked by their coarse poses on the largest description, and only the
best are cropped and described on their own. At the other scales, the windows with the most keypoints
that resemble some 3D point are matched to the bundle (mutual nearest neighbours of the points' mean
descriptors) and go through PnP. The pose with the most inliers is the scale's candidate.
Scanning stops at the first scale whose candidate is confident, or that the caller accepts (`accept`: e.g.
the estimator found a pose in the candidate's box), and the box is the pose's projected 3D box.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.timings import StageTimings
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.features.matching import mutual_nn, nearest_neighbours
from onepose.localization.localizer import LocalizationResult, full_frame_box
from onepose.localization.pnp import PnPConfig, solve_pnp


@dataclass(frozen=True)
class DetectorConfig:
    # window side / the image's longer side, coarse to fine. On LM-O (objects 30-140 px in 640 x 480 frames)
    # adding 0.25 raised detection success on 4 objects from 0.46 / 0.08 / 0 / 0 to 0.85 / 0.42 / 0.25 / 0.23
    window_scales: tuple[float, ...] = (1.0, 0.5, 0.25)
    overlap: float = 0.5  # of neighbouring windows at one scale
    # the longer sides the frame is described at, pixels. A scale's windows are matched on the smallest
    # description at least at their crop scale (crop_size / scale); scales finer than the largest are ranked
    # on it and the best windows cropped and described one by one (`max_window_crops`). On 640 x 480 LM-O
    # frames: describing every scale at its crop scale (2048) cost 1.2 s a frame on 2 CPU cores; ranking the
    # 1/4 windows on 1536 gave 0.204 5cm5deg against 2048's 0.208 at 0.8x the time, on 1280 or 1024 it lost a
    # fifth to a half of the detections (scratch runs, 96 LM-O frames). Matching the 1/2 windows on the 1536
    # description too (512 and 1536 only) took LM-O box-free from 1,180 to 860 ms p50 but 5cm5deg from 0.250
    # to 0.234, and the synthetic videos (their objects found at 1/2) from 181 to 313 ms
    # (bench/results/detection/shared_1536)
    resolutions: tuple[int, ...] = (512, 1024, 1536)
    keypoints_per_crop: int | None = (
        None  # per crop_size^2 of resized frame; None: the bundle's extraction budget
    )
    # per scale that is not cropped, the windows that go through matching and PnP: those with the most
    # keypoints whose nearest 3D point is more similar than the frame's `resemblance_quantile` of such
    # similarities; None: all. (The windows of a cropped scale all go through PnP on the shared description:
    # of the signals measured, their inliers rank the window that holds a small object highest.)
    max_windows: int | None = 6
    max_window_crops: int = 4
    resemblance_quantile: float = 0.75
    min_inliers: int = 12  # a coarse pose with fewer inliers is no detection
    confident_inliers: int = 40  # stop at the first scale that reaches this many
    max_box_scale: float = 1.5  # reject boxes larger than this times the image's longer side
    # windows without the object give few inliers among many matches: a RANSAC that gives up sooner (on
    # LM-O 200 trials against 1000: 5cm5deg 0.256 / 0.250, boxes found 0.453 / 0.473, at 0.88x the time;
    # bench/results/detection); the threshold is in resized-frame pixels, i.e. crop pixels
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(max_iterations=200))


@dataclass
class Detection:
    box: np.ndarray | None  # [x0, y0, x1, y1] tight box of the projected 3D box; None when not found
    T_cam_obj: np.ndarray | None  # the coarse pose behind it
    num_inliers: int
    windows: int  # windows with enough matches for PnP
    timings_ms: StageTimings  # the detector's own work, without the time spent in `accept`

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


def resized(image_shape: tuple[int, ...], resolution: int) -> tuple[int, int]:
    """(width, height) of the image resized to `resolution` pixels on its longer side."""
    h, w = image_shape[:2]
    s = resolution / max(h, w)
    return max(1, round(w * s)), max(1, round(h * s))


def plausible_box(
    box: np.ndarray, T: np.ndarray, corners: np.ndarray, image_shape: tuple[int, ...], max_scale: float
) -> bool:
    """In front of the camera, centred inside the image and not absurdly large."""
    h, w = image_shape[:2]
    depth = geometry.transform(T, corners)[:, 2]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    side = max(box[2] - box[0], box[3] - box[1])
    return bool(depth.min() > 0 and 0 <= cx < w and 0 <= cy < h and 4 <= side <= max_scale * max(w, h))


@dataclass
class DescribedFrame:
    """The frame resized to one resolution, described, and compared with every 3D point once."""

    features: Features
    descriptors: torch.Tensor  # of the features
    point_descriptors: torch.Tensor  # of the 3D points
    keypoints: np.ndarray  # of the features, in image pixels
    K: np.ndarray  # of the resized frame
    size: tuple[int, int]
    nearest: np.ndarray  # (keypoints,) index of the most similar point
    resembles: np.ndarray  # (keypoints,) bool: that similarity is in the frame's top quantile


def mutual_matches(frame: DescribedFrame, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours between the keypoints `inside` a window and the 3D points: (keypoint
    indices into the frame, point indices, their similarities). A keypoint's nearest point does not depend
    on the window; whether the point's nearest keypoint is this one does."""
    nearest = frame.nearest[inside]
    columns, column_of = np.unique(nearest, return_inverse=True)
    # the window's similarities to the points its keypoints chose, computed again: a small matmul is
    # several times faster than gathering them from the frame's (keypoints, points) matrix
    similarity = (frame.descriptors[inside] @ frame.point_descriptors[columns].T).numpy()
    best = similarity[np.arange(len(inside)), column_of]
    keep = best >= similarity.max(0)[column_of]
    # exact ties let two keypoints share a point's maximum: keep the first
    _, first = np.unique(nearest[keep], return_index=True)
    kept = np.flatnonzero(keep)[first]
    return inside[kept], nearest[kept], best[kept]


class Detector:
    """Finds the object's 2D box in a frame with the estimator's features and mutual nearest neighbours of
    the points' mean descriptors (a coarse pose needs no more: the estimator refines it with its own
    matcher, and a learned matcher per window would cost a network run per window); holds no per-frame
    state."""

    def __init__(self, bundle: Bundle, config: DetectorConfig = DetectorConfig(), crop_size: int = 512):
        self.bundle = bundle
        self.config = config
        self.corners = bundle.box.corners()
        self.crop_size = crop_size
        described = sorted(config.resolutions)
        needed = {scale: round(crop_size / scale) for scale in config.window_scales}
        self.resolutions = {
            scale: next((r for r in described if r >= n), described[-1]) for scale, n in needed.items()
        }
        # scales whose windows are described one by one at the crop scale (ranked on the shared description)
        self.cropped = {s for s, n in needed.items() if n > described[-1]}
        # scales that share a description, coarse to fine: what one lost frame of a stream scans (the tracker)
        self.levels: list[tuple[float, ...]] = []
        for scale in config.window_scales:
            if self.levels and self.resolutions[self.levels[-1][0]] == self.resolutions[scale]:
                self.levels[-1] += (scale,)
            else:
                self.levels.append((scale,))
        features = FeatureConfig(**bundle.feature_settings)
        per_crop = config.keypoints_per_crop or features.max_keypoints
        # the budget grows with the area so that every window keeps the estimator's keypoint density
        self.extractors = {
            r: load_extractor(replace(features, max_keypoints=round(per_crop * (r / crop_size) ** 2)))
            for r in {*self.resolutions.values(), crop_size}
        }
        self.point_descriptors = torch.from_numpy(np.ascontiguousarray(bundle.point_descriptors, np.float32))

    def prepare(self, height: int, width: int) -> None:
        """Do now what the first frame of this size would otherwise wait for (the extractors' runtimes)."""
        for resolution in set(self.resolutions.values()):
            w, h = resized((height, width), resolution)
            self.extractors[resolution].prepare(h, w)
        if self.cropped:
            self.extractors[self.crop_size].prepare(self.crop_size, self.crop_size)

    def describe(self, image: np.ndarray, K: np.ndarray, resolution: int) -> DescribedFrame:
        """The frame resized to `resolution` (longer side), its features, their similarity to the points."""
        h, w = image.shape[:2]
        size = resized((h, w), resolution)
        frame, K_frame, A = geometry.crop(image, K, np.array([-0.5, -0.5, w - 0.5, h - 0.5]), size)
        features = self.extractors[resolution](frame)
        descriptors = torch.from_numpy(np.ascontiguousarray(features.descriptors, np.float32))
        if len(features) == 0 or len(self.point_descriptors) == 0:
            nearest, best = np.zeros(len(features), np.int64), np.zeros(len(features), np.float32)
        else:
            nn = nearest_neighbours(descriptors, self.point_descriptors)
            nearest, best = nn.index, nn.score
        resembles = (
            best >= np.quantile(best, self.config.resemblance_quantile) if len(best) else best.astype(bool)
        )
        keypoints = (features.keypoints - A[:2, 2]) / np.diag(A)[:2]
        return DescribedFrame(
            features,
            descriptors,
            self.point_descriptors,
            keypoints,
            K_frame,
            size,
            nearest,
            resembles,
        )

    def __call__(
        self,
        image: np.ndarray,
        K: np.ndarray,
        accept: Callable[[Detection], bool] | None = None,
        scales: tuple[float, ...] | None = None,
    ) -> Detection:
        """The best detection over `scales` (default: all), coarse to fine. accept: called with each scale's
        candidate; True ends the scan with it (e.g. the estimator found a pose in its box)."""
        t0 = time.perf_counter()
        described: dict[int, DescribedFrame] = {}
        features_ms = matching_ms = outside_ms = 0.0
        best: Detection | None = None
        tried = 0
        for scale in scales or self.config.window_scales:
            resolution = self.resolutions[scale]
            if resolution not in described:
                tf = time.perf_counter()
                described[resolution] = self.describe(image, K, resolution)
                features_ms += (time.perf_counter() - tf) * 1000
            frame = described[resolution]
            tm = time.perf_counter()
            ranked = self.ranked_windows(frame, image.shape, scale)
            matching_ms += (time.perf_counter() - tm) * 1000
            candidate: Detection | None = None
            # windows finer than the shared description: the coarse poses of every window on it rank them
            # (PnP inliers: of the signals measured, the one whose top windows most often hold a small object)
            # and the best are described on their own at the crop scale
            coarse_inliers: list[tuple[int, np.ndarray]] = []
            for window, inside in ranked[: None if scale in self.cropped else self.config.max_windows]:
                tm = time.perf_counter()
                keypoint_ids, point_ids, scores = mutual_matches(frame, inside)
                matching_ms += (time.perf_counter() - tm) * 1000
                uv, xyz = frame.features.keypoints[keypoint_ids], self.bundle.points3d[point_ids]
                tried += len(uv) >= self.config.min_inliers
                found = self.window_pose(uv, xyz, scores, frame.K, frame.size, K, image.shape)
                coarse_inliers.append((0 if found is None else found.num_inliers, window))
                if found is not None and (candidate is None or found.num_inliers > candidate.num_inliers):
                    candidate = found
            if scale in self.cropped:
                coarse_inliers.sort(key=lambda c: -c[0])
                for _, window in coarse_inliers[: self.config.max_window_crops]:
                    tm = time.perf_counter()
                    uv, xyz, scores, K_crop, size, described_ms = self.match_window_crop(image, K, window)
                    features_ms += described_ms
                    matching_ms += (time.perf_counter() - tm) * 1000 - described_ms
                    found = self.window_pose(uv, xyz, scores, K_crop, size, K, image.shape)
                    if found is not None and (candidate is None or found.num_inliers > candidate.num_inliers):
                        candidate = found
            if candidate is None:
                continue
            if best is None or candidate.num_inliers > best.num_inliers:
                best = candidate
            if candidate.num_inliers >= self.config.confident_inliers and accept is None:
                break
            if accept is not None:
                ta = time.perf_counter()
                accepted = accept(candidate)
                outside_ms += (time.perf_counter() - ta) * 1000
                if accepted:
                    best = candidate
                    break
        total = (time.perf_counter() - t0) * 1000 - outside_ms
        timings = StageTimings(
            features=features_ms, matching=matching_ms, pnp=total - features_ms - matching_ms, total=total
        )
        if best is None:
            return Detection(None, None, 0, tried, timings)
        return replace(best, windows=tried, timings_ms=timings)

    def window_pose(
        self,
        uv: np.ndarray,
        xyz: np.ndarray,
        scores: np.ndarray,
        K_pnp: np.ndarray,
        size: tuple[int, int],
        K: np.ndarray,
        image_shape: tuple[int, ...],
    ) -> Detection | None:
        """The coarse pose of one window's matches (uv in the pixels of the image that K_pnp describes) and
        its box in the frame (scores: the matches' similarities, the order PnP samples them in); None when
        too weak or implausible."""
        if len(uv) < self.config.min_inliers:
            return None
        result = solve_pnp(uv, xyz, K_pnp, size, self.config.pnp, scores)
        if result.T_cam_obj is None or result.num_inliers < self.config.min_inliers:
            return None
        box = geometry.box_from_projection(K, result.T_cam_obj, self.corners)
        if not plausible_box(box, result.T_cam_obj, self.corners, image_shape, self.config.max_box_scale):
            return None
        return Detection(box, result.T_cam_obj, result.num_inliers, 0, StageTimings())

    def ranked_windows(
        self, frame: DescribedFrame, image_shape: tuple[int, ...], scale: float
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """(window, the keypoints inside it) at this scale, the most promising first: windows with the most
        keypoints that resemble some 3D point (the object's)."""
        candidates = []
        # per coordinate: a reduction over (N, 2) booleans costs 20x more (15k keypoints, ~1 ms a window)
        x, y = frame.keypoints[:, 0], frame.keypoints[:, 1]
        for window in windows(image_shape, scale, self.config.overlap):
            inside = np.flatnonzero((x >= window[0]) & (x <= window[2]) & (y >= window[1]) & (y <= window[3]))
            if len(inside) >= self.config.min_inliers:
                candidates.append((int(frame.resembles[inside].sum()), window, inside))
        candidates.sort(key=lambda c: -c[0])
        return [(window, inside) for _, window, inside in candidates]

    def match_window_crop(
        self, image: np.ndarray, K: np.ndarray, window: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int], float]:
        """One window cropped and described at the crop scale, matched to the points: (keypoints in crop
        pixels, their 3D points, the matches' similarities, K of the crop, its size, ms spent describing)."""
        t0 = time.perf_counter()
        size = (self.crop_size, self.crop_size)
        crop, K_crop, _ = geometry.crop(image, K, window, size)
        features = self.extractors[self.crop_size](crop)
        described_ms = (time.perf_counter() - t0) * 1000
        matches, scores = mutual_nn(features.descriptors, self.point_descriptors)
        return (
            features.keypoints[matches[:, 0]],
            self.bundle.points3d[matches[:, 1]],
            scores,
            K_crop,
            size,
            described_ms,
        )


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def localize_without_box(
    detector: Detector,
    estimate: Callable[[np.ndarray], LocalizationResult],
    image: np.ndarray,
    K: np.ndarray,
    accept_inliers: int = 30,  # TrackerConfig.detection_accept_inliers
    scales: tuple[float, ...] | None = None,
) -> tuple[Detection, LocalizationResult | None]:
    """Box-free estimation of one frame: each scale's detection, coarse to fine, goes to the estimator
    (`estimate(box)`) until one estimate has `accept_inliers` inliers; the best estimate and its detection.
    An estimate in the coarse box usually has many more inliers than the coarse pose itself, so most frames
    of an object that fills a good part of the frame stop at the first scale."""
    estimates: list[tuple[Detection, LocalizationResult]] = []

    def accept(candidate: Detection) -> bool:
        result = estimate(geometry.square_box(candidate.box))
        estimates.append((candidate, result))
        return result.success and result.num_inliers >= accept_inliers

    detection = detector(image, K, accept, scales)
    if not estimates:
        return detection, None
    candidate, result = max(estimates, key=lambda e: (e[1].success, e[1].num_inliers))
    return replace(candidate, windows=detection.windows, timings_ms=detection.timings_ms), result
