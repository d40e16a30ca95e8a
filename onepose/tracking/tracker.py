"""Pose tracking of one object in one stream: estimator keyframes, optical flow in between,
online map, window BA, arbitration by evidence.

Per frame: the previous frame's points (keyframe inliers with their bundle 3D points, plus points of
the online map) are followed by pyramidal Lucas-Kanade (forward-backward checked) and the pose comes
from PnP against their 3D points; this costs a few milliseconds instead of the estimator's hundred.
Points whose motion since the keyframe is the background's (a similarity fitted to corners outside the
object's box) while the object moved are dropped: with a still camera and a moving object, points stuck
on the background would otherwise hold the pose still while the object turns.

Every few frames the estimator runs in the tracked pose's box (in the background when the tracker is given a
`submit`: the frames go on by flow meanwhile, and the estimate is carried by optical flow to the frame where
it is ready and checked there). When its pose agrees with the tracked one, its
inliers, the tracked points that still fit and points triangulated between the last two keyframes inside the
object's 3D box go into a sliding-window bundle adjustment (pycolmap; bundle points fixed, so the object frame
cannot drift); online points that stop fitting leave. When they disagree, both poses are scored on the
estimator's 2D-3D matches (each refined on the matches near it, then: inliers, and the cells of the crop that
hold one) and the better supported one stays; a second estimate that agrees with the first rejected one wins
unless the tracked pose is clearly better supported. A tracked pose that the bundle's matches no longer
support (the health check) is dropped at once. Sanity checks on every tracked frame (inliers, reprojection
error, pose jump) and dropped tracks send the tracker back to the estimator: in the client's box when sent,
else in the box of the constant-velocity prediction (for a few frames after the last pose), then in the box of
the bundle-only detector. The same prediction seeds the optical flow. Given a `search`, the searches of a
stream that lost its track run in the background: its frames are answered at once (lost) meanwhile, and once
an estimate is found the new track is followed by flow from the frame it was made on through the frames
received since, to the frame where it is ready.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, wait
from dataclasses import dataclass, field, replace
from enum import StrEnum

import cv2
import numpy as np
import pycolmap

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.geometry import object_crop_box
from onepose.core.timings import StageTimings
from onepose.localization.detection import Detection, Detector, DetectorConfig, localize_without_box
from onepose.localization.localizer import LocalizationResult, LocalizeConfig, Localizer
from onepose.localization.matchers.base import Correspondences
from onepose.localization.pnp import PnPConfig, solve_pnp


class TrackState(StrEnum):
    """Where a frame's pose came from."""

    TRACKED = "tracked"  # optical flow from the previous frame + PnP
    ESTIMATED = "estimated"  # the estimator ran: first frame, keyframe or re-initialisation
    LOST = "lost"  # no pose


@dataclass(frozen=True)
class TrackerConfig:
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    keyframe_interval: int = 10  # tracked frames between estimator keyframes
    refresh_below_inliers: int = 30  # ... or fewer when the flow's PnP keeps fewer inliers than this
    min_keyframe_gap: int = 2  # tracked frames between two estimator runs at least
    # a background keyframe estimate counts when at least this share of its matches follow by flow to the
    # frame where it is ready (else it is stale: the track moved too far meanwhile, and a new one is asked)
    min_carried_share: float = 0.5
    # frames answered lost after the one a background search looks at (the newest when it starts), at most:
    # the next one waits for it. The track it finds is followed by flow through them (one step per frame)
    # to the frame where it is ready
    max_search_frames: int = 15
    # searches run in the background only in a stream whose frames the flow can follow: its last track held
    # this many frames by flow (and no track found since failed to follow); else the frames are too far
    # apart (a few frames per second, views that jump) for a search's track to be followed to a later frame
    min_followed_frames: int = 5
    min_keyframe_inliers: int = 15  # estimator poses with fewer inliers start or refresh no track
    # an estimate this close to the tracked pose is a keyframe of the track; a farther one is arbitrated
    keyframe_agree_deg: float = 10.0
    keyframe_agree_diameters: float = 0.3  # likewise for translation, in object diameters
    # arbitration and health: poses scored on the estimator's matches (threshold: the estimator's own)
    support_grid: int = 8  # cells per side of the estimator's crop box
    switch_margin: float = 1.25  # a disagreeing estimate wins with this much more support (inliers, cells)
    min_support_inliers: int = 10  # a tracked pose with fewer supporting matches is dropped (health check)
    retry_after_frames: int = 3  # after an estimate lost (or failed), the next estimate comes this soon
    confirm_deg_per_frame: float = 3.0  # two estimates this many frames apart agree within this much more
    # optical flow
    lk_window: int = 15  # 21 costs 1-2 ms more per tracked frame for no accuracy on the synthetic videos
    lk_levels: int = 3
    max_flow_error_px: float = 1.0  # forward-backward disagreement
    max_points: int = 300
    # background motion: corners outside the box, a similarity by RANSAC; points that follow it leave
    background_corners: int = 100
    min_background_points: int = 12
    background_agree_px: float = 1.5  # a point this close to the background's motion since the keyframe
    min_object_motion_px: float = 4.0  # ... leaves when the object moved this much against the background
    # tracked pose sanity checks
    pnp_threshold_px: float = 3.0  # full-image pixels
    pnp_min_iterations: int = 100  # RANSAC trials before its confidence may stop it (flow: few outliers)
    min_track_inliers: int = 12
    min_inlier_ratio: float = 0.5
    max_reprojection_px: float = 2.0
    max_jump_deg: float = 10.0  # per frame
    max_jump_diameters: float = 0.25  # per frame
    # constant-velocity motion model: initial optical flow, and the box to re-estimate in after a failed frame
    max_prediction_frames: int = 5  # frames without a pose after which only the detector re-initialises
    # a stream that stays lost after a full scan scans one of the detector's levels per frame (the whole
    # frame, then the finer windows on the next frame, ...), and after that round goes on round the levels
    # as a budget allows: each lost frame adds `lost_scan_ms` to it and the next level scans once it holds
    # what one level's scan costs on average (the levels' last scans: the detector and the estimates in its
    # boxes). A stream that does not see the object costs about that much per frame on average, whatever
    # the machine; every level comes round equally often, and the scans evenly spaced: waiting for what each
    # level's own scan cost left the cheap whole-frame level waiting behind the dear finest one (a large
    # object found 2.9 frames after its return instead of 2.1), and a budget shared out per level (the cheap
    # level most often) found small objects later, 1 in 6 not within 30 frames at 60 ms
    # (bench/results/detection/reacquisition_budget)
    spread_detection: bool = True
    lost_scan_ms: float = 60.0
    # the estimate in a detection's box that ends the detector's scan; weaker ones let finer scales try
    # (the best estimate wins): on LM-O, stopping at 15 inliers lost 5cm5deg 0.125 -> 0.104
    detection_accept_inliers: int = 30
    # online map and bundle adjustment
    new_corners: int = 150  # candidate corners per keyframe inside the projected 3D box
    min_parallax_deg: float = 2.0
    # between keyframes whose estimates both kept this many inliers; weaker estimates were 3-8 deg off at the
    # median on the synthetic videos (0.6-1 deg from 30 inliers up)
    min_triangulation_inliers: int = 30
    max_triangulation_px: float = 2.0
    ba_window: int = 10  # keyframes
    ba_loss_scale_px: float = 2.0  # Cauchy loss: outliers in the window barely pull
    max_ba_residual_px: float = 4.0  # online points farther from their newest observation leave the track


@dataclass
class TrackResult:
    T_cam_obj: np.ndarray | None
    state: TrackState
    box: np.ndarray | None  # tight box of the projected 3D box of the pose, else the last box tried
    num_inliers: int
    timings_ms: StageTimings
    detection: Detection | None = None  # when the detector ran on this frame
    num_map_points: int = 0  # online map points triangulated in this track
    keyframe: bool = False  # the estimator ran to check a running track (whatever it decided)
    searching: bool = False  # lost, while a search for the object runs in the background

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


@dataclass
class Keyframe:
    T_cam_obj: np.ndarray
    K: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    uv: list[np.ndarray]  # observations, full-image pixels
    point_ids: list[np.ndarray]  # ids into the tracker's map: < P bundle points, >= P online points

    @property
    def estimate_inliers(self) -> int:
        """The estimator's inliers: the first observations."""
        return len(self.point_ids[0])


@dataclass
class TrackedPoints:
    """Points followed frame to frame. point_ids -1: a candidate corner, not triangulated yet."""

    uv: np.ndarray  # (N, 2) float32, in the last frame
    point_ids: np.ndarray  # (N,) int64
    origin_uv: np.ndarray  # (N, 2) where a candidate was first seen, in the last keyframe

    @staticmethod
    def empty() -> TrackedPoints:
        return TrackedPoints(
            np.zeros((0, 2), np.float32), np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        )

    def select(self, keep: np.ndarray) -> TrackedPoints:
        return TrackedPoints(self.uv[keep], self.point_ids[keep], self.origin_uv[keep])

    def __len__(self) -> int:
        return len(self.uv)


@dataclass(frozen=True)
class PendingKeyframe:
    """A keyframe check running in the background: the estimate of an earlier frame of the track."""

    estimate: Future  # of a LocalizationResult
    gray: np.ndarray  # that frame
    T_tracked: np.ndarray  # its tracked pose


@dataclass(frozen=True)
class SearchPlan:
    """Where a frame without a track looks for the object (`Tracker._plan_search`)."""

    box: np.ndarray | None  # the estimator's first box: the client's, else the predicted pose's
    scan: bool  # then the detector's scan, unless the estimate in the box is strong
    level: int | None  # of the detector's levels, the one it scans (None: all)


class Search:
    """A search for a lost object in the background. It looks at the stream's newest frame when it starts (a
    search that waited for a worker looks at the present, not at the frame it was asked on); the frames
    received after that one are kept, for the flow to follow the track it finds to the present."""

    def __init__(self, image: np.ndarray, gray: np.ndarray, K: np.ndarray, gravity: np.ndarray | None):
        self.found: Future | None = None  # of the LocalizationResult found (None: nowhere)
        self.lock = threading.Lock()  # the stream's thread keeps frames while a worker takes one
        self.newest: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = (image, K.copy(), gravity)
        self.frames: list[tuple[np.ndarray, np.ndarray]] = [(gray, K.copy())]  # (gray, K): searched, later

    @property
    def started(self) -> bool:
        return self.newest is None  # taken

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(image, K, gravity) of the frame to search: the newest, when the search starts."""
        with self.lock:
            image, K, gravity = self.newest
            self.newest = None
            return image, K, gravity

    def keep(self, image: np.ndarray, gray: np.ndarray, K: np.ndarray, gravity: np.ndarray | None) -> int:
        """A frame received while the search waits or runs; how many came after the searched one now."""
        with self.lock:
            if not self.started:  # the search will look at this one
                self.newest, self.frames = (image, K.copy(), gravity), [(gray, K.copy())]
            else:
                self.frames.append((gray, K.copy()))
            return len(self.frames) - 1


@dataclass
class LostScans:
    """Where a lost stream stands in its detector scans (`TrackerConfig.spread_detection`)."""

    frames: int = 0  # lost frames that reached the detector since the last strong estimate
    levels_scanned: int = 0  # scans of one level so far: the next one scans level levels_scanned % levels
    budget_ms: float = 0.0  # what the frames after the first round have added and their scans not spent
    cost_ms: dict[int, float] = field(default_factory=dict)  # per level: what its last scan cost

    def copy(self) -> LostScans:
        return replace(self, cost_ms=dict(self.cost_ms))

    def scanned(self, level: int | None, ms: float) -> None:
        """A scan of `level` (None: every level at once, no cost of one level) took `ms`."""
        if level is not None:
            self.cost_ms[level] = ms


@dataclass(frozen=True)
class Support:
    """How well the estimator's 2D-3D matches of one frame support a pose."""

    T_cam_obj: np.ndarray  # the pose refined on the matches near it
    inliers: int  # matches within the threshold
    cells: int  # grid cells of the crop box that hold an inlier: how much of the object supports it


def pose_support(
    T_cam_obj: np.ndarray,
    points2d: np.ndarray,
    points3d: np.ndarray,
    K: np.ndarray,
    box: np.ndarray,
    threshold_px: float,
    grid: int,
) -> Support:
    """Refine the pose on the matches near it (Levenberg-Marquardt, so it stays in its basin: a wrong pose
    does not become the right one), then count its inliers and the cells of the box's grid they fall in."""
    T = T_cam_obj.copy()
    p2, p3 = np.asarray(points2d, np.float64), np.asarray(points3d, np.float64)

    def errors(T: np.ndarray) -> np.ndarray:
        uv, depth = geometry.project(K, T, p3)
        return np.where(depth > 0, np.linalg.norm(uv - p2, axis=1), np.inf)

    for scale in (3.0, 1.5):
        near = errors(T) < scale * threshold_px
        if near.sum() >= 6:
            rvec, tvec = cv2.solvePnPRefineLM(
                p3[near],
                p2[near],
                K,
                None,
                cv2.Rodrigues(T[:3, :3])[0],
                T[:3, 3].reshape(3, 1).copy(),  # (3, 1), or LM does not run
            )
            T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    inliers = errors(T) < threshold_px
    x0, y0, x1, y1 = box
    cell = (p2[inliers] - [x0, y0]) / np.maximum([(x1 - x0) / grid, (y1 - y0) / grid], 1e-9)
    cells = len(np.unique(np.clip(cell.astype(int), 0, grid - 1), axis=0)) if inliers.any() else 0
    return Support(T, int(inliers.sum()), cells)


@dataclass(frozen=True)
class FlowReference:
    """One frame's object points with their 3D points: where a later frame's flow check starts."""

    gray: np.ndarray
    uv: np.ndarray  # (N, 2) float32, pixels of that frame
    xyz: np.ndarray  # (N, 3) object frame
    T_cam_obj: np.ndarray  # that frame's pose


@dataclass(frozen=True)
class FlowCheck:
    """A pose checked by following a reference's points into a frame by optical flow."""

    T_cam_obj: np.ndarray | None  # PnP on the followed points; None: they did not support a pose
    inliers: int
    reference: FlowReference | None  # the frame's own inlier points: the next check's reference


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def consistent_flow(
    p0: np.ndarray,
    p1: np.ndarray,
    found: np.ndarray,
    back: np.ndarray,
    found_back: np.ndarray,
    image_shape: tuple[int, ...],
    max_error_px: float,
) -> np.ndarray:
    """(N,) bool: the points p0 -> p1 that the forward flow and the backward one (to `back`) both found, that
    came back within max_error_px of where they started, and that stay inside the image."""
    h, w = image_shape[:2]
    p0, p1, back = p0.reshape(-1, 2), p1.reshape(-1, 2), back.reshape(-1, 2)
    return (
        (found.ravel() == 1)
        & (found_back.ravel() == 1)
        & (np.linalg.norm(back - p0, axis=1) < max_error_px)
        & (p1[:, 0] >= 0)
        & (p1[:, 1] >= 0)
        & (p1[:, 0] <= w - 1)
        & (p1[:, 1] <= h - 1)
    )


def pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation degrees, translation metres) between two object-to-camera poses."""
    return geometry.rotation_angle_deg(T_a[:3, :3], T_b[:3, :3]), math.dist(T_a[:3, 3], T_b[:3, 3])


class Tracker:
    """Tracks one object through the frames of one stream; all state lives in the instance."""

    def __init__(
        self,
        bundle: Bundle,
        method: str = "avg-nn",
        config: TrackerConfig = TrackerConfig(),
        localizer: Localizer | None = None,
        detector: Detector | None = None,
        submit: Callable[[Callable[[], LocalizationResult]], Future | None] | None = None,
        search: Callable[[Callable[[], LocalizationResult | None]], Future | None] | None = None,
    ):
        """localizer, detector: shared instances for this bundle and method (a service shares them between
        streams); built from config when not given. submit: runs a keyframe estimate in the background and
        returns its Future, or None when it cannot now (the check is tried on a later frame, and made on the
        frame once it is overdue); without it keyframe checks run on their frame. search: likewise for the
        search of a lost object, in a stream whose frames the flow follows (min_followed_frames; others search
        on the frame); a search it cannot take now is tried on the next frame; without it searches run on
        their frame."""
        self.bundle = bundle
        self.config = config
        self.submit = submit
        self.search = search
        self.localizer = localizer or Localizer(bundle, method, config.localize)
        self.detector = detector or Detector(bundle, config.detector, config.localize.crop_size)
        self.corners = bundle.box.corners()
        self.diameter = float(np.linalg.norm(bundle.box.max - bundle.box.min))
        self.flow_params = {
            "winSize": (config.lk_window, config.lk_window),
            "maxLevel": config.lk_levels,
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
        }
        self.track_pnp = PnPConfig(
            threshold_px=config.pnp_threshold_px,
            max_iterations=1000,
            min_iterations=config.pnp_min_iterations,
            min_inliers=config.min_track_inliers,
        )
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame starts from the estimator."""
        self.T_cam_obj: np.ndarray | None = None  # of the last frame with a pose
        self.frames_without_pose = 0  # since that frame
        self.track_inliers = 0  # of the last frame's pose
        self.velocity: np.ndarray | None = (
            None  # T_t @ inv(T_t-1) of the last two consecutive frames of the track
        )
        self.last_box: np.ndarray | None = None
        self.gravity: np.ndarray | None = None  # of the frame being tracked
        self.frame_index = -1
        self.scans = LostScans()
        self.scan_all = True  # of the frame being tracked: its first lost frame may scan every scale
        self.searching: Search | None = None  # the background search for the lost object
        self.followable = False  # the stream's frames are close enough for the flow (min_followed_frames)
        self._new_track()

    def _new_track(self) -> None:
        self.prev_gray: np.ndarray | None = None
        self.points = TrackedPoints.empty()
        self.keyframes: deque[Keyframe] = deque(maxlen=self.config.ba_window)
        self.online_xyz = np.zeros((0, 3))
        self.frames_since_keyframe = 0
        self.next_keyframe = self.config.keyframe_interval  # frames_since_keyframe that asks for one
        self.followed_frames = 0
        self.pending: PendingKeyframe | None = None  # the keyframe check running in the background
        self.rejected: tuple[int, np.ndarray] | None = None  # (frame, pose) of the last estimate that lost
        self.background = np.zeros((0, 2), np.float32)  # corners outside the box, in the last frame
        self.background_motion: np.ndarray | None = None  # (2, 3) similarity since the keyframe

    @property
    def tracking(self) -> bool:
        """The last frame had a pose whose points the next frame's optical flow can follow."""
        return (
            self.T_cam_obj is not None
            and self.frames_without_pose == 0
            and self.prev_gray is not None
            and len(self.points) > 0
        )

    @property
    def searches_in_background(self) -> bool:
        """A frame without a track is answered at once: its search runs in the background (or is running)."""
        return self.search is not None and (self.followable or self.searching is not None)

    @property
    def keyframe_overdue(self) -> bool:
        """The track needs its estimator check now, not later: twice its keyframe interval went by without
        one, or the last frame kept fewer inliers than `refresh_below_inliers`."""
        return (
            self.frames_since_keyframe >= 2 * self.config.keyframe_interval
            or self.track_inliers < self.config.refresh_below_inliers
        )

    def predicted_pose(self) -> np.ndarray | None:
        """Constant-velocity prediction for this frame; None without a motion (no two consecutive poses in
        this track: after an unfollowable jump, e.g. LM-O's ~27 deg between frames, the last pose's box finds
        the object less often than the detector)
        or when the last pose is too old to say where the object is."""
        if (
            self.T_cam_obj is None
            or self.velocity is None
            or self.frames_without_pose > self.config.max_prediction_frames
        ):
            return None
        return np.linalg.matrix_power(self.velocity, self.frames_without_pose + 1) @ self.T_cam_obj

    def xyz(self, point_ids: np.ndarray) -> np.ndarray:
        P = len(self.bundle.points3d)
        out = np.empty((len(point_ids), 3))
        bundle_ids = point_ids < P
        out[bundle_ids] = self.bundle.points3d[point_ids[bundle_ids]]
        out[~bundle_ids] = self.online_xyz[point_ids[~bundle_ids] - P]
        return out

    def __call__(
        self,
        image: np.ndarray,
        K: np.ndarray,
        box2d: np.ndarray | None = None,
        gravity: np.ndarray | None = None,
        estimate: bool = True,
        scan_all: bool = True,
        search: bool = True,
    ) -> TrackResult:
        """box2d: the client's box of the object, used instead of predicted or detected boxes when given.
        gravity: the frame's unit down direction in the camera frame, for the estimator's crops.
        estimate: False follows the track by optical flow only (a frame a busy stream catches up on): no
        keyframe check, and a frame the flow cannot follow is LOST until the next frame that may estimate.
        scan_all: the first frame without the object may run every scale of the detector; False scans one
        (spread_detection), e.g. while other streams wait for the estimator.
        search: False leaves a frame without a track LOST, unsearched: the caller searches for the object
        itself (`search_job`), keyframe checks go on."""
        t0 = time.perf_counter()
        self.gravity = gravity
        self.scan_all = scan_all
        timings = StageTimings()
        self.frame_index += 1
        gray = to_gray(image)
        state, num_inliers, detection, keyframe, restarted = TrackState.LOST, 0, None, False, False
        last_pose = self.T_cam_obj
        counted = True  # the frame counts as one without a pose for the prediction
        if self.tracking:
            T, num_inliers = self._track(gray, K, timings)
            if T is None:
                self.pending = None  # its track is gone
            else:
                self.T_cam_obj, state = T, TrackState.TRACKED
                self.followed_frames += 1
                self.followable |= self.followed_frames >= self.config.min_followed_frames
                self.frames_since_keyframe += 1
                low = num_inliers < self.config.refresh_below_inliers
                due = (
                    estimate
                    and (self.frames_since_keyframe >= self.next_keyframe or low)
                    and self.frames_since_keyframe >= self.config.min_keyframe_gap
                )
                overdue = low or self.frames_since_keyframe >= 2 * self.config.keyframe_interval
                if estimate and self.pending is not None and self.pending.estimate.done():
                    keyframe = True
                    state, num_inliers, restarted = self._pending_keyframe(gray, K, T, num_inliers, timings)
                elif due and self.pending is None:
                    started = self.submit is not None and self._submit_keyframe(image, gray, K, box2d, T)
                    if not started and (self.submit is None or overdue):  # on this frame: it cannot wait
                        keyframe = True
                        state, num_inliers, restarted = self._keyframe(
                            image, gray, K, box2d, T, num_inliers, timings
                        )
                if keyframe and state == TrackState.LOST:  # the health check dropped it: no stale prediction
                    self.velocity = None
        elif self.searching is not None:
            state, num_inliers = self._searched(image, gray, K, timings)
            restarted = state != TrackState.LOST
            # a frame kept while the search runs is not looked at, as a frame skipped while a search on the
            # frame runs: the prediction's next search extrapolates as far as it would have
            counted = self.searching is None
        if state == TrackState.LOST and estimate and search and self.searching is None:
            if self.search is not None and self.followable:
                counted = self._submit_search(image, gray, K, box2d)
            else:
                state, num_inliers, detection = self._reinitialise(image, gray, K, box2d, timings)
                restarted = True
        self._update_motion(last_pose, state, restarted, counted)
        self.prev_gray = gray
        self.track_inliers = num_inliers if state != TrackState.LOST else 0
        box = (
            geometry.box_from_projection(K, self.T_cam_obj, self.corners)
            if state != TrackState.LOST
            else self.last_box
        )
        timings.total = (time.perf_counter() - t0) * 1000
        return TrackResult(
            self.T_cam_obj if state != TrackState.LOST else None,
            state,
            box,
            num_inliers,
            timings,
            detection,
            len(self.online_xyz),
            keyframe,
            state == TrackState.LOST and self.searching is not None,
        )

    def start(self, image: np.ndarray, K: np.ndarray, estimate: LocalizationResult) -> TrackResult:
        """Start a new track on this frame from an estimate made by the caller (of this tracker's localizer,
        on this image): what the first frame of a track does, without running the estimator again."""
        t0 = time.perf_counter()
        timings = StageTimings()
        self.reset()
        self.frame_index = 0
        gray = to_gray(image)
        state, num_inliers = TrackState.LOST, 0
        if self.strong(estimate):
            self.T_cam_obj, state = estimate.T_cam_obj, TrackState.ESTIMATED
            num_inliers = self._add_keyframe(gray, K, estimate, timings)
        self._update_motion(None, state, restarted=True)
        self.prev_gray = gray
        self.last_box = estimate.crop_box
        pose = self.T_cam_obj if state != TrackState.LOST else None
        box = geometry.box_from_projection(K, pose, self.corners) if pose is not None else self.last_box
        timings.total = (time.perf_counter() - t0) * 1000
        return TrackResult(pose, state, box, num_inliers, timings, None, len(self.online_xyz))

    # ------------------------------------------------------------------------------------------
    # flow checks: a pose checked against a reference frame (read only)
    # ------------------------------------------------------------------------------------------

    def flow_reference(self) -> FlowReference | None:
        """The last frame's tracked points that have 3D points, as a reference for flow checks."""
        if not self.tracking:
            return None
        known = self.points.point_ids >= 0
        uv, xyz = self.points.uv[known].copy(), self.xyz(self.points.point_ids[known])
        return FlowReference(self.prev_gray, uv, xyz, self.T_cam_obj.copy())

    def estimate_reference(self, image: np.ndarray, estimate: LocalizationResult) -> FlowReference | None:
        """An estimate's PnP inliers on its image, as a reference for flow checks."""
        if not self.strong(estimate) or estimate.inliers is None:
            return None
        keep = estimate.inliers
        return FlowReference(
            to_gray(image),
            estimate.keypoints_image[keep].astype(np.float32),
            self.bundle.points3d[estimate.correspondences.point_ids[keep]],
            estimate.T_cam_obj.copy(),
        )

    def flow_check(
        self, reference: FlowReference, image: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray
    ) -> FlowCheck:
        """Follow the reference's points into `image` by pyramidal Lucas-Kanade, starting where the pose
        T_cam_obj projects their 3D points (forward-backward checked), and solve PnP on them: the check of a
        pose the device pose predicts, in a few ms instead of the estimator's hundred. Changes nothing."""
        c = self.config
        gray = to_gray(image)
        guess, depth = geometry.project(K, T_cam_obj, reference.xyz)
        h, w = gray.shape
        if not len(guess) or depth.min() <= 0:
            return FlowCheck(None, 0, None)
        p0 = reference.uv.reshape(-1, 1, 2)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            reference.gray,
            gray,
            p0,
            guess.astype(np.float32).reshape(-1, 1, 2),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            **self.flow_params,
        )
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(
            gray, reference.gray, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self.flow_params
        )
        p1 = p1.reshape(-1, 2)
        good = consistent_flow(reference.uv, p1, status, back, status_back, gray.shape, c.max_flow_error_px)
        result = solve_pnp(p1[good], reference.xyz[good], K, (w, h), self.track_pnp)
        if (
            result.T_cam_obj is None
            or result.num_inliers < c.min_track_inliers
            or result.num_inliers < c.min_inlier_ratio * len(reference.uv)
            or result.reprojection_error > c.max_reprojection_px
        ):
            return FlowCheck(None, result.num_inliers, None)
        inliers = np.flatnonzero(good)[result.inliers]
        reference = FlowReference(gray, p1[inliers], reference.xyz[inliers], result.T_cam_obj)
        return FlowCheck(result.T_cam_obj, result.num_inliers, reference)

    def _update_motion(
        self, last_pose: np.ndarray | None, state: TrackState, restarted: bool, counted: bool = True
    ) -> None:
        if state == TrackState.LOST:  # the motion survives lost frames: the prediction extrapolates over them
            self.frames_without_pose += counted
            return
        # a velocity only from consecutive frames of one track: a new track may follow a cut or a wrong pose
        self.velocity = None if restarted or last_pose is None else self.T_cam_obj @ np.linalg.inv(last_pose)
        self.frames_without_pose = 0

    # ------------------------------------------------------------------------------------------
    # tracking
    # ------------------------------------------------------------------------------------------

    def _track(self, gray: np.ndarray, K: np.ndarray, timings: StageTimings) -> tuple[np.ndarray | None, int]:
        t0 = time.perf_counter()
        n = len(self.points)
        # one forward flow for the object's points and the background's corners (their guess: where they were)
        p0 = np.concatenate([self.points.uv, self.background]).reshape(-1, 1, 2)
        guess = self._predicted_uv(K)
        flow = (
            {"nextPts": None}
            if guess is None
            else {
                "nextPts": np.concatenate([guess, self.background]).reshape(-1, 1, 2),
                "flags": cv2.OPTFLOW_USE_INITIAL_FLOW,
            }
        )
        p1, status, _ = cv2.calcOpticalFlowPyrLK(self.prev_gray, gray, p0, **flow, **self.flow_params)
        p1, status = p1.reshape(-1, 2), status.ravel() == 1
        self._follow_background(p1[n:], status[n:])
        p1, status = p1[:n], status[:n]
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(
            gray, self.prev_gray, p1.reshape(-1, 1, 2), None, **self.flow_params
        )
        good = consistent_flow(
            self.points.uv, p1, status, back, status_back, gray.shape, self.config.max_flow_error_px
        )
        h, w = gray.shape
        timings.flow = (time.perf_counter() - t0) * 1000
        points = self.points.select(good)
        points.uv = p1[good]
        known = np.flatnonzero(points.point_ids >= 0)
        result = solve_pnp(points.uv[known], self.xyz(points.point_ids[known]), K, (w, h), self.track_pnp)
        timings.pnp = (time.perf_counter() - t0) * 1000 - timings.flow
        if not self._plausible_track(result, len(known)):
            return None, result.num_inliers
        keep = np.ones(len(points), bool)
        keep[known[~result.inliers]] = False  # known outliers leave; candidates stay until triangulated
        keep &= ~self._on_background(points, known[result.inliers])
        self.points = points.select(keep)
        return result.T_cam_obj, result.num_inliers

    def _follow_background(self, p1: np.ndarray, ok: np.ndarray) -> None:
        """Compose the similarity of the background corners' flow (to p1, where ok) into the motion since the
        keyframe; None when the background has no dominant motion (too few corners, or a 3D scene seen
        moving)."""
        c = self.config
        if self.background_motion is None or len(self.background) < c.min_background_points:
            self.background_motion, self.background = None, self.background[:0]  # until the next keyframe
            return
        A, inliers = (None, None)
        if ok.sum() >= c.min_background_points:
            A, inliers = cv2.estimateAffinePartial2D(
                self.background[ok], p1[ok], method=cv2.RANSAC, ransacReprojThreshold=1.0
            )
        if A is None or inliers.sum() < max(c.min_background_points, 0.5 * ok.sum()):
            self.background_motion, self.background = None, self.background[:0]
            return
        self.background = p1[ok][inliers.ravel() == 1].astype(np.float32)
        self.background_motion = (np.vstack([A, [0, 0, 1]]) @ np.vstack([self.background_motion, [0, 0, 1]]))[
            :2
        ]

    def _on_background(self, points: TrackedPoints, object_inliers: np.ndarray) -> np.ndarray:
        """(N,) bool: points that moved with the background since the keyframe while the object (the median
        PnP inlier) moved against it. Without such a difference nothing can be told apart."""
        none = np.zeros(len(points), bool)
        if self.background_motion is None or not len(object_inliers):
            return none
        A = self.background_motion
        residual = np.linalg.norm(points.uv - (points.origin_uv @ A[:, :2].T + A[:, 2]), axis=1)
        if np.median(residual[object_inliers]) < self.config.min_object_motion_px:
            return none
        return residual < self.config.background_agree_px

    def _predicted_uv(self, K: np.ndarray) -> np.ndarray | None:
        """Where the constant-velocity pose puts the tracked points: known points projected, candidate corners
        shifted by the known points' median motion."""
        known = self.points.point_ids >= 0
        if self.velocity is None or not known.any():
            return None
        uv, depth = geometry.project(K, self.predicted_pose(), self.xyz(self.points.point_ids[known]))
        if depth.min() <= 0:
            return None
        guess = self.points.uv + np.median(uv - self.points.uv[known], axis=0)
        guess[known] = uv
        return guess.astype(np.float32)

    def _plausible_track(self, result, num_known: int) -> bool:
        c = self.config
        if result.T_cam_obj is None or result.num_inliers < c.min_track_inliers:
            return False
        if (
            result.num_inliers < c.min_inlier_ratio * num_known
            or result.reprojection_error > c.max_reprojection_px
        ):
            return False
        rot, trans = pose_change(result.T_cam_obj, self.T_cam_obj)
        return rot <= c.max_jump_deg and trans <= c.max_jump_diameters * self.diameter

    def _agrees(self, T_a: np.ndarray, T_b: np.ndarray, frames_apart: int = 0) -> bool:
        c = self.config
        rot, trans = pose_change(T_a, T_b)
        slack = 1 + frames_apart * c.confirm_deg_per_frame / c.keyframe_agree_deg
        return (
            rot <= c.keyframe_agree_deg * slack
            and trans <= c.keyframe_agree_diameters * slack * self.diameter
        )

    # ------------------------------------------------------------------------------------------
    # estimator keyframes
    # ------------------------------------------------------------------------------------------

    def _estimate(
        self, image: np.ndarray, K: np.ndarray, box: np.ndarray, timings: StageTimings
    ) -> LocalizationResult:
        result = self.localizer(image, K, box, self.gravity)
        timings.add(result.timings_ms)
        timings.estimate = (timings.estimate or 0.0) + result.timings_ms.total
        self.last_box = box
        return result

    def strong(self, estimate: LocalizationResult | None) -> bool:
        """An estimate that may start or refresh a track."""
        return (
            estimate is not None
            and estimate.success
            and estimate.num_inliers >= self.config.min_keyframe_inliers
        )

    def support(self, T_cam_obj: np.ndarray, estimate: LocalizationResult, K: np.ndarray) -> Support:
        """The support of a pose among the estimate's matches, at the estimator's own inlier threshold (of the
        localizer that made them: a shared one may have its own config)."""
        localize = self.localizer.config
        box = estimate.crop_box
        threshold = localize.pnp.threshold_px * (box[2] - box[0]) / localize.crop_size
        if estimate.correspondences is None or not len(estimate.correspondences):
            return Support(T_cam_obj, 0, 0)
        points3d = self.bundle.points3d[estimate.correspondences.point_ids]
        grid = self.config.support_grid
        return pose_support(T_cam_obj, estimate.keypoints_image, points3d, K, box, threshold, grid)

    def arbitrate(self, T_tracked: np.ndarray, estimate: LocalizationResult, K: np.ndarray) -> str:
        """Which pose the frame's evidence prefers: "agree" (the estimate is a keyframe of the track),
        "estimate" (a new track from it), "tracker" (keep tracking), "unsupported" (drop the track)."""
        c = self.config
        if self.strong(estimate) and self._agrees(estimate.T_cam_obj, T_tracked):
            return "agree"  # the common case: no scoring needed
        tracked = self.support(T_tracked, estimate, K)
        if not self.strong(estimate):
            return "tracker" if tracked.inliers >= c.min_support_inliers else "unsupported"
        if self._agrees(estimate.T_cam_obj, tracked.T_cam_obj):  # the matches pull the tracked pose onto it
            far = pose_change(estimate.T_cam_obj, T_tracked)[0] > 2 * c.keyframe_agree_deg
            return "estimate" if far else "agree"  # the track drifted a little, or was wrong (start again)
        estimated = self.support(estimate.T_cam_obj, estimate, K)
        better = (
            estimated.inliers >= c.switch_margin * tracked.inliers
            and estimated.cells >= c.switch_margin * tracked.cells
        )
        apart = None if self.rejected is None else self.frame_index - self.rejected[0]
        confirmed = (
            apart is not None
            and apart <= 2 * c.keyframe_interval
            and self._agrees(estimate.T_cam_obj, self.rejected[1], apart)
        )
        # agreeing estimates win unless the tracked pose is clearly better supported than they are
        confirmed &= estimated.inliers * c.switch_margin >= tracked.inliers
        if better or confirmed or tracked.inliers < c.min_support_inliers:
            return "estimate"
        return "tracker"

    def _keyframe(
        self,
        image: np.ndarray,
        gray: np.ndarray,
        K: np.ndarray,
        box2d: np.ndarray | None,
        T_tracked: np.ndarray,
        tracked_inliers: int,
        timings: StageTimings,
    ) -> tuple[TrackState, int, bool]:
        """Check the running track with the estimator: (state, inliers, whether a new track started)."""
        estimate = self._estimate(image, K, self._keyframe_box(K, box2d, T_tracked), timings)
        return self._check(gray, K, T_tracked, tracked_inliers, estimate, timings)

    def _keyframe_box(self, K: np.ndarray, box2d: np.ndarray | None, T_tracked: np.ndarray) -> np.ndarray:
        return np.asarray(
            box2d if box2d is not None else object_crop_box(K, T_tracked, self.bundle.box), float
        )

    def _submit_keyframe(
        self,
        image: np.ndarray,
        gray: np.ndarray,
        K: np.ndarray,
        box2d: np.ndarray | None,
        T_tracked: np.ndarray,
    ) -> bool:
        """Start this frame's keyframe estimate in the background; whether it started."""
        box, gravity, localizer = self._keyframe_box(K, box2d, T_tracked), self.gravity, self.localizer
        future = self.submit(lambda: localizer(image, K, box, gravity))
        if future is None:
            return False
        self.last_box = box
        self.pending = PendingKeyframe(future, gray, T_tracked.copy())
        return True

    def _pending_keyframe(
        self,
        gray: np.ndarray,
        K: np.ndarray,
        T_tracked: np.ndarray,
        tracked_inliers: int,
        timings: StageTimings,
    ) -> tuple[TrackState, int, bool]:
        """Check the running track with the background estimate that is ready, carried to this frame: its
        inliers first, which is all that an agreeing estimate needs; all of its matches when the check must
        score both poses on them."""
        pending, self.pending = self.pending, None
        t0 = time.perf_counter()
        try:
            made = pending.estimate.result()
        except Exception:  # the estimator failed on that frame: as for a stale estimate, ask again soon
            made = None
        estimate = None
        if made is not None and self.strong(made):
            estimate = self._carried(made, pending, gray, K, T_tracked, inliers_only=True)
            if estimate is not None and not (
                self.strong(estimate) and self._agrees(estimate.T_cam_obj, T_tracked)
            ):
                estimate = None  # the check scores both poses on all of the matches
        if (
            estimate is None and made is not None
        ):  # also an estimate without a pose: its matches check the track
            estimate = self._carried(made, pending, gray, K, T_tracked, inliers_only=False)
        timings.flow = (timings.flow or 0.0) + (time.perf_counter() - t0) * 1000
        if estimate is None:
            self.next_keyframe = self.frames_since_keyframe + self.config.retry_after_frames
            return TrackState.TRACKED, tracked_inliers, False
        return self._check(gray, K, T_tracked, tracked_inliers, estimate, timings)

    def _carried(
        self,
        estimate: LocalizationResult,
        pending: PendingKeyframe,
        gray: np.ndarray,
        K: np.ndarray,
        T_tracked: np.ndarray,
        inliers_only: bool,
    ) -> LocalizationResult | None:
        """An estimate of an earlier frame of the track as if made on this one: its matched keypoints (or its
        inliers only) followed by pyramidal Lucas-Kanade (forward-backward checked), its pose moved by the
        track's motion since then and refined on the inliers that followed. None when too few of them follow
        (stale)."""
        matches = estimate.correspondences
        if matches is None or not len(matches):
            return estimate  # nothing to carry: the check sees an unsupported estimate, as on its frame
        inliers = estimate.inliers if estimate.inliers is not None else np.zeros(len(matches), bool)
        carry = inliers if inliers_only else np.ones(len(matches), bool)
        p0 = estimate.keypoints_image[carry].astype(np.float32)
        if not len(p0):
            return None
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            pending.gray, gray, p0.reshape(-1, 1, 2), None, **self.flow_params
        )
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(gray, pending.gray, p1, None, **self.flow_params)
        p1 = p1.reshape(-1, 2)
        followed = consistent_flow(
            p0, p1, status, back, status_back, gray.shape, self.config.max_flow_error_px
        )
        if followed.sum() < self.config.min_carried_share * len(followed):
            return None
        keep = np.flatnonzero(carry)[followed]
        uv, inliers = p1[followed], inliers[keep]
        T = None
        if estimate.success:
            T = T_tracked @ geometry.inverse(pending.T_tracked) @ estimate.T_cam_obj
            if inliers.sum() >= 6:
                rvec, tvec = cv2.solvePnPRefineLM(
                    self.bundle.points3d[matches.point_ids[keep][inliers]].astype(np.float64),
                    uv[inliers].astype(np.float64),
                    K,
                    None,
                    cv2.Rodrigues(T[:3, :3])[0],
                    T[:3, 3].reshape(3, 1).copy(),  # (3, 1), or LM does not run
                )
                T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        shift = np.median(uv - p0[followed], axis=0)
        return replace(
            estimate,
            T_cam_obj=T,
            num_matches=len(keep),
            num_inliers=int(inliers.sum()) if T is not None else 0,
            crop_box=estimate.crop_box + np.tile(shift, 2),
            correspondences=Correspondences(
                matches.keypoint_ids[keep], matches.point_ids[keep], matches.scores[keep]
            ),
            keypoints_image=uv,
            inliers=inliers,
        )

    def _check(
        self,
        gray: np.ndarray,
        K: np.ndarray,
        T_tracked: np.ndarray,
        tracked_inliers: int,
        estimate: LocalizationResult,
        timings: StageTimings,
    ) -> tuple[TrackState, int, bool]:
        """The track against an estimate of this frame: (state, inliers, whether a new track started)."""
        decision = self.arbitrate(T_tracked, estimate, K)
        if decision == "agree":
            self.rejected = None
            return TrackState.ESTIMATED, self._add_keyframe(gray, K, estimate, timings), False
        if decision == "estimate":
            self._new_track()
            return TrackState.ESTIMATED, self._add_keyframe(gray, K, estimate, timings), True
        if decision == "unsupported":
            return TrackState.LOST, 0, False
        if self.strong(estimate):
            self.rejected = (self.frame_index, estimate.T_cam_obj)
        self.next_keyframe = self.frames_since_keyframe + self.config.retry_after_frames
        return TrackState.TRACKED, tracked_inliers, False

    def _reinitialise(
        self,
        image: np.ndarray,
        gray: np.ndarray,
        K: np.ndarray,
        box2d: np.ndarray | None,
        timings: StageTimings,
    ) -> tuple[TrackState, int, Detection | None]:
        """A fresh track from the estimator, searched on this frame (`_plan_search`)."""
        plan = self._plan_search(K, box2d)
        self._new_track()
        detection, estimate = self._run_search(
            plan, image, K, lambda box: self._estimate(image, K, box, timings), self.scans
        )
        if detection is not None:
            timings.detect = detection.timings_ms.total
        if not self.strong(estimate):
            return TrackState.LOST, 0, detection
        self.scans = LostScans()
        self.T_cam_obj = estimate.T_cam_obj
        return TrackState.ESTIMATED, self._add_keyframe(gray, K, estimate, timings), detection

    def _submit_search(
        self, image: np.ndarray, gray: np.ndarray, K: np.ndarray, box2d: np.ndarray | None
    ) -> bool:
        """Start the search of this frame (`_plan_search`) in the background. Nothing starts when `search`
        cannot take it now; whether the frame was looked at."""
        before = self.scans.copy()
        plan = self._plan_search(K, box2d)
        if plan.box is None and not plan.scan:
            return True
        searching, localizer, scans = Search(image, gray, K, self.gravity), self.localizer, self.scans

        def search() -> LocalizationResult | None:
            # on the newest frame, with the box planned on the frame asked on (the predicted pose's, if any)
            image, K, gravity = searching.take()
            return self._run_search(plan, image, K, lambda box: localizer(image, K, box, gravity), scans)[1]

        self._new_track()  # the lost track is gone, searched or not (a frame not counted stays lost)
        searching.found = self.search(search)
        if searching.found is None:  # not scanned: the next frame scans this level
            self.scans = before
            return False
        self.searching = searching
        return True

    def search_job(
        self, K: np.ndarray, box2d: np.ndarray | None, gravity: np.ndarray | None, scan_all: bool = True
    ) -> Callable[[np.ndarray], LocalizationResult | None] | None:
        """The search of a frame without a track (`_plan_search`, scans paced as on lost frames) as a job of
        the frame's image, for a caller that runs it elsewhere and starts the track it finds (`start`); None
        when this frame's plan searches nothing. The job reads the localizer and detector and records only
        what its scan cost. The predicted pose's box is searched once: this tracker does not see the frames
        in between, so later searches do not extrapolate it."""
        self.scan_all = scan_all
        plan = self._plan_search(K, box2d)
        self.velocity = None
        if plan.box is None and not plan.scan:
            return None
        localizer, scans = self.localizer, self.scans

        def search(image: np.ndarray) -> LocalizationResult | None:
            return self._run_search(plan, image, K, lambda box: localizer(image, K, box, gravity), scans)[1]

        return search

    def _plan_search(self, K: np.ndarray, box2d: np.ndarray | None) -> SearchPlan:
        """Where a frame without a track looks for the object: in the client's box, else in the predicted
        pose's box and, unless its estimate is strong, on the detector's scales if this lost frame scans."""
        if box2d is not None:
            return SearchPlan(np.asarray(box2d, float), False, None)
        prediction = self.predicted_pose()
        box = None if prediction is None else object_crop_box(K, prediction, self.bundle.box)
        return SearchPlan(box, *self._detector_scan())

    def _run_search(
        self,
        plan: SearchPlan,
        image: np.ndarray,
        K: np.ndarray,
        estimate: Callable[[np.ndarray], LocalizationResult],
        scans: LostScans,
    ) -> tuple[Detection | None, LocalizationResult | None]:
        """(the scan's detection, the best estimate) of a plan, `estimate(box)` making the estimates; what the
        scan cost goes to `scans`, the stream's when the search was planned."""
        found = None if plan.box is None else estimate(plan.box)
        if self.strong(found) or not plan.scan:
            return None, found
        t_scan = time.perf_counter()
        detection, found = localize_without_box(
            self.detector, estimate, image, K, self.config.detection_accept_inliers, self._scales(plan.level)
        )
        scans.scanned(plan.level, (time.perf_counter() - t_scan) * 1000)
        return detection, found

    def _searched(
        self, image: np.ndarray, gray: np.ndarray, K: np.ndarray, timings: StageTimings
    ) -> tuple[TrackState, int]:
        """A frame while the background search waits or runs: kept (lost) until it is done, or waiting for it
        once max_search_frames came after the frame it searched; then the track it found starts on that frame
        and is followed by flow through the frames kept since, to this one."""
        search = self.searching
        if not search.found.done():
            if search.keep(image, gray, K, self.gravity) <= self.config.max_search_frames:
                return TrackState.LOST, 0
            search.frames.pop()  # too many frames behind: this one waits for it, and is followed last
            t_wait = time.perf_counter()
            wait([search.found])
            timings.wait = (time.perf_counter() - t_wait) * 1000
        self.searching = None
        try:
            estimate = search.found.result()
        except Exception:  # the estimator failed on that frame: this frame searches again
            estimate = None
        if estimate is not None:
            self.last_box = estimate.crop_box
        if not self.strong(estimate):
            return TrackState.LOST, 0
        t0 = time.perf_counter()
        self.scans = LostScans()
        self.velocity = None  # the old track's: the new one is followed from where it was found
        self.T_cam_obj = estimate.T_cam_obj
        (searched_gray, searched_K), *later = search.frames
        self._add_keyframe(searched_gray, searched_K, estimate, timings)
        self.prev_gray, num_inliers = searched_gray, estimate.num_inliers
        for later_gray, later_K in [*later, (gray, K)]:
            T, num_inliers = self._track(later_gray, later_K, timings)
            if T is None:  # the frames are too far apart for the flow: the next searches run on their frame
                self._new_track()
                self.followable = False
                return TrackState.LOST, 0
            self.T_cam_obj, self.prev_gray = T, later_gray
            self.frames_since_keyframe += 1
        # the whole catch-up is the frame's flow: its hops' flow and PnP, without the keyframe's own work
        timings.flow, timings.pnp = (time.perf_counter() - t0) * 1000 - timings.keyframe, None
        return TrackState.ESTIMATED, num_inliers

    def _detector_scan(self) -> tuple[bool, int | None]:
        """(whether this lost frame runs the detector, on which of its levels; None: all). The first lost
        frame scans every level unless the caller says not to (`scan_all`): after a cut or a fast move the
        object is most likely there. With spread_detection the next ones scan one level each, coarse to fine,
        and after that round the next level once the budget (`lost_scan_ms` per frame) pays for a level's mean
        cost."""
        scans = self.scans
        scans.frames += 1
        if not self.config.spread_detection or (scans.frames == 1 and self.scan_all):
            return True, None
        levels = len(self.detector.levels)
        level = scans.levels_scanned % levels
        if scans.levels_scanned >= levels:
            scans.budget_ms += self.config.lost_scan_ms
            # what one scan costs on average: the scans come evenly spaced, a cheap level never waits for
            # what a dear one costs, and a round of all of them costs what it costs
            cost = sum(scans.cost_ms.values()) / max(len(scans.cost_ms), 1)
            if scans.budget_ms < cost:
                return False, None
            scans.budget_ms -= cost
        scans.levels_scanned += 1
        return True, level

    def _scales(self, level: int | None) -> tuple[float, ...] | None:
        """The detector's scales of one of its levels (None: all)."""
        return None if level is None else self.detector.levels[level]

    def _add_keyframe(
        self, gray: np.ndarray, K: np.ndarray, estimate: LocalizationResult, timings: StageTimings
    ) -> int:
        """Merge the estimate's inliers with the tracked points, triangulate, adjust the window,
        seed corners."""
        t0 = time.perf_counter()
        inliers = estimate.inliers
        uv = estimate.keypoints_image[inliers].astype(np.float32)
        ids = estimate.correspondences.point_ids[inliers].astype(np.int64)
        tracked = self.points
        # tracked points keep their identity unless the estimator re-found the same 3D point, and stay only
        # while they fit the estimate
        known = np.flatnonzero((tracked.point_ids >= 0) & ~np.isin(tracked.point_ids, ids))
        known = known[self._fits(K, estimate.T_cam_obj, tracked.uv[known], tracked.point_ids[known])]
        keyframe = Keyframe(
            estimate.T_cam_obj.copy(),
            K.copy(),
            gray.shape[::-1],
            [uv, tracked.uv[known]],
            [ids, tracked.point_ids[known]],
        )
        self.keyframes.append(keyframe)
        new_uv, new_ids = self._triangulate(tracked.select(tracked.point_ids < 0), keyframe)
        if len(self.keyframes) >= 2:
            self._adjust_window()
        self.T_cam_obj = keyframe.T_cam_obj
        all_uv = np.concatenate([uv, tracked.uv[known], new_uv])
        all_ids = np.concatenate([ids, tracked.point_ids[known], new_ids])
        # after BA, online points the adjusted keyframe no longer explains leave (bundle points are fixed)
        online = all_ids >= len(self.bundle.points3d)
        fitting = ~online
        fitting[online] = self._fits(K, keyframe.T_cam_obj, all_uv[online], all_ids[online])
        all_uv, all_ids = all_uv[fitting], all_ids[fitting]
        order = np.arange(len(all_uv))[: self.config.max_points]
        candidates = self._corners(gray, K, keyframe.T_cam_obj, all_uv)
        self.background = self._background_corners(gray, K, keyframe.T_cam_obj)
        self.background_motion = np.eye(2, 3)
        self.points = TrackedPoints(
            np.concatenate([all_uv[order], candidates]).astype(np.float32),
            np.concatenate([all_ids[order], np.full(len(candidates), -1, np.int64)]),
            np.concatenate([all_uv[order], candidates]).astype(np.float32),
        )
        self.frames_since_keyframe = 0
        self.next_keyframe = self.config.keyframe_interval
        timings.keyframe = (time.perf_counter() - t0) * 1000
        return len(uv)

    def _fits(self, K: np.ndarray, T: np.ndarray, uv: np.ndarray, point_ids: np.ndarray) -> np.ndarray:
        """(N,) bool: the points whose 3D point pose T projects within max_ba_residual_px of uv."""
        if not len(point_ids):
            return np.zeros(0, bool)
        proj, depth = geometry.project(K, T, self.xyz(point_ids))
        return (depth > 0) & (np.linalg.norm(proj - uv, axis=1) < self.config.max_ba_residual_px)

    def _background_corners(self, gray: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Corners outside the object's projected box (grown by a quarter): the background's motion."""
        c = self.config
        empty = np.zeros((0, 2), np.float32)
        if c.background_corners <= 0:
            return empty
        h, w = gray.shape
        x0, y0, x1, y1 = geometry.box_from_projection(K, T, self.corners)
        grow = 0.25 * max(x1 - x0, y1 - y0)
        mask = np.full(gray.shape, 255, np.uint8)
        box = np.array([x0 - grow, y0 - grow, x1 + grow, y1 + grow]).clip(0, [w, h, w, h]).round().astype(int)
        mask[box[1] : box[3], box[0] : box[2]] = 0
        corners = cv2.goodFeaturesToTrack(gray, c.background_corners, 0.01, 15, mask=mask)
        return empty if corners is None else corners.reshape(-1, 2).astype(np.float32)

    def _corners(self, gray: np.ndarray, K: np.ndarray, T: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """Corners inside the projected 3D box, away from points already tracked:
        candidates for the online map."""
        if self.config.new_corners <= 0:
            return np.zeros((0, 2), np.float32)
        mask = np.zeros(gray.shape, np.uint8)
        uv, depth = geometry.project(K, T, self.corners)
        if depth.min() <= 0:
            return np.zeros((0, 2), np.float32)
        cv2.fillConvexPoly(mask, cv2.convexHull(uv.round().astype(np.int32)), 255)
        for x, y in existing.round().astype(int):
            cv2.circle(mask, (int(x), int(y)), 5, 0, -1)
        corners = cv2.goodFeaturesToTrack(gray, self.config.new_corners, 0.01, 7, mask=mask)
        return np.zeros((0, 2), np.float32) if corners is None else corners.reshape(-1, 2).astype(np.float32)

    def _triangulate(self, candidates: TrackedPoints, keyframe: Keyframe) -> tuple[np.ndarray, np.ndarray]:
        """Candidates followed since the previous keyframe -> online map points inside the 3D box."""
        empty = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
        previous = self.keyframes[-2] if len(self.keyframes) >= 2 else None
        # points triangulated from a weak estimate's pose carry its error, and they outnumber the map's points
        # that could correct it: the track would follow them away from the object
        weakest = min(previous.estimate_inliers, keyframe.estimate_inliers) if previous else 0
        if weakest < self.config.min_triangulation_inliers or not len(candidates):
            return empty
        P0, P1 = previous.K @ previous.T_cam_obj[:3], keyframe.K @ keyframe.T_cam_obj[:3]
        X = cv2.triangulatePoints(
            P0, P1, candidates.origin_uv.T.astype(np.float64), candidates.uv.T.astype(np.float64)
        )
        X = (X[:3] / X[3]).T
        ok = np.isfinite(X).all(1) & self.bundle.box.contains(X)
        for kf, uv in ((previous, candidates.origin_uv), (keyframe, candidates.uv)):
            proj, depth = geometry.project(kf.K, kf.T_cam_obj, X)
            ok &= (depth > 0) & (np.linalg.norm(proj - uv, axis=1) < self.config.max_triangulation_px)
        rays0 = X - geometry.camera_center(previous.T_cam_obj)
        rays1 = X - geometry.camera_center(keyframe.T_cam_obj)
        cos = np.sum(rays0 * rays1, 1) / np.maximum(
            np.linalg.norm(rays0, axis=1) * np.linalg.norm(rays1, axis=1), 1e-12
        )
        ok &= cos < np.cos(np.radians(self.config.min_parallax_deg))
        if not ok.any():
            return empty
        ids = len(self.bundle.points3d) + len(self.online_xyz) + np.arange(int(ok.sum()))
        self.online_xyz = np.concatenate([self.online_xyz, X[ok]])
        previous.uv.append(candidates.origin_uv[ok])
        previous.point_ids.append(ids)
        keyframe.uv.append(candidates.uv[ok])
        keyframe.point_ids.append(ids)
        return candidates.uv[ok], ids

    def _adjust_window(self) -> None:
        """pycolmap BA over the window's keyframe poses and online points; bundle points stay fixed."""
        rec = pycolmap.Reconstruction()
        config = pycolmap.BundleAdjustmentConfig()
        P = len(self.bundle.points3d)
        tracks: dict[int, list[tuple[int, int]]] = {}
        for image_id, kf in enumerate(self.keyframes, start=1):
            (w, h), K = kf.image_size, kf.K
            rec.add_camera_with_trivial_rig(
                pycolmap.Camera(
                    model="PINHOLE",
                    width=w,
                    height=h,
                    params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                    camera_id=image_id,
                )
            )
            uv, ids = np.concatenate(kf.uv).astype(np.float64), np.concatenate(kf.point_ids)
            image = pycolmap.Image(name=str(image_id), keypoints=uv, camera_id=image_id, image_id=image_id)
            rec.add_image_with_trivial_frame(
                image, pycolmap.Rigid3d(pycolmap.Rotation3d(kf.T_cam_obj[:3, :3]), kf.T_cam_obj[:3, 3])
            )
            config.add_image(image_id)
            config.set_constant_cam_intrinsics(image_id)
            for k, pid in enumerate(ids.tolist()):
                tracks.setdefault(pid, []).append((image_id, k))
        colmap_ids = {}
        for pid, elements in tracks.items():
            if len(elements) < 2:
                continue  # a point seen once constrains nothing (and pycolmap refuses it)
            track = pycolmap.Track()
            for image_id, k in elements:
                track.add_element(image_id, k)
            xyz = self.bundle.points3d[pid] if pid < P else self.online_xyz[pid - P]
            colmap_ids[pid] = rec.add_point3D(np.asarray(xyz, np.float64), track)
            (config.add_constant_point if pid < P else config.add_variable_point)(colmap_ids[pid])
        options = pycolmap.BundleAdjustmentOptions()
        options.print_summary = False
        options.refine_focal_length = False
        options.refine_extra_params = False
        options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        options.ceres.loss_function_scale = self.config.ba_loss_scale_px
        options.ceres.solver_options.max_num_iterations = 20
        # ceres stops once an iteration improves the cost by less than this share (pycolmap sets 0: never)
        options.ceres.solver_options.function_tolerance = 1e-6
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
        for image_id, kf in enumerate(self.keyframes, start=1):
            T = np.eye(4)
            T[:3] = rec.image(image_id).cam_from_world().matrix()
            kf.T_cam_obj = T
        for pid, colmap_id in colmap_ids.items():
            if pid >= P:
                self.online_xyz[pid - P] = rec.point3D(colmap_id).xyz
