"""The tracker trusts evidence, not itself: arbitration between tracked and estimated poses, the health check,
recovery from a wrong pose, and points on the background kept out of a still camera's track."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from onepose.core import geometry
from onepose.core.timings import StageTimings
from onepose.localization.localizer import LocalizationResult, Localizer, LocalizeStatus
from onepose.localization.matchers import Correspondences
from onepose.synthetic.cameras import camera_matrix
from onepose.synthetic.render import load_mask
from onepose.tracking.tracker import (
    TrackedPoints,
    Tracker,
    TrackerConfig,
    TrackState,
    pose_change,
    pose_support,
)
from tests.helpers.tracking_case import TrackingCase, tracking_case


def _turn(deg: float, axis: int = 2) -> np.ndarray:
    """Rotation about an object axis through its centre (right-multiplies an object-to-camera pose)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.radians(deg) * np.eye(3)[axis])[0]
    return T


def test_pose_support_counts_the_matches_and_the_area_a_pose_explains():
    rng = np.random.default_rng(0)
    K = camera_matrix((640, 480), 60.0)
    T = np.eye(4)
    T[:3, 3] = [0, 0, 0.6]
    xyz = rng.uniform(-0.08, 0.08, (300, 3))
    uv = geometry.project(K, T, xyz)[0] + rng.normal(0, 0.5, (300, 2))
    uv[200:] = rng.uniform(200, 440, (100, 2))  # a third of the matches are wrong
    box = geometry.box_from_projection(K, T, xyz)
    right = pose_support(T @ _turn(2.0), uv, xyz, K, box, 3.0, 8)  # 2 deg off: refined back onto its matches
    assert right.inliers >= 190 and right.cells >= 40
    assert pose_change(right.T_cam_obj, T)[0] < 0.5
    wrong = pose_support(T @ _turn(40.0), uv, xyz, K, box, 3.0, 8)  # refinement stays in its own basin
    assert wrong.inliers < 40 and wrong.cells < right.cells / 2
    assert pose_change(wrong.T_cam_obj, T)[0] > 20


@pytest.fixture(scope="module")
def orbit() -> TrackingCase:
    return tracking_case("orbit")


@pytest.fixture(scope="module")
def held() -> TrackingCase:
    return tracking_case("held")


def test_arbitration_prefers_the_pose_the_frame_supports(orbit):
    video, i = orbit.video, 5
    tracker = Tracker(orbit.bundle)
    image, K, gt = video.load_image(i), video.K[i], video.T_cam_obj[i]
    estimate = tracker.localizer(image, K, video.boxes2d[i])
    assert estimate.success and pose_change(estimate.T_cam_obj, gt)[0] < 3
    # a wrong tracker, a right estimate: the estimate wins, however far it jumps
    assert tracker.arbitrate(gt @ _turn(60), estimate, K) == "estimate"
    assert tracker.arbitrate(gt @ _turn(25, 0), estimate, K) == "estimate"
    # a right tracker (a little off, as tracking drifts), a right estimate: a keyframe of the track
    assert tracker.arbitrate(gt @ _turn(4), estimate, K) == "agree"
    # a right tracker, a wrong estimate that its own matches do not support: the tracker stays
    wrong = replace(estimate, T_cam_obj=gt @ _turn(45))
    assert tracker.arbitrate(gt, wrong, K) == "tracker"
    # ... and a second such estimate that agrees with the first does not win against a supported tracker
    tracker.rejected = (tracker.frame_index - 3, wrong.T_cam_obj)
    assert tracker.arbitrate(gt, wrong, K) == "tracker"
    # an estimate that found nothing: the health check drops a tracked pose that nothing supports
    blank = tracker.localizer(np.zeros_like(image), K, video.boxes2d[i])
    assert tracker.arbitrate(gt, blank, K) == "unsupported"


def _split_estimate(tracker: Tracker, K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray, a: int, b: int):
    """An estimate at T_b whose matches are `a` bundle points where T_a puts them and `b` where T_b does."""
    ids = np.arange(a + b)
    xyz = tracker.bundle.points3d[ids]
    uv = np.concatenate([geometry.project(K, T_a, xyz[:a])[0], geometry.project(K, T_b, xyz[a:])[0]])
    box = geometry.square_box(np.concatenate([uv.min(0) - 20, uv.max(0) + 20]))
    inliers = np.arange(a + b) >= a
    corr = Correspondences(ids, ids, np.ones(a + b, np.float32))
    return LocalizationResult(
        T_b, LocalizeStatus.OK, a + b, a + b, b, 0.5, box, StageTimings(), corr, uv, inliers
    )


def test_agreeing_estimates_win_a_close_contest_but_not_a_clear_one(orbit):
    video, i = orbit.video, 5
    tracker = Tracker(orbit.bundle)
    K, T_a = video.K[i], video.T_cam_obj[i]
    T_b = T_a @ _turn(90)
    close = _split_estimate(tracker, K, T_a, T_b, 55, 45)
    assert tracker.arbitrate(T_a, close, K) == "tracker"  # one estimate with less support does not win
    tracker.rejected = (tracker.frame_index - 3, T_b @ _turn(3))  # three frames ago, 3 deg away
    assert tracker.arbitrate(T_a, close, K) == "estimate"  # a second one that agrees with it does
    clear = _split_estimate(tracker, K, T_a, T_b, 80, 30)
    assert tracker.arbitrate(T_a, clear, K) == "tracker"  # not against a tracker it cannot match
    tracker.rejected = (tracker.frame_index - 40, T_b)
    assert tracker.arbitrate(T_a, close, K) == "tracker"  # nor with an estimate from long ago


def inject_wrong_pose(tracker: Tracker, deg: float) -> np.ndarray:
    """Make the running track wrong and self-consistent, as a drifted online map would: the pose turned by
    `deg` about the object's centre, and every followed 3D point turned with it, so that the wrong pose
    explains the flow of every following frame exactly. Returns the wrong pose."""
    T_wrong = tracker.T_cam_obj @ _turn(deg)
    known = tracker.points.point_ids >= 0
    points = tracker.points.select(known)
    xyz = geometry.transform(np.linalg.inv(T_wrong) @ tracker.T_cam_obj, tracker.xyz(points.point_ids))
    P = len(tracker.bundle.points3d)
    tracker.online_xyz = xyz
    tracker.points = TrackedPoints(points.uv, P + np.arange(len(xyz)), points.origin_uv)
    tracker.keyframes.clear()
    tracker.T_cam_obj = T_wrong
    tracker.frames_since_keyframe = 0  # the worst moment: a keyframe was just made
    return T_wrong


@pytest.mark.parametrize("motion", ["orbit", "held"])
def test_tracker_recovers_from_an_injected_wrong_pose_within_15_frames(motion):
    case = tracking_case(motion)
    video = case.video
    tracker = Tracker(case.bundle)
    for i in range(3):
        assert tracker(video.load_image(i), video.K[i]).success
    inject_wrong_pose(tracker, 60.0)
    errors, states = [], []
    for i in range(3, 18):  # before the orbit video's occluder
        result = tracker(video.load_image(i), video.K[i])
        states.append(result.state)
        errors.append(pose_change(result.T_cam_obj, video.T_cam_obj[i])[0] if result.success else None)
    right = [e is not None and e < 5 for e in errors]
    assert any(right), (errors, states)
    first = right.index(True)
    wrong_after = [
        e for e, s in zip(errors[first:], states[first:], strict=True) if s == "tracked" and e > 10
    ]
    assert not wrong_after, (errors, states)


def test_wrong_estimates_do_not_take_over_a_right_track(orbit):
    """The estimator returns a pose 45 deg off at every keyframe (its matches are the real ones): the tracker
    keeps its own pose, and tries the estimator again sooner."""
    video = orbit.video
    calls = []

    class WrongAfterTheFirst(Localizer):
        def __call__(self, image, K, box=None, gravity=None):
            result = super().__call__(image, K, box, gravity)
            calls.append(result.success)
            if len(calls) > 1 and result.success:
                result = replace(result, T_cam_obj=result.T_cam_obj @ _turn(45))
            return result

    tracker = Tracker(orbit.bundle, localizer=WrongAfterTheFirst(orbit.bundle))
    results = [tracker(video.load_image(i), video.K[i]) for i in range(18)]
    errors = [pose_change(r.T_cam_obj, video.T_cam_obj[i])[0] for i, r in enumerate(results)]
    assert all(r.success for r in results) and max(errors) < 5, errors
    assert len(calls) >= 4, "the estimator should have been asked again and again"
    assert sum(r.keyframe for r in results) >= 3


def test_weak_estimates_add_no_points_to_the_online_map(orbit):
    """Points triangulated between keyframes carry the keyframes' pose errors and soon outnumber the scanned
    map's points that could correct them (a track then drifts with them): keyframes whose estimates kept fewer
    than min_triangulation_inliers inliers extend no online map, although they still keep the track."""
    video = orbit.video

    class Weak(Localizer):
        def __call__(self, image, K, box=None, gravity=None):
            result = super().__call__(image, K, box, gravity)
            if not result.success:
                return result
            inliers = result.inliers.copy()
            inliers[np.flatnonzero(inliers)[20:]] = False
            return replace(result, inliers=inliers, num_inliers=int(inliers.sum()))

    def track(localizer: Localizer) -> tuple[Tracker, list]:
        tracker = Tracker(orbit.bundle, localizer=localizer)
        return tracker, [tracker(video.load_image(i), video.K[i]) for i in range(15)]

    strong, _ = track(Localizer(orbit.bundle))
    assert len(strong.online_xyz) > 0
    weak, results = track(Weak(orbit.bundle))
    assert sum(r.keyframe for r in results) >= 2 and all(r.success for r in results)
    assert len(weak.online_xyz) == 0


def _off_object_share(tracker: Tracker, mask: np.ndarray) -> float:
    """Share of the followed 3D points (those that enter PnP) that lie off the object's pixels."""
    known = tracker.points.point_ids >= 0
    if not known.any():
        return 0.0
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    uv = tracker.points.uv[known].round().astype(int)
    h, w = mask.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    on = np.zeros(len(uv), bool)
    on[inside] = grown[uv[inside, 1], uv[inside, 0]]
    return float(1 - on.mean())


def test_still_camera_track_keeps_background_points_out(held):
    """A still camera, the object turned and carried: the followed points stay on the object and the tracked
    poses stay right."""
    video = held.video
    tracker = Tracker(held.bundle)
    shares, errors = [], []
    for i in range(len(video)):
        result = tracker(video.load_image(i), video.K[i])
        if result.state == TrackState.TRACKED:
            shares.append(_off_object_share(tracker, load_mask(video, i)))
            errors.append(pose_change(result.T_cam_obj, video.T_cam_obj[i])[0])
    assert len(shares) >= 0.5 * len(video)
    assert np.percentile(shares, 90) < 0.1, shares
    assert max(errors) < 10, errors


def _track_with_background_candidates(
    case: TrackingCase, config: TrackerConfig, frames: int
) -> tuple[int, int]:
    """Seed 40 candidate points on the background (static corners far from the object) after the first
    frame, follow `frames` more frames; returns (seeded points still followed, frames tracked)."""
    video = case.video
    tracker = Tracker(case.bundle, config=config)
    assert tracker(video.load_image(0), video.K[0]).state == TrackState.ESTIMATED
    gray = cv2.cvtColor(video.load_image(0), cv2.COLOR_RGB2GRAY)
    mask = np.full(gray.shape, 255, np.uint8)
    x0, y0, x1, y1 = geometry.box_from_projection(video.K[0], video.T_cam_obj[0], video.box.corners())
    grow = 0.3 * max(x1 - x0, y1 - y0)
    mask[max(0, int(y0 - grow)) : int(y1 + grow), max(0, int(x0 - grow)) : int(x1 + grow)] = 0
    seeded = cv2.goodFeaturesToTrack(gray, 40, 0.01, 10, mask=mask).reshape(-1, 2).astype(np.float32)
    points = tracker.points
    tracker.points = TrackedPoints(
        np.concatenate([points.uv, seeded]),
        np.concatenate([points.point_ids, np.full(len(seeded), -1)]),
        np.concatenate([points.origin_uv, seeded]),
    )
    tracked = sum(
        tracker(video.load_image(i), video.K[i]).state == TrackState.TRACKED for i in range(1, frames + 1)
    )
    origin = tracker.points.origin_uv
    kept = sum(bool(np.any(np.all(origin == p, axis=1))) for p in seeded)
    return kept, tracked


def test_points_that_move_with_the_still_background_leave_the_track(held):
    """Background points inside the box would stay candidates forever (optical flow follows a still
    background perfectly) and be triangulated into the object; the background's motion model removes them
    once the object has moved against it. Turned off, they stay: the test tells the two apart."""
    no_keyframe = TrackerConfig(keyframe_interval=100, refresh_below_inliers=0)  # which would drop them too
    kept, tracked = _track_with_background_candidates(held, no_keyframe, 8)
    assert tracked == 8 and kept <= 4, (kept, tracked)
    kept_off, _ = _track_with_background_candidates(held, replace(no_keyframe, min_object_motion_px=1e9), 8)
    assert kept_off >= 30, kept_off
