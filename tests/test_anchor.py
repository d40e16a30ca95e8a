"""World-anchored tracking (onepose.tracking.anchor) on known poses.

The tracker and estimator are stand-ins that see the true pose in the "image" (or nothing, when the scene
says so): what is tested is the anchor's arithmetic and decisions, not the vision. The real tracker runs on
rendered AR sessions in tests/services/test_services.py (streams through the localizer) and
bench/ar_session.py.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from onepose.core.sequence import Box3D
from onepose.core.timings import StageTimings
from onepose.synthetic.cameras import look_at
from onepose.tracking.anchor import (
    AnchorConfig,
    AnchoredTracker,
    CheckKind,
    DeviceFrame,
    PoseSource,
    blend_pose,
)
from onepose.tracking.tracker import FlowCheck, FlowReference, TrackResult, TrackState, pose_change

FPS = 30.0
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
SIZE = (640, 480)
BOX = Box3D(np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.12]))


@dataclass
class Scene:
    """What a frame shows: the true object-to-camera pose, or nothing the estimator can use."""

    T_cam_obj: np.ndarray
    recognisable: bool = True


@dataclass
class Estimate:
    T_cam_obj: np.ndarray | None
    num_inliers: int
    timings_ms: StageTimings
    crop_box: np.ndarray

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


class StandInLocalizer:
    def __init__(self):
        self.calls = 0

    def __call__(self, scene: Scene, K: np.ndarray, box: np.ndarray, gravity=None) -> Estimate:
        self.calls += 1
        pose = scene.T_cam_obj.copy() if scene.recognisable else None
        return Estimate(pose, 80 if pose is not None else 0, StageTimings(total=100.0), np.asarray(box))


class StandInTracker:
    """The interface AnchoredTracker uses, answering from the scene's true pose. Its flow checks follow the
    object when it is recognisable and near where the checked pose puts it (optical flow's basin)."""

    def __init__(self):
        self.bundle = type("B", (), {"box": BOX})()
        self.corners = BOX.corners()
        self.diameter = float(np.linalg.norm(BOX.max - BOX.min))
        self.localizer = StandInLocalizer()
        self.frames = 0  # frames the flow tracker processed
        self.flow_checks = 0
        self.fresh = True  # the next frame starts a track (estimated), as after Tracker.reset

    def strong(self, estimate: Estimate) -> bool:
        return estimate.success and estimate.num_inliers >= 15

    def arbitrate(self, T_tracked: np.ndarray, estimate: Estimate, K: np.ndarray) -> str:
        if not self.strong(estimate):
            return "unsupported"
        rot, trans = pose_change(estimate.T_cam_obj, T_tracked)
        return "agree" if rot <= 10 and trans <= 0.3 * self.diameter else "estimate"

    def reset(self) -> None:
        self.fresh = True

    @property
    def tracking(self) -> bool:
        return not self.fresh

    def search_job(self, K: np.ndarray, box2d, gravity, scan_all=True):
        """The search of a frame: the estimator in a box around the object."""
        self.searches_planned = getattr(self, "searches_planned", 0) + 1
        return lambda scene: self.localizer(scene, K, np.array([0, 0, 10, 10.0]), gravity)

    def _reference(self, T_cam_obj: np.ndarray) -> FlowReference:
        gray, uv, xyz = np.zeros((1, 1), np.uint8), np.zeros((60, 2), np.float32), np.zeros((60, 3))
        return FlowReference(gray, uv, xyz, T_cam_obj.copy())

    def flow_reference(self) -> FlowReference:
        return self._reference(self.last_scene.T_cam_obj)

    def estimate_reference(self, scene: Scene, estimate: Estimate) -> FlowReference | None:
        return self._reference(estimate.T_cam_obj) if self.strong(estimate) else None

    def flow_check(self, reference: FlowReference, scene: Scene, K: np.ndarray, T_cam_obj: np.ndarray):
        self.flow_checks += 1
        rot, trans = pose_change(scene.T_cam_obj, T_cam_obj)
        if scene.recognisable and rot <= 10 and trans <= 0.3 * self.diameter:
            return FlowCheck(scene.T_cam_obj.copy(), 60, self._reference(scene.T_cam_obj))
        return FlowCheck(None, 0, None)

    def _result(self, scene: Scene, state: TrackState) -> TrackResult:
        if not scene.recognisable:
            return TrackResult(None, TrackState.LOST, None, 0, StageTimings(total=1.0))
        return TrackResult(
            scene.T_cam_obj.copy(), state, np.array([0, 0, 10, 10.0]), 60, StageTimings(total=1.0)
        )

    def start(self, scene: Scene, K: np.ndarray, estimate: Estimate) -> TrackResult:
        self.fresh = False
        return self._result(scene, TrackState.ESTIMATED)

    def __call__(
        self, scene: Scene, K: np.ndarray, box2d=None, gravity=None, estimate=True, scan_all=True, search=True
    ) -> TrackResult:
        self.frames += 1
        self.searched = search
        self.last_scene = scene
        state = TrackState.ESTIMATED if self.fresh else TrackState.TRACKED
        self.fresh = not scene.recognisable
        return self._result(scene, state)


def yaw_pose(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def camera_path(n: int, T_world_obj: np.ndarray, deg_per_frame: float = 0.5) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses circling the object's first position at 0.5 m, looking at it."""
    centre = T_world_obj[:3, 3]
    out = []
    for i in range(n):
        a = np.radians(30 + deg_per_frame * i)
        eye = centre + 0.5 * np.array([np.cos(a), np.sin(a), 0.4])
        out.append(np.linalg.inv(look_at(eye, centre)))
    return np.stack(out)


class Session:
    """A stream of DeviceFrames over a scene; counts the frames whose image was loaded."""

    def __init__(self, anchored: AnchoredTracker):
        self.anchored = anchored
        self.loaded: list[int] = []

    def frame(
        self,
        i: int,
        T_world_cam: np.ndarray,
        T_world_obj: np.ndarray,
        recognisable: bool = True,
        with_image: bool = True,
    ):
        scene = Scene(np.linalg.inv(T_world_cam) @ T_world_obj, recognisable)

        def load():
            self.loaded.append(i)
            return scene

        return self.anchored(DeviceFrame(i / FPS, K, SIZE, T_world_cam, load if with_image else None))


W0 = yaw_pose(25.0, (0.8, -0.3, 0.7))


def test_blend_pose_goes_along_the_geodesic():
    A, B = yaw_pose(0, (0, 0, 0)), yaw_pose(40, (1.0, 2.0, 0))
    np.testing.assert_allclose(blend_pose(A, B, 0.0), A, atol=1e-12)
    np.testing.assert_allclose(blend_pose(A, B, 1.0), B, atol=1e-12)
    np.testing.assert_allclose(blend_pose(A, B, 0.5), yaw_pose(20, (0.5, 1.0, 0)), atol=1e-12)


def test_anchored_frames_compose_the_device_pose_and_load_no_image():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(90, W0)
    results = [session.frame(i, cams[i], W0) for i in range(90)]
    config = AnchorConfig()
    sources = [r.source for r in results]
    assert sources[: config.settle_frames] == [PoseSource.ESTIMATED] + [PoseSource.TRACKED] * 2
    assert all(s == PoseSource.ANCHORED for s in sources[config.settle_frames :])
    for i, r in enumerate(results):
        np.testing.assert_allclose(r.T_cam_obj, np.linalg.inv(cams[i]) @ W0, atol=1e-9)
        np.testing.assert_allclose(r.T_world_obj, W0, atol=1e-9)
    # only the settling frames and the verifications (every 0.5 s = 15 frames) need the image
    verified = [i for i in session.loaded if i >= config.settle_frames]
    assert verified == [i for i in range(90) if i >= 17 and (i - 2) % 15 == 0], verified
    assert len(verified) == 5 and tracker.flow_checks == 4 and tracker.localizer.calls == 1  # the 4th check
    # flow checks confirm the anchor; the estimator's refines it
    assert [results[i].verification for i in verified] == ["kept", "kept", "kept", "refined", "kept"]


def test_frames_sent_without_their_image_stay_anchored_and_ask_for_one_when_a_check_is_due():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(60, W0)
    settle = AnchorConfig().settle_frames
    results = [session.frame(i, cams[i], W0) for i in range(settle)]
    asked = []
    for i in range(settle, 60):  # as an AR client does: the image only when the last result asked for it
        if results[-1].needs_image:
            asked.append(i)
        results.append(session.frame(i, cams[i], W0, with_image=bool(asked) and asked[-1] == i))
    # a check falls due on an image-less frame (0.5 s = 15 frames after the last) and runs on the next one
    assert asked == [18, 34, 50] and session.loaded == [*range(settle), *asked]
    assert tracker.flow_checks == 3 and tracker.localizer.calls == 0
    assert [i for i, r in enumerate(results) if r.needs_image] == [0, 1, 17, 33, 49]  # settling, checks
    for i, r in enumerate(results[settle:], settle):
        assert r.source == PoseSource.ANCHORED
        np.testing.assert_allclose(r.T_cam_obj, np.linalg.inv(cams[i]) @ W0, atol=1e-9)
    assert all(r.verification == "kept" for i, r in enumerate(results) if i in asked)  # by flow


def test_a_due_check_asks_for_an_image_only_while_a_worker_is_free():
    free = [False]
    pool = ManualPool()
    session = Session(AnchoredTracker(StandInTracker(), submit=pool.submit, can_submit=lambda kind: free[0]))
    cams = camera_path(40, W0)
    results = [session.frame(i, cams[i], W0) for i in range(3)]  # anchored on the third
    results += [session.frame(i, cams[i], W0, with_image=False) for i in range(3, 25)]
    assert not any(r.needs_image for r in results[3:])  # due from frame 17 on, but every worker is busy
    free[0] = True
    assert session.frame(25, cams[25], W0, with_image=False).needs_image
    session.frame(26, cams[26], W0)  # the image comes: the check is submitted
    assert len(pool.jobs) == 1 and 26 not in session.loaded  # it loads the image in the worker, not here


def test_a_frame_that_brings_its_image_unasked_claims_a_place_before_its_check():
    """A client that sends every image competes for the places that on-demand clients claim: its due check
    waits for a place (and claims it) instead of taking whatever worker is free at that moment."""
    free, claims = [False], []

    def can_submit(kind: CheckKind) -> bool:
        claims.append(kind)
        return free[0]

    pool = ManualPool()
    session = Session(AnchoredTracker(StandInTracker(), submit=pool.submit, can_submit=can_submit))
    cams = camera_path(40, W0)
    for i in range(25):  # anchored on the third frame, its check due from frame 17 on
        session.frame(i, cams[i], W0)
    assert pool.kinds == [] and claims  # every frame since tried to claim a place, none had one
    claims.clear()
    free[0] = True
    session.frame(25, cams[25], W0)
    assert len(claims) == 1 and pool.kinds == claims  # the place claimed is the one its check took


def test_a_frame_without_its_image_gets_no_pose_before_the_object_is_anchored():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(5, W0)
    first = session.frame(0, cams[0], W0, with_image=False)
    assert first.T_cam_obj is None and first.needs_image and session.loaded == []
    assert tracker.localizer.calls == 0 and tracker.frames == 0
    following = [session.frame(i, cams[i], W0) for i in range(1, 5)]  # the images come: it anchors as usual
    assert [r.source for r in following[:3]] == [PoseSource.ESTIMATED, PoseSource.TRACKED, PoseSource.TRACKED]
    assert [r.needs_image for r in following] == [True, True, False, False]  # anchored on the third


def test_a_moved_object_is_followed_and_anchored_again():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(150, W0)
    W1 = yaw_pose(70.0, (0.95, -0.2, 0.7))  # put down 16 cm away, turned by 45 deg
    moved_at = 40
    results = [session.frame(i, cams[i], W0 if i < moved_at else W1) for i in range(150)]
    moved = next(i for i, r in enumerate(results) if r.verification == "moved")
    assert moved_at <= moved <= moved_at + 15  # found by the next verification (every 0.5 s)
    assert results[moved].source == PoseSource.ESTIMATED
    np.testing.assert_allclose(results[moved].T_world_obj, W1, atol=1e-9)
    # between the move and its detection the anchored pose is the stale one; after it every pose is right
    assert all(pose_change(r.T_world_obj, W0)[1] < 1e-9 for r in results[moved_at:moved])
    for r in results[moved:]:
        np.testing.assert_allclose(r.T_world_obj, W1, atol=1e-9)
    sources = [r.source for r in results[moved + 1 :]]
    settle = AnchorConfig().settle_frames
    assert sources[: settle - 1] == [PoseSource.TRACKED] * (settle - 1)
    assert set(sources[settle - 1 :]) == {PoseSource.ANCHORED}


def test_verification_follows_drift_smoothly():
    """The device's world drifts 2 mm between checks (24 cm/min, far more than VIO): the anchor follows it
    half the way at each check, so it lags by one step after a check and two before the next, no more."""
    step = 0.002
    cams = camera_path(150, W0)

    def drifting_session(config: AnchorConfig) -> tuple[list, np.ndarray]:
        session = Session(AnchoredTracker(StandInTracker(), config))
        results = []
        for i in range(150):
            drift = np.eye(4)
            drift[0, 3] = step * (i // 15)
            # the device reports drifted camera poses: in that world the object seems to shift
            results.append(session.frame(i, drift @ cams[i], drift @ W0))
        errors = [abs(r.T_world_obj[0, 3] - W0[0, 3] - step * (i // 15)) for i, r in enumerate(results)]
        return results, np.array(errors)

    results, errors = drifting_session(AnchorConfig(flow_checks=False))  # every check by the estimator
    refined = [i for i, r in enumerate(results) if r.verification == "refined"]
    assert len(refined) >= 8
    assert errors[refined[2:]].max() <= 1.01 * step
    assert errors[refined[2] :].max() <= 2.01 * step
    # flow checks confirm an anchor off by up to their tolerance, then the estimator follows
    config = AnchorConfig()
    results, errors = drifting_session(config)
    assert "kept" in {r.verification for r in results}
    tolerance = config.recheck_diameters * StandInTracker().diameter
    assert errors.max() <= tolerance + 2.01 * step


def test_a_nudged_object_is_checked_again_at_once():
    """Pushed by 1 cm: more than drift or noise move it between checks, less than a move. The check follows
    it half way and asks for another check on the next frame, which follows on."""
    session = Session(AnchoredTracker(StandInTracker()))
    cams = camera_path(60, W0)
    W1 = W0.copy()
    W1[0, 3] += 0.01
    results = [session.frame(i, cams[i], W0 if i < 40 else W1) for i in range(60)]
    assert results[47].verification == "refined" and results[48].verification == "refined"
    assert abs(results[47].T_world_obj[0, 3] - W0[0, 3] - 0.005) < 1e-9  # half way
    assert abs(results[48].T_world_obj[0, 3] - W0[0, 3] - 0.0075) < 1e-9


@pytest.mark.parametrize(
    "jump", [yaw_pose(3.0, (0.2, 0.0, 0.0)), yaw_pose(2.0, (0.0, 0.04, 0.0))], ids=["20cm", "4cm"]
)
def test_a_device_jump_is_verified_at_once(jump):
    """A VIO relocalization: the reported world jumps (by less than the camera moves in a frame, for the
    4 cm one). The object seems to jump with it and is checked on that frame, not at the next interval."""
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(60, W0, deg_per_frame=3.0)  # a fast sweep: 90 deg/s, 2.6 cm per frame
    results = [
        session.frame(i, cams[i] if i < 25 else jump @ cams[i], W0 if i < 25 else jump @ W0)
        for i in range(60)
    ]
    assert 25 in session.loaded
    assert results[25].verification == "moved"
    np.testing.assert_allclose(results[25].T_world_obj, jump @ W0, atol=1e-9)
    assert [i for i in session.loaded if 3 <= i < 25] == [17]  # the fast but smooth sweep is no jump


def test_out_of_view_predicts_and_checks_again_when_back():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(100, W0)
    away = cams.copy()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("y", 120, degrees=True).as_matrix()
    away[20:80] = cams[20:80] @ turn  # the camera looks elsewhere for 2 s (turning back costs a jump)
    results = [session.frame(i, away[i], W0) for i in range(100)]
    assert not any(20 <= i < 80 for i in session.loaded)  # nothing to check while out of view
    assert results[79].source == PoseSource.PREDICTED
    assert results[79].confidence < results[19].confidence
    assert 80 in session.loaded and results[80].source == PoseSource.ANCHORED


def test_an_occluded_object_stays_predicted_and_a_vanished_one_is_dropped():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(150, W0)
    hidden = range(30, 70)  # 1.3 s behind a hand: three checks fail, the fourth (at frame 77) finds it
    results = [session.frame(i, cams[i], W0, recognisable=i not in hidden) for i in range(150)]
    checks = [(i, r.verification) for i, r in enumerate(results) if r.verification]
    assert [v for i, v in checks if 30 <= i < 80] == ["failed", "failed", "failed", "refined"]
    first_fail = next(i for i, v in checks if v == "failed")
    assert all(results[i].source == PoseSource.PREDICTED for i in range(first_fail, 77))
    assert all(pose_change(results[i].T_world_obj, W0)[1] < 1e-9 for i in range(first_fail, 77))
    assert results[77].source == PoseSource.ANCHORED
    # gone for good: four failed checks, one interval apart, then the tracker searches (and finds nothing)
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    results = [session.frame(i, cams[i], W0, recognisable=i < 10) for i in range(150)]
    checks = [(i, r.verification) for i, r in enumerate(results) if r.verification]
    assert [v for _, v in checks] == ["failed", "failed", "failed", "dropped"]
    assert [i for i, _ in checks] == [17, 32, 47, 62]
    assert all(r.source is None for r in results[62:])


class ManualPool:
    """Runs submitted checks only when told: a check that is still running when something happens."""

    def __init__(self, busy: tuple[CheckKind, ...] = ()):
        self.jobs: list[tuple] = []
        self.busy = busy  # kinds whose workers are all busy: submit refuses them
        self.kinds: list[CheckKind] = []  # of the checks submitted

    def submit(self, job, kind: CheckKind) -> Future | None:
        if kind in self.busy:
            return None
        future = Future()
        self.jobs.append((job, future))
        self.kinds.append(kind)
        return future

    def run(self) -> None:
        for job, future in self.jobs:
            future.set_result(job())
        self.jobs.clear()


def test_a_check_overtaken_by_a_device_jump_is_discarded_and_made_again():
    pool = ManualPool()
    session = Session(AnchoredTracker(StandInTracker(), submit=pool.submit))
    cams = camera_path(40, W0)
    jump = yaw_pose(3.0, (0.2, 0.0, 0.0))
    results = []
    for i in range(40):
        after = i >= 19
        results.append(session.frame(i, jump @ cams[i] if after else cams[i], jump @ W0 if after else W0))
        if i == 20:  # the check submitted at frame 17, before the jump, ends only now
            pool.run()
        elif i > 20:
            pool.run()
    assert 17 in session.loaded and 21 in session.loaded  # the stale check's answer is void: checked again
    moved = next(i for i, r in enumerate(results) if r.verification == "moved")
    assert moved == 22  # the new check's answer arrives with the next frame
    assert not any(r.verification == "refined" for r in results[19:moved])
    np.testing.assert_allclose(results[-1].T_world_obj, jump @ W0, atol=1e-9)


def test_background_verification_never_loads_the_image_on_the_frame():
    with ThreadPoolExecutor(1) as pool:
        tracker = StandInTracker()
        session = Session(AnchoredTracker(tracker, submit=lambda job, kind: pool.submit(job)))
        cams = camera_path(120, W0)
        W1 = yaw_pose(70.0, (0.95, -0.2, 0.7))
        results = []
        for i in range(120):
            results.append(session.frame(i, cams[i], W0 if i < 60 else W1))
            if i % 15 == 3:
                pool.submit(lambda: None).result()  # let a pending check finish before the next frame
    assert tracker.localizer.calls + tracker.flow_checks >= 6
    moved = next(i for i, r in enumerate(results) if r.verification == "moved")
    assert 60 <= moved <= 80
    np.testing.assert_allclose(results[-1].T_world_obj, W1, atol=1e-9)
    assert results[-1].source == PoseSource.ANCHORED


def test_flow_checks_confirm_the_anchor_between_estimator_checks():
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(150, W0)
    results = [session.frame(i, cams[i], W0) for i in range(150)]
    checks = [i for i, r in enumerate(results) if r.verification]
    assert len(checks) == 9 and checks[0] == 17  # every 0.5 s (15 frames, 16 when the clock rounds down)
    assert all(b - a in (15, 16) for a, b in zip(checks, checks[1:], strict=False))
    by_estimator = ["kept"] * 3 + ["refined"]  # flow checks confirm, the estimator refines
    assert [results[i].verification for i in checks] == by_estimator * 2 + ["kept"]
    assert tracker.localizer.calls == 2 and tracker.flow_checks == 7  # the estimator on every 4th
    assert "estimate" in results[checks[3]].timings_ms.measured()
    assert "estimate" not in results[checks[0]].timings_ms.measured()
    # flow_checks=False: the estimator checks every time, and flow never runs
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker, AnchorConfig(flow_checks=False)))
    results = [session.frame(i, cams[i], W0) for i in range(150)]
    assert tracker.localizer.calls == 9 and tracker.flow_checks == 0


def test_checks_go_to_workers_of_their_kind_and_flow_stands_in_while_the_estimator_workers_are_busy():
    """Under load the estimator's safety net gives way to a flow check rather than leaving the anchor
    unchecked; a view the flow cannot follow waits for an estimator worker."""
    pool = ManualPool()
    session = Session(AnchoredTracker(StandInTracker(), submit=pool.submit))
    cams = camera_path(150, W0)
    results = []
    for i in range(150):
        results.append(session.frame(i, cams[i], W0))
        pool.run()
    assert pool.kinds == [CheckKind.FLOW] * 3 + [CheckKind.ESTIMATE] + [CheckKind.FLOW] * 3 + [
        CheckKind.ESTIMATE,
        CheckKind.FLOW,
    ]
    tracker = StandInTracker()
    pool = ManualPool(busy=(CheckKind.ESTIMATE,))
    session = Session(AnchoredTracker(tracker, submit=pool.submit))
    results = []
    for i in range(150):
        results.append(session.frame(i, cams[i], W0))
        pool.run()
    checks = [i for i, r in enumerate(results) if r.verification]
    assert len(checks) == 9 and pool.kinds == [CheckKind.FLOW] * 9 and tracker.localizer.calls == 0
    assert all(results[i].verification == "kept" for i in checks)
    assert all(r.source == PoseSource.ANCHORED for r in results[checks[0] :])
    # a fast sweep: every check needs the estimator, none runs while its workers are busy
    pool = ManualPool(busy=(CheckKind.ESTIMATE,))
    session = Session(AnchoredTracker(StandInTracker(), submit=pool.submit))
    fast = camera_path(75, W0, deg_per_frame=3.0)
    results = []
    for i in range(75):
        results.append(session.frame(i, fast[i], W0))
        pool.run()
    assert pool.kinds == [] and results[-1].source == PoseSource.PREDICTED


def test_a_flow_check_that_fails_runs_the_estimator_on_the_same_frame():
    """Moved by 16 cm and turned: the flow cannot follow the points from where the anchor puts them, so the
    same check asks the estimator, which finds the object where it is now."""
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(60, W0)
    W1 = yaw_pose(70.0, (0.95, -0.2, 0.7))
    results = [session.frame(i, cams[i], W0 if i < 20 else W1) for i in range(33)]
    assert results[17].verification == "kept"  # by flow
    assert results[32].verification == "moved"
    np.testing.assert_allclose(results[32].T_world_obj, W1, atol=1e-9)
    assert tracker.flow_checks == 2 and tracker.localizer.calls == 1  # the one at 32 failed: the estimator


def test_a_view_turned_too_far_for_the_flow_is_checked_by_the_estimator():
    """A fast sweep (3 deg a frame): over a check interval the view turns 45 deg, beyond what the flow can
    follow, so each check runs the estimator instead of a flow check that would fail."""
    tracker = StandInTracker()
    session = Session(AnchoredTracker(tracker))
    cams = camera_path(75, W0, deg_per_frame=3.0)
    results = [session.frame(i, cams[i], W0) for i in range(75)]
    checks = [i for i, r in enumerate(results) if r.verification]
    assert len(checks) == 4 and all(results[i].verification == "refined" for i in checks)
    assert tracker.flow_checks == 0 and tracker.localizer.calls == 4


def test_an_object_located_in_the_background_is_answered_at_once_then_anchored_from_the_located_frame():
    """With locate_in_background the frames before the object is found get no pose at once, the image is
    loaded by the location's worker, and the track found starts on the located frame."""
    pool, tracker = ManualPool(), StandInTracker()
    config = AnchorConfig(locate_in_background=True)
    session = Session(AnchoredTracker(tracker, config, submit=pool.submit))
    cams = camera_path(12, W0)
    waiting = [session.frame(i, cams[i], W0) for i in range(3)]
    assert pool.kinds == [CheckKind.LOCATE]  # one location, for the first frame
    assert all(r.T_cam_obj is None and r.needs_image for r in waiting)
    assert session.loaded == [] and tracker.frames == 0 and tracker.localizer.calls == 0
    pool.run()  # located on frame 0
    assert session.loaded == [0]
    results = [session.frame(i, cams[i], W0) for i in range(3, 12)]
    assert results[0].source == PoseSource.TRACKED  # followed by flow from frame 0
    np.testing.assert_allclose(results[0].T_cam_obj, np.linalg.inv(cams[3]) @ W0, atol=1e-9)
    # settled over the located frame and two tracked ones: anchored on the second frame after the location
    assert [r.source for r in results[:3]] == [PoseSource.TRACKED, PoseSource.TRACKED, PoseSource.ANCHORED]
    assert tracker.searched is False  # a track lost would be searched in the background, not on its frame
    assert tracker.localizer.calls == 1 and pool.kinds == [CheckKind.LOCATE]


def test_a_location_that_finds_nothing_is_made_again_on_a_later_frame():
    pool, tracker = ManualPool(), StandInTracker()
    session = Session(AnchoredTracker(tracker, AnchorConfig(locate_in_background=True), submit=pool.submit))
    cams = camera_path(8, W0)
    session.frame(0, cams[0], W0, recognisable=False)
    pool.run()
    assert session.frame(1, cams[1], W0).T_cam_obj is None  # nothing found on frame 0: frame 1 is located
    assert pool.kinds == [CheckKind.LOCATE, CheckKind.LOCATE]
    pool.run()
    assert session.frame(2, cams[2], W0).source == PoseSource.TRACKED


def test_a_location_waits_for_a_place_and_a_frame_without_its_image_asks_for_one_only_with_a_place():
    free = [False]
    pool = ManualPool()
    config = AnchorConfig(locate_in_background=True)
    anchored = AnchoredTracker(StandInTracker(), config, submit=pool.submit, can_submit=lambda kind: free[0])
    session = Session(anchored)
    cams = camera_path(8, W0)
    first = session.frame(0, cams[0], W0)  # every worker busy: nothing submitted, no image asked for
    assert pool.kinds == [] and not first.needs_image and first.T_cam_obj is None
    assert not session.frame(1, cams[1], W0, with_image=False).needs_image
    free[0] = True
    assert session.frame(2, cams[2], W0, with_image=False).needs_image  # a place kept: its image asked for
    session.frame(3, cams[3], W0)
    assert pool.kinds == [CheckKind.LOCATE] and session.loaded == []  # the worker loads frame 3's image
    pool.run()
    assert session.loaded == [3]


def test_frames_without_a_device_pose_are_still_located_on_the_frame():
    pool, tracker = ManualPool(), StandInTracker()
    anchored = AnchoredTracker(tracker, AnchorConfig(locate_in_background=True), submit=pool.submit)
    scene = Scene(np.linalg.inv(camera_path(1, W0)[0]) @ W0)
    first = anchored(DeviceFrame(0.0, K, SIZE, None, lambda: scene))
    assert first.source == PoseSource.ESTIMATED and pool.kinds == [] and tracker.searched is True
