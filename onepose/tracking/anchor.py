"""World-anchored tracking for AR sessions: the device's own camera poses carry the object between checks.

A phone running ARKit or ARCore knows its camera-to-world pose on every frame (visual-inertial odometry).
Once the object has been located and has stood still for a few frames, its world pose is held (the anchor)
and every frame's object-to-camera pose is the device pose composed with it: no image work at all. The
anchor is verified by the estimator now and then (every `verify_interval_s`, at once when the device pose
jumps, e.g. a VIO relocalization, and when the object comes back into view). While the view of the object has
turned less than `max_flow_check_deg` since the last verified frame, a check is a flow check: the points of
that frame are followed into the frame by optical flow, starting where the anchored pose projects their 3D
points, and PnP on them must give a pose within `recheck_deg` / `recheck_diameters` of the anchored one (a few
ms). Such a check confirms the anchor but does not move it: poses of points followed by flow are less accurate
than the estimator's (on the hand-held sessions, refining from them doubled the median rotation error). A flow
check that does not confirm, and a check `estimate_interval_s` after the last estimator check, run the
estimator in the anchored pose's box (the latter only when an estimator check can run now: under load flow
checks go on in its place, so the anchor stays checked):

- the estimate agrees closely: the anchor follows it a little (a first-order filter), so VIO drift is
  corrected without the box jumping;
- the evidence prefers a pose far from the anchor (scored as the tracker arbitrates its keyframes): the object
  was moved, or the device's world jumped. The optical-flow tracker takes over from that estimate and the
  object is anchored again once its world pose has settled;
- the estimate is weak and the anchored pose has no support among its matches (the object occluded, or
  gone): the pose goes on from the anchor, as predicted, and is checked again an interval later; after
  `max_failed_verifications` of these in a row the anchor is dropped and the tracker searches again.

Frames without a device pose, and streams whose object is not anchored yet, run the `Tracker` as usual.
Verification may run in the background (`submit`): the frames keep their anchored pose while the estimator
works, so a frame's latency never includes it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.spatial.transform import Rotation

from onepose.core import geometry
from onepose.core.geometry import object_crop_box
from onepose.core.timings import StageTimings
from onepose.localization.localizer import LocalizationResult
from onepose.tracking.tracker import FlowReference, Tracker, TrackResult, TrackState, pose_change


class CheckKind(StrEnum):
    """How a check of the anchor is made; checks run on workers of their kind (`AnchoredTracker.submit`)."""

    FLOW = "flow"  # optical flow from the last verified frame, a few ms (the estimator when it fails)
    ESTIMATE = "estimate"  # the estimator in the anchored pose's box, ~100 ms
    # the estimator (and the detector's scan) locating an object neither anchored nor tracked by image, with
    # `AnchorConfig.locate_in_background`
    LOCATE = "locate"


class PoseSource(StrEnum):
    """Where a frame's pose came from."""

    ESTIMATED = "estimated"  # the estimator ran on this frame
    TRACKED = "tracked"  # optical flow from the previous frame + PnP
    ANCHORED = "anchored"  # device pose x the object's world pose, verified within 2 verify intervals
    PREDICTED = "predicted"  # device pose x a world pose not verified lately (out of view, checks failing)


@dataclass(frozen=True)
class AnchorConfig:
    verify_interval_s: float = 0.5
    min_anchor_inliers: int = 20  # tracked frames with fewer inliers do not anchor the object
    settle_frames: int = 3  # consecutive tracked frames whose world poses agree before anchoring
    settle_deg: float = 2.0  # ... within this much rotation
    settle_diameters: float = 0.05  # ... and translation, in object diameters
    # a verification this close to the anchor refines it; a farther one that the evidence prefers means the
    # object moved (or the device's world jumped): the tracker follows it until it settles again
    follow_deg: float = 5.0
    follow_diameters: float = 0.1
    smoothing: float = 0.5  # weight of an agreeing verification in the anchor's world pose
    # in a row, one interval apart, before the anchor is dropped: an occluder passing over the object (a hand,
    # for a second or two) leaves the anchor alone
    max_failed_verifications: int = 4
    # a device pose this far from its constant-velocity prediction asks for a verification at once (a hand's
    # acceleration moves a phone by a few mm from that prediction between frames at 30 fps)
    jump_deg: float = 1.5
    jump_m: float = 0.02
    # an agreeing verification that moves the anchor by more than this asks for another one at once: the
    # object may be being picked up (VIO drift corrects by far less between two checks). Taking such a
    # correction whole instead of smoothing it measured worse (single estimates are noisier than the anchor)
    recheck_deg: float = 1.5
    recheck_diameters: float = 0.03
    min_visible: float = 0.3  # share of the projected box inside the image for a verification
    # checks by optical flow from the last verified frame (a few ms) instead of the estimator (~100 ms), while
    # the view turned less than `max_flow_check_deg` from that frame's: the flow loses the points beyond ~10
    # deg (hand-held sessions: 12 of 12 checks held at 4.5-6.6 deg, 10 of 12 at 11 deg, 4 at 16 deg). A flow
    # check that does not confirm runs the estimator at once, and so does every `estimate_every`-th check once
    # `estimate_interval_s` passed since the last estimator check: a safety net, as drift beyond the flow
    # checks' tolerance fails them anyway. False: every check by the estimator
    flow_checks: bool = True
    confirm_deg: float = 1.5  # a flow check's pose this close to the anchored one confirms it
    confirm_diameters: float = 0.03
    max_flow_check_deg: float = 8.0
    estimate_every: int = 4
    estimate_interval_s: float = 1.5
    confidence_half_life_s: float = 2.0  # an anchored pose's confidence halves this long after its check
    # with `submit`: an object neither anchored nor tracked by image is located on a worker (CheckKind.LOCATE)
    # while the frames are answered at once without a pose; the track found starts on the located frame and
    # the flow follows it to the next frame that brings its image. Its frames then wait for no estimator (32
    # AR streams started at once: 0.1-0.8 % of the frames skipped instead of 10-11 %), but the first poses
    # came later (the estimates ran slower next to the frames answered). False: located on the frame, as a
    # stream without device poses is
    locate_in_background: bool = False


@dataclass(frozen=True)
class DeviceFrame:
    """One frame of an AR session. `load_image` is called only when the frame needs image work; None: the
    frame came without its image (an AR client sends it only when a result asked for it, `needs_image`)."""

    timestamp: float  # seconds
    K: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    T_world_cam: np.ndarray | None  # camera-to-world, OpenCV camera axes, metres; None: not known
    load_image: Callable[[], np.ndarray] | None
    box2d: np.ndarray | None = None  # the client's box of the object, if any
    gravity: np.ndarray | None = None  # unit, down, in the camera frame
    estimate: bool = True  # False: image tracking by optical flow only (a frame a busy stream catches up on)
    scan_all: bool = True  # False: a lost frame scans one of the detector's levels (`Tracker.__call__`)


@dataclass
class Anchor:
    T_world_obj: np.ndarray
    verified_at: float  # timestamp of the frame of the last verification that supported it
    inliers: int  # of the pose it was set or last refined from
    failures: int = 0  # verifications in a row that found nothing supporting it
    checked_at: float | None = None  # timestamp of the last verification, whatever it found


@dataclass
class Verification:
    """The check of the anchored pose on one frame (computed off the anchor's thread): by optical flow from
    the last verified frame, or by the estimator."""

    timestamp: float
    T_world_cam: np.ndarray
    K: np.ndarray
    image: np.ndarray
    estimate: LocalizationResult | None  # None: a flow check confirmed the anchor
    decision: str  # Tracker.arbitrate's: agree | estimate | tracker | unsupported
    timings_ms: StageTimings
    reference: FlowReference | None  # this frame's points for the next flow check


@dataclass
class AnchorResult:
    T_cam_obj: np.ndarray | None
    T_world_obj: np.ndarray | None
    source: PoseSource | None  # None: no pose
    confidence: float  # 0..1
    num_inliers: int  # of this frame's tracking or estimate; of the anchor's last check when anchored
    box: np.ndarray | None  # tight box of the projected 3D box of the pose
    timings_ms: StageTimings
    # what a verification applied on this frame concluded: refined | kept | moved | failed | dropped
    verification: str | None = None
    track: TrackResult | None = field(default=None, repr=False)  # when the tracker ran on this frame
    # the next frames should carry their image: a check is due, or the object is not anchored (a frame
    # without its image then gets no pose)
    needs_image: bool = False

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


def located_of(locating: Future) -> Verification | None:
    """The location a finished background job found; None when it found no strong estimate, or failed (the
    next frame locates again)."""
    try:
        located = locating.result()
    except Exception:
        return None
    return located if located.decision == "estimate" else None


def inlier_confidence(inliers: int, min_anchor_inliers: int = AnchorConfig.min_anchor_inliers) -> float:
    """0..1: how well a pose is supported, saturating at twice the inliers an anchor needs."""
    return float(min(1.0, inliers / (2 * min_anchor_inliers)))


def blend_pose(T_a: np.ndarray, T_b: np.ndarray, weight: float) -> np.ndarray:
    """The rigid transform `weight` of the way from T_a to T_b (rotation along the geodesic)."""
    out = np.eye(4)
    delta = Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec()
    out[:3, :3] = T_a[:3, :3] @ Rotation.from_rotvec(weight * delta).as_matrix()
    out[:3, 3] = (1 - weight) * T_a[:3, 3] + weight * T_b[:3, 3]
    return out


def visible_share(K: np.ndarray, T_cam_obj: np.ndarray, corners: np.ndarray, image_size: tuple[int, int]):
    """Share of the projected 3D box's 2D box inside the image; 0 when a corner is behind the camera."""
    uv, depth = geometry.project(K, T_cam_obj, corners)
    if depth.min() <= 0:
        return 0.0
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    w, h = image_size
    area = max(x1 - x0, 1e-9) * max(y1 - y0, 1e-9)
    inside = max(0.0, min(x1, w) - max(x0, 0.0)) * max(0.0, min(y1, h) - max(y0, 0.0))
    return float(inside / area)


class AnchoredTracker:
    """Tracks one object through the frames of one AR stream; all state lives in the instance.

    submit: runs a verification of a kind in the background and returns its Future, or None when no worker of
    that kind is free (the verification is tried again on the next frame). Without it verifications run on
    the frame. can_submit: whether a worker of a kind is free now (and kept for this tracker's next submit);
    a due check asks for an image (needs_image) only then, so that a client sending images on demand does not
    send one per frame while every worker is busy. A frame that brings its image unasked claims the same way
    before its check is submitted: a client that sends every image competes for the same places (with only
    the free workers left to it, half such streams at 32 x 30 kept 64 % of their poses checked within 1 s,
    the on-demand half 100 %; bench/results/loadtest_ar_mixed)."""

    def __init__(
        self,
        tracker: Tracker,
        config: AnchorConfig = AnchorConfig(),
        submit: Callable[[Callable[[], Verification], CheckKind], Future | None] | None = None,
        can_submit: Callable[[CheckKind], bool] = lambda kind: True,
    ):
        self.tracker = tracker
        self.config = config
        self.submit = submit
        self.can_submit = can_submit
        self.corners = tracker.corners
        self.diameter = tracker.diameter
        self.anchor: Anchor | None = None
        self.reference: FlowReference | None = None  # of the last verified frame (flow checks start there)
        self.estimated_at = 0.0  # timestamp of the last estimator check (or of anchoring)
        self.flow_checks = 0  # flow checks since then
        self.pending: Future | None = None
        self.claimed: CheckKind | None = None  # the kind of worker kept for the image asked for
        self.locating: Future | None = None  # of the Verification locating the object in the background
        self.located: Verification | None = None  # found there, waiting for a frame with its image
        self.settling: deque[np.ndarray] = deque(maxlen=config.settle_frames)
        self.tracker_in_step = False  # the tracker saw the previous frame (else it starts afresh)
        self.last_T_world_cam: np.ndarray | None = None
        self.previous_T_world_cam: np.ndarray | None = None  # of the frame before the last
        self.was_visible = True
        self.check_now = False  # the device pose jumped: check on this frame (or the next one possible)
        self.pending_before_jump = (
            False  # the pending check saw the world before the jump: its answer is void
        )

    @property
    def tracking(self) -> bool:
        """The object is anchored, or the image tracker can follow it into the next frame."""
        return self.anchor is not None or (self.tracker_in_step and self.tracker.tracking)

    @property
    def searching(self) -> bool:
        """The image tracker searches for the object in the background: its next frames are kept for it."""
        return self.tracker_in_step and self.tracker.searching is not None

    @property
    def searches_in_background(self) -> bool:
        """A frame without a track is answered at once: the object is located in the background (the last
        frame had a device pose), or the image tracker searches there."""
        return (self.locates_in_background and self.last_T_world_cam is not None) or (
            self.tracker_in_step and self.tracker.searches_in_background
        )

    @property
    def locates_in_background(self) -> bool:
        """Objects of frames with a device pose are located on a worker (`locate_in_background`)."""
        return self.config.locate_in_background and self.submit is not None

    def _locates(self, frame: DeviceFrame) -> bool:
        """This frame's object, neither anchored nor tracked by image, is located in the background."""
        return (
            self.locates_in_background
            and frame.T_world_cam is not None
            and not (self.tracker_in_step and self.tracker.tracking)
        )

    @property
    def keyframe_overdue(self) -> bool:
        return self.anchor is None and self.tracker.keyframe_overdue

    def __call__(self, frame: DeviceFrame) -> AnchorResult:
        t0 = time.perf_counter()
        if frame.T_world_cam is None:  # nothing to compose an anchor with: the image tracker alone
            self.anchor, self.pending = None, None
            self.last_T_world_cam = self.previous_T_world_cam = None
            self.settling.clear()
            return self._track(frame, t0)
        if self._device_jumped(frame.T_world_cam):
            self.check_now = True
            self.pending_before_jump = self.pending is not None
        self.previous_T_world_cam, self.last_T_world_cam = self.last_T_world_cam, frame.T_world_cam
        if self.pending is not None and self.pending.done() and self.pending_before_jump:
            self.pending, self.pending_before_jump = None, False
        if self.pending is not None and self.pending.done():
            verification, self.pending = self.pending.result(), None
            outcome, track = self._apply(verification)
            if track is not None:  # moved: the tracker started on the verified frame and follows from there
                return self._track(frame, t0, outcome)
            result = self._anchored(frame, t0) if self.anchor else self._track(frame, t0)
            result.verification = outcome
            return result
        return self._anchored(frame, t0) if self.anchor else self._track(frame, t0)

    # ------------------------------------------------------------------------------------------

    def _device_jumped(self, T_world_cam: np.ndarray) -> bool:
        """The device pose left its constant-velocity course by more than a hand can in one frame: a VIO
        relocalization (or a fast, jerky move, where VIO slips)."""
        if self.last_T_world_cam is None or self.previous_T_world_cam is None:
            return False
        step = geometry.inverse(self.previous_T_world_cam) @ self.last_T_world_cam
        rot, trans = pose_change(T_world_cam, self.last_T_world_cam @ step)
        return rot > self.config.jump_deg or trans > self.config.jump_m

    def _anchored(self, frame: DeviceFrame, t0: float) -> AnchorResult:
        c, anchor = self.config, self.anchor
        T_cam_obj = geometry.inverse(frame.T_world_cam) @ anchor.T_world_obj
        visible = visible_share(frame.K, T_cam_obj, self.corners, frame.image_size) >= c.min_visible
        age = frame.timestamp - anchor.verified_at
        since_check = frame.timestamp - (
            anchor.verified_at if anchor.checked_at is None else anchor.checked_at
        )
        due = visible and (self.check_now or not self.was_visible or since_check >= c.verify_interval_s)
        self.was_visible = visible
        timings = StageTimings()
        outcome = None
        needs_image = False
        kinds = self._check_kinds(T_cam_obj, frame.timestamp) if due and self.pending is None else ()
        if kinds and frame.load_image is None:
            self.claimed = next((kind for kind in kinds if self.can_submit(kind)), None)
            needs_image = self.claimed is not None
            self.check_now = True  # on the next frame that carries its image
        elif kinds:
            self.check_now = False
            if self.submit is None:
                job = self._verification_job(frame, T_cam_obj, kinds[0])
                verification = job()
                timings.add(verification.timings_ms)
                outcome, track = self._apply(verification)
                if track is not None:
                    return self._result_of_track(frame, track, t0, timings, outcome)
                if self.anchor is None:  # dropped: the tracker searches from the next frame on
                    timings.total = (time.perf_counter() - t0) * 1000
                    return AnchorResult(None, None, None, 0.0, 0, None, timings, outcome)
                anchor = self.anchor
                T_cam_obj = geometry.inverse(frame.T_world_cam) @ anchor.T_world_obj
                age = frame.timestamp - anchor.verified_at
            else:
                if self.claimed in kinds:  # the kind of worker kept for this image first
                    kinds = (self.claimed, *(kind for kind in kinds if kind != self.claimed))
                claimed, self.claimed = self.claimed, None
                for kind in kinds:
                    # an image in hand that no claim asked for claims its place now, to compete for the
                    # places of the streams that ask for images (else only a free worker would take it)
                    if kind != claimed and not self.can_submit(kind):
                        continue
                    self.pending = self.submit(self._verification_job(frame, T_cam_obj, kind), kind)
                    if self.pending is not None:
                        break
                self.check_now = self.pending is None  # every worker busy: the next frame
        recent = anchor.failures == 0 and age <= 2 * c.verify_interval_s
        confidence = inlier_confidence(anchor.inliers, c.min_anchor_inliers) * 0.5 ** (
            max(age, 0.0) / c.confidence_half_life_s
        )
        timings.total = (time.perf_counter() - t0) * 1000
        return AnchorResult(
            T_cam_obj,
            anchor.T_world_obj.copy(),
            PoseSource.ANCHORED if recent else PoseSource.PREDICTED,
            confidence,
            anchor.inliers,
            geometry.box_from_projection(frame.K, T_cam_obj, self.corners),
            timings,
            outcome,
            needs_image=needs_image,
        )

    def _check_kinds(self, T_cam_obj: np.ndarray, timestamp: float) -> tuple[CheckKind, ...]:
        """The kinds of check that suit the anchored pose T_cam_obj now, the preferred first."""
        c = self.config
        by_flow = (
            c.flow_checks
            and self.reference is not None
            and geometry.rotation_angle_deg(T_cam_obj[:3, :3], self.reference.T_cam_obj[:3, :3])
            < c.max_flow_check_deg
        )
        if not by_flow:
            return (CheckKind.ESTIMATE,)
        if (
            self.flow_checks >= c.estimate_every - 1
            and timestamp - self.estimated_at >= c.estimate_interval_s
        ):
            # the estimator's safety net, or a flow check while every estimator worker is busy (under load)
            return CheckKind.ESTIMATE, CheckKind.FLOW
        return (CheckKind.FLOW,)

    def _verification_job(
        self, frame: DeviceFrame, T_cam_obj: np.ndarray, kind: CheckKind
    ) -> Callable[[], Verification]:
        """The check of the anchored pose T_cam_obj on `frame`: reads the tracker, changes nothing."""
        box = (
            frame.box2d
            if frame.box2d is not None
            else object_crop_box(frame.K, T_cam_obj, self.tracker.bundle.box)
        )
        reference = self.reference if kind == CheckKind.FLOW else None

        def verify() -> Verification:
            t0 = time.perf_counter()
            image = frame.load_image()
            timings = StageTimings(decode=(time.perf_counter() - t0) * 1000)
            if reference is not None:
                t_flow = time.perf_counter()
                check = self.tracker.flow_check(reference, image, frame.K, T_cam_obj)
                timings.flow = (time.perf_counter() - t_flow) * 1000
                if check.T_cam_obj is not None and self._confirms(check.T_cam_obj, T_cam_obj):
                    return Verification(
                        frame.timestamp,
                        frame.T_world_cam,
                        frame.K,
                        image,
                        None,
                        "agree",
                        timings,
                        check.reference,
                    )
            estimate = self.tracker.localizer(image, frame.K, np.asarray(box, float), frame.gravity)
            timings.add(estimate.timings_ms)
            timings.estimate = estimate.timings_ms.total
            decision = self.tracker.arbitrate(T_cam_obj, estimate, frame.K)
            return Verification(
                frame.timestamp,
                frame.T_world_cam,
                frame.K,
                image,
                estimate,
                decision,
                timings,
                self.tracker.estimate_reference(image, estimate),
            )

        return verify

    def _confirms(self, T_flow: np.ndarray, T_cam_obj: np.ndarray) -> bool:
        """A flow check's pose this close to the anchored one confirms it (no refinement needed)."""
        rot, trans = pose_change(T_flow, T_cam_obj)
        return rot <= self.config.confirm_deg and trans <= self.config.confirm_diameters * self.diameter

    def _close(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """Within the distance an agreeing verification may move the anchor (beyond it: moved)."""
        rot, trans = pose_change(T_a, T_b)
        return rot <= self.config.follow_deg and trans <= self.config.follow_diameters * self.diameter

    def _apply(self, verification: Verification) -> tuple[str, TrackResult | None]:
        """Update the anchor from a verification: (outcome, the new track's first result when it moved)."""
        c, anchor, estimate = self.config, self.anchor, verification.estimate
        decision = verification.decision
        if estimate is None:
            self.flow_checks += 1
        else:
            self.estimated_at, self.flow_checks = verification.timestamp, 0
        # none after a check that found nothing (or a move): the next check runs the estimator
        self.reference = verification.reference if decision in ("agree", "tracker") else None
        if decision == "agree" and estimate is not None and self.tracker.strong(estimate):
            T_world_est = verification.T_world_cam @ estimate.T_cam_obj
            if not self._close(T_world_est, anchor.T_world_obj):
                decision = "estimate"
            else:
                rot, trans = pose_change(T_world_est, anchor.T_world_obj)
                if rot > c.recheck_deg or trans > c.recheck_diameters * self.diameter:
                    self.check_now, self.reference = True, None  # by the estimator: it may be picked up
                anchor.T_world_obj = blend_pose(anchor.T_world_obj, T_world_est, c.smoothing)
                anchor.verified_at, anchor.inliers, anchor.failures = (
                    verification.timestamp,
                    estimate.num_inliers,
                    0,
                )
                anchor.checked_at = verification.timestamp
                return "refined", None
        if decision in ("agree", "tracker"):  # the anchored pose is supported (by flow, or a weak estimate)
            anchor.verified_at, anchor.checked_at, anchor.failures = (
                verification.timestamp,
                verification.timestamp,
                0,
            )
            return "kept", None
        if decision == "estimate":
            self.anchor, self.reference = None, None
            self.settling.clear()
            track = self.tracker.start(verification.image, verification.K, estimate)
            self.tracker_in_step = track.success
            if track.success:
                self.settling.append(verification.T_world_cam @ track.T_cam_obj)
            return "moved", track
        anchor.failures += 1
        anchor.checked_at = verification.timestamp
        if anchor.failures < c.max_failed_verifications:
            return "failed", None
        self.anchor, self.reference, self.tracker_in_step = None, None, False
        self.settling.clear()
        return "dropped", None

    def _track(self, frame: DeviceFrame, t0: float, outcome: str | None = None) -> AnchorResult:
        if self._locates(frame):
            return self._locate(frame, t0, outcome)
        if frame.load_image is None:  # nothing to track on: no pose until the client sends images again
            self.tracker_in_step = False
            self.settling.clear()
            timings = StageTimings(total=(time.perf_counter() - t0) * 1000)
            return AnchorResult(None, None, None, 0.0, 0, None, timings, outcome, needs_image=True)
        if not self.tracker_in_step:
            self.tracker.reset()
        t_decode = time.perf_counter()
        image = frame.load_image()
        decode_ms = (time.perf_counter() - t_decode) * 1000
        # a track lost on this frame is searched for in the background from the next one, when it locates
        search = not (self.locates_in_background and frame.T_world_cam is not None)
        track = self.tracker(
            image,
            frame.K,
            frame.box2d,
            frame.gravity,
            estimate=frame.estimate,
            scan_all=frame.scan_all,
            search=search,
        )
        self.tracker_in_step = True
        timings = StageTimings(decode=decode_ms)
        self._settle(frame, track)
        return self._result_of_track(frame, track, t0, timings, outcome)

    def _locate(self, frame: DeviceFrame, t0: float, outcome: str | None) -> AnchorResult:
        """A frame while the object is located in the background (`AnchorConfig.locate_in_background`):
        answered at once without a pose, and asks for its image while a location runs or waits (the frame
        that brings it starts the track found) or a worker is kept for it."""
        if self.locating is not None and self.locating.done():
            self.located, self.locating = located_of(self.locating), None
        if self.located is not None and frame.load_image is not None:
            located, self.located = self.located, None
            track = self.tracker.start(located.image, located.K, located.estimate)
            self.settling.clear()
            if track.success:  # followed by flow from the located frame to this one
                self.tracker_in_step = True
                self.settling.append(located.T_world_cam @ track.T_cam_obj)
                return self._track(frame, t0, outcome)
        if self.locating is None and self.located is None and frame.estimate:
            self._submit_location(frame)
        waiting = self.locating is not None or self.located is not None
        timings = StageTimings(total=(time.perf_counter() - t0) * 1000)
        needs_image = waiting or self.claimed == CheckKind.LOCATE
        return AnchorResult(None, None, None, 0.0, 0, None, timings, outcome, needs_image=needs_image)

    def _submit_location(self, frame: DeviceFrame) -> None:
        """Locate the object on this frame on a worker, if one has room; a frame without its image keeps a
        worker for the next one (`can_submit`), which it asks for."""
        if frame.load_image is None:
            self.claimed = CheckKind.LOCATE if self.can_submit(CheckKind.LOCATE) else None
            return
        self.claimed = None
        search = self.tracker.search_job(frame.K, frame.box2d, frame.gravity, frame.scan_all)
        if search is None or not self.can_submit(CheckKind.LOCATE):  # nothing to search, or no room
            return

        def locate() -> Verification:
            t_decode = time.perf_counter()
            image = frame.load_image()
            timings = StageTimings(decode=(time.perf_counter() - t_decode) * 1000)
            estimate = search(image)
            if estimate is not None:
                timings.add(estimate.timings_ms)
                timings.estimate = estimate.timings_ms.total
            decision = "estimate" if self.tracker.strong(estimate) else "unsupported"
            return Verification(
                frame.timestamp, frame.T_world_cam, frame.K, image, estimate, decision, timings, None
            )

        self.locating = self.submit(locate, CheckKind.LOCATE)

    def _settle(self, frame: DeviceFrame, track: TrackResult) -> None:
        """Anchor the object once `settle_frames` tracked poses in a row agree in the world."""
        c = self.config
        if not track.success or track.num_inliers < c.min_anchor_inliers or frame.T_world_cam is None:
            self.settling.clear()
            return
        T_world_obj = frame.T_world_cam @ track.T_cam_obj
        self.settling.append(T_world_obj)
        still = all(
            rot <= c.settle_deg and trans <= c.settle_diameters * self.diameter
            for rot, trans in (pose_change(T, T_world_obj) for T in self.settling)
        )
        if len(self.settling) == c.settle_frames and still:
            self.anchor = Anchor(T_world_obj.copy(), frame.timestamp, track.num_inliers)
            self.reference, self.estimated_at = self.tracker.flow_reference(), frame.timestamp
            self.flow_checks = 0
            self.tracker.reset()  # anchored frames skip the tracker: it starts afresh when needed again
            self.tracker_in_step, self.check_now = False, False
            self.was_visible = True
            self.settling.clear()

    def _result_of_track(
        self, frame: DeviceFrame, track: TrackResult, t0: float, timings: StageTimings, outcome: str | None
    ) -> AnchorResult:
        timings.add(track.timings_ms)
        timings.total = (time.perf_counter() - t0) * 1000
        unanchored = self.anchor is None  # the image tracker goes on (or settles) with the next frame's image
        if not track.success:
            return AnchorResult(None, None, None, 0.0, 0, track.box, timings, outcome, track, unanchored)
        source = PoseSource.ESTIMATED if track.state == TrackState.ESTIMATED else PoseSource.TRACKED
        return AnchorResult(
            track.T_cam_obj,
            None if frame.T_world_cam is None else frame.T_world_cam @ track.T_cam_obj,
            source,
            inlier_confidence(track.num_inliers, self.config.min_anchor_inliers),
            track.num_inliers,
            track.box,
            timings,
            outcome,
            track,
            unanchored,
        )
