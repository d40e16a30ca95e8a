"""Tracker on rendered video with a known answer: accuracy,
re-initialisation after occlusion and cut, no drift."""

import json
import threading
import time
from concurrent.futures import Future
from dataclasses import replace

import numpy as np
import pytest

from onepose.cli import main
from onepose.core.bundle import save_bundle
from onepose.core.geometry import object_crop_box
from onepose.core.timings import StageTimings
from onepose.evaluation import metrics
from onepose.evaluation.track import jitter, longest_wrong_tracked
from onepose.localization.detection import Detection
from onepose.localization.matchers.base import Correspondences
from onepose.readers import read_scan
from onepose.synthetic.cameras import camera_matrix, orbit_poses
from onepose.synthetic.meshes import make_object
from onepose.synthetic.render import render_sequence
from onepose.tracking.tracker import (
    LostScans,
    PendingKeyframe,
    Tracker,
    TrackerConfig,
    pose_change,
    to_gray,
)
from tests.helpers.tracking_case import tracking_case
from tests.helpers.wait import wait_until


def _rotation(deg: float, axis: int = 1) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    T = np.eye(4)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def test_pose_change_and_jitter_known_values():
    T = np.eye(4)
    T[:3, 3] = [0, 0, 0.5]
    moved = _rotation(3.0) @ T
    moved[:3, 3] += [0.01, 0, 0]
    rot, trans = pose_change(T, moved)
    assert rot == pytest.approx(3.0, abs=1e-6) and trans == pytest.approx(
        np.linalg.norm(moved[:3, 3] - T[:3, 3])
    )
    gt = np.stack([T, moved, moved])
    assert jitter([T, moved, moved], gt)["deg_p50"] == pytest.approx(0.0, abs=1e-6)
    # a prediction that stands still while the object turns by 3 deg jitters by 3 deg; a break skips the pair
    assert jitter([T, T, None], gt)["deg_p50"] == pytest.approx(3.0, abs=1e-6)
    assert jitter([T, T, None], gt, breaks={1})["pairs"] == 0


def test_longest_wrong_tracked_run_counts_only_consecutive_wrong_tracked_frames():
    states = ["estimated", "tracked", "tracked", "tracked", "estimated", "tracked", "tracked", "lost"]
    errors = np.array([30.0, 12.0, 40.0, 2.0, 50.0, 11.0, 15.0, np.nan])
    # frames 1-2 are a run of 2; the wrong estimated frame 4 breaks nothing but counts not; 5-6 are a run of 2
    assert longest_wrong_tracked(states, errors) == 2
    assert longest_wrong_tracked(states, errors, max_deg=13.0) == 1
    assert longest_wrong_tracked(["tracked"] * 3, np.array([11.0, 12.0, 13.0])) == 3


def test_tracker_follows_video_and_reinitialises_after_occlusion_and_cut():
    case = tracking_case()
    video, events = case.video, case.events
    # a scan budget that pays for every scan: one detector level per lost frame, whatever the machine. On
    # the default budget the next level may wait for what the finest one cost (400 ms here), so when the
    # object comes back depends on the machine's speed (test_a_lost_stream_spends_its_scan_budget_...)
    tracker = Tracker(case.bundle, config=TrackerConfig(lost_scan_ms=1e9))
    results = [tracker(video.load_image(i), video.K[i]) for i in range(len(video))]
    states = [r.state for r in results]
    hidden = {i for i, share in enumerate(events["occluded_share"]) if share >= 1.0}
    cut = events["cut"]
    assert hidden and cut is not None

    assert states.count("tracked") >= 0.5 * len(states), states
    # the occluded object is noticed: no pose while it is fully hidden, for at least one frame
    assert any(states[i] == "lost" for i in hidden), states
    # ... and found again, from the estimator, within 3 frames of reappearing (every level finds it)
    back = max(hidden) + 1
    assert "estimated" in states[back : back + 4], states[back - 2 : back + 6]
    # across the cut the flow cannot follow: the cut frame is re-estimated (or lost), never "tracked"
    assert states[cut] != "tracked", states[cut - 2 : cut + 3]

    t_err, R_err = np.array(
        [metrics.pose_errors(r.T_cam_obj, T) for r, T in zip(results, video.T_cam_obj, strict=True)]
    ).T
    visible = np.array([i not in hidden for i in range(len(video))])
    ok = visible & np.isfinite(t_err)
    assert ok.sum() >= 0.8 * visible.sum()
    assert np.median(t_err[ok]) < 1.0 and np.median(R_err[ok]) < 2.0, (
        np.median(t_err[ok]),
        np.median(R_err[ok]),
    )
    assert metrics.cmdeg_success(t_err[visible], R_err[visible], 5).mean() >= 0.8
    # the tracked frames are accurate too (no drift between keyframes)
    tracked = np.array([s == "tracked" for s in states])
    assert np.percentile(R_err[tracked], 90) < 5.0

    # tracking is cheap because a tracked frame runs optical flow and PnP, not the estimator (which a
    # keyframe that fails to agree may retry): stages that ran, not wall times, which a loaded machine skews
    ran = [set(r.timings_ms.measured()) for r in results]
    assert all({"flow", "pnp"} <= ran[i] for i in range(len(results)) if states[i] == "tracked"), ran
    assert all("estimate" in ran[i] for i in range(len(results)) if states[i] == "estimated"), ran
    flow_only = [
        not {"features", "estimate", "detect"} & ran[i] for i in range(len(results)) if states[i] == "tracked"
    ]
    assert sum(flow_only) >= 0.8 * len(flow_only), ran
    assert any(r.num_map_points > 0 for r in results), "no online map point was triangulated"


def test_tracker_notices_frames_it_cannot_follow():
    """Frames far apart (like LM-O's ~27 deg steps): flow must fail loudly, not drift."""
    case = tracking_case()
    video = case.video
    order = [0, 30, 5, 40, 12, 52, 20, 58]  # large viewpoint jumps between consecutive calls
    tracker = Tracker(case.bundle)
    states = []
    for i in order:
        result = tracker(video.load_image(i), video.K[i])
        states.append(result.state)
        if result.state == "tracked":
            rot, _ = pose_change(result.T_cam_obj, video.T_cam_obj[i])
            assert rot < 5.0, f"frame {i} tracked with a {rot:.1f} deg error"
    assert states.count("estimated") >= len(order) - 2, states


def test_trackers_share_no_state_and_reset_restarts():
    case = tracking_case()
    video = case.video
    a, b = Tracker(case.bundle), Tracker(case.bundle)
    assert a(video.load_image(0), video.K[0]).state == "estimated"
    assert a(video.load_image(1), video.K[1]).state == "tracked"
    assert b(video.load_image(1), video.K[1]).state == "estimated"  # b never saw frame 0
    a.reset()
    assert a.T_cam_obj is None
    assert a(video.load_image(2), video.K[2]).state == "estimated"


def test_constant_velocity_prediction():
    case = tracking_case()
    tracker = Tracker(case.bundle, config=TrackerConfig(max_prediction_frames=2))
    assert tracker.predicted_pose() is None
    T = np.eye(4)
    T[:3, 3] = [0, 0, 0.5]
    tracker.T_cam_obj = T
    assert tracker.predicted_pose() is None  # motion unknown: no prediction, the detector re-initialises
    step = _rotation(2.0)
    step[:3, 3] = [0.01, 0, 0]
    tracker.velocity = step
    np.testing.assert_allclose(tracker.predicted_pose(), step @ T)
    tracker.frames_without_pose = 2  # two frames lost since T: the object moved on for three steps
    np.testing.assert_allclose(tracker.predicted_pose(), step @ step @ step @ T)
    tracker.frames_without_pose = 3
    assert tracker.predicted_pose() is None  # too old: the detector takes over


def test_lost_frame_recovers_in_the_predicted_box_without_the_detector():
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle)
    first = [tracker(video.load_image(i), video.K[i]) for i in range(3)]
    assert [r.state for r in first] == ["estimated", "tracked", "tracked"]
    np.testing.assert_allclose(
        tracker.velocity, video.T_cam_obj[2] @ np.linalg.inv(video.T_cam_obj[1]), atol=0.02
    )
    blank = tracker(np.zeros_like(video.load_image(3)), video.K[3])
    assert blank.state == "lost" and blank.T_cam_obj is None
    back = tracker(video.load_image(4), video.K[4])
    assert back.state == "estimated" and back.detection is None
    assert pose_change(back.T_cam_obj, video.T_cam_obj[4])[0] < 5.0


def test_flow_only_frames_never_run_the_estimator():
    """A stream catching up on its backlog follows the track by flow only: the keyframe check waits for the
    next frame that may estimate, and a frame the flow cannot follow is LOST there without a detector run."""
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle, config=TrackerConfig(keyframe_interval=2, min_keyframe_gap=1))
    calls = []
    estimator = tracker.localizer
    tracker.localizer = lambda *a, **kw: calls.append(1) or estimator(*a, **kw)
    assert tracker(video.load_image(0), video.K[0]).state == "estimated" and len(calls) == 1
    flow_only = [tracker(video.load_image(i), video.K[i], estimate=False) for i in (1, 2, 3)]
    assert [r.state for r in flow_only] == ["tracked"] * 3 and len(calls) == 1
    for r, i in zip(flow_only, (1, 2, 3), strict=True):
        assert pose_change(r.T_cam_obj, video.T_cam_obj[i])[0] < 5.0
    assert tracker(video.load_image(4), video.K[4]).keyframe and len(calls) == 2  # the deferred check
    blank = tracker(np.zeros_like(video.load_image(5)), video.K[5], estimate=False)
    assert blank.state == "lost" and blank.detection is None and len(calls) == 2 and not tracker.tracking
    assert tracker(video.load_image(6), video.K[6]).state == "estimated"


def test_a_flow_check_confirms_the_pose_a_reference_frame_predicts_and_not_a_moved_object():
    """AR checks by flow: the tracked points of frame 2 are followed into frame 6 (the camera turned 10 deg
    about the object), starting where the true pose puts their 3D points; PnP gives that pose back. In the
    same frame with the object moved sideways (the image rolled), the pose where it was is not confirmed."""
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle)
    for i in range(3):
        tracker(video.load_image(i), video.K[i])
    reference = tracker.flow_reference()
    assert reference is not None and len(reference.uv) >= 30
    T_true, image = video.T_cam_obj[6], video.load_image(6)
    check = tracker.flow_check(reference, image, video.K[6], T_true)
    assert check.T_cam_obj is not None and check.inliers >= 0.5 * len(reference.uv)
    t_err, R_err = metrics.pose_errors(check.T_cam_obj, T_true)
    assert t_err < 1.0 and R_err < 2.0, (t_err, R_err)
    assert len(check.reference.uv) == check.inliers  # the next check starts from this frame's inliers
    for shift_px in (60, 120, 200):
        moved = tracker.flow_check(reference, np.roll(image, shift_px, axis=1), video.K[6], T_true)
        assert moved.T_cam_obj is None or pose_change(moved.T_cam_obj, T_true)[1] > 0.04, shift_px
    # an estimate's inliers are a reference too
    box = object_crop_box(video.K[6], T_true, case.bundle.box)
    estimate = tracker.localizer(image, video.K[6], box)
    from_estimate = tracker.estimate_reference(image, estimate)
    assert from_estimate is not None and len(from_estimate.uv) == estimate.num_inliers


def test_client_box_is_used_for_estimation():
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle)
    far_away = np.array(
        [0, 0, 20, 20.0]
    )  # a wrong client box: the estimator looks only there and finds nothing
    assert tracker(video.load_image(0), video.K[0], far_away).state == "lost"
    assert tracker(video.load_image(0), video.K[0], video.boxes2d[0]).state == "estimated"


def test_window_ba_does_not_drift_on_a_static_object(tmp_path):
    """A static camera over many frames (fresh sensor noise each): keyframes + BA keep the pose in place."""
    obj = make_object("box", 1)
    K = camera_matrix((640, 480), 60.0)
    pose = orbit_poses(1, max(0.3, 1.9 * obj.diameter), (35, 35), rings=1, seed=4)[0]
    seq = render_sequence(tmp_path / "static", obj, np.repeat(pose[None], 36, 0), K, seed=5)
    seq = read_scan(tmp_path / "static")
    tracker = Tracker(tracking_case().bundle, config=TrackerConfig(keyframe_interval=5))
    results = [tracker(seq.load_image(i), seq.K[i]) for i in range(len(seq))]
    assert all(r.success for r in results)
    assert sum(r.state == "estimated" for r in results) >= 5  # keyframes kept coming
    assert len(tracker.keyframes) >= 5  # and the BA window holds them
    first = results[0].T_cam_obj
    for r in results:
        rot, trans = pose_change(r.T_cam_obj, pose)
        assert rot < 1.5 and trans < 0.01, (rot, trans)
        rot_first, trans_first = pose_change(r.T_cam_obj, first)
        assert rot_first < 1.0 and trans_first < 0.005, (rot_first, trans_first)


def test_cli_eval_track_uses_no_gt_box(tmp_path, capsys):
    case = tracking_case()
    bundle_path = tmp_path / "object.safetensors"
    save_bundle(case.bundle, bundle_path)
    cut = case.events["cut"]
    args = [
        "eval",
        "--track",
        "--format",
        "scan",
        "--map-seq",
        str(case.root / "scan"),
        "--query-seq",
        str(case.root / "video"),
    ]
    main(
        [
            *args,
            "--query-frames",
            f"{cut - 5}:{cut + 5}",
            "--bundle",
            str(bundle_path),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert "per-frame" in capsys.readouterr().out
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert results["mapping"]["reused"] and results["dataset"]["breaks"] == [5]
    tracking, per_frame = results["runs"]["tracking"], results["runs"]["per-frame"]
    assert tracking["frames"] == per_frame["frames"] == 10
    assert sum(tracking["states"].values()) == pytest.approx(1.0)
    assert tracking["state_per_frame"][5] != "tracked"  # the cut
    assert per_frame["detection_success"] >= 0.8 and per_frame["metrics"]["5cm5deg"] >= 0.8
    assert tracking["metrics"]["5cm5deg"] >= 0.8
    assert (tmp_path / "out" / "results.md").read_text().startswith("| run |")
    with pytest.raises(SystemExit):
        main([*args, "--box", "gt", "--out", str(tmp_path / "x")])


class RecordingDetector:
    """A detector that records the scales of every scan."""

    def __init__(self, detector, scanned: list):
        self.detector, self.scanned, self.levels = detector, scanned, detector.levels

    def __call__(self, image, K, accept=None, scales=None):
        self.scanned.append(scales)
        return self.detector(image, K, accept, scales)


def test_a_lost_stream_scans_one_detector_level_per_frame_and_finds_the_object_again():
    """Without the object, the first lost frame scans every scale, the next ones one level each (the whole
    frame, then the finer windows); after that round the levels come round in turn as the budget allows (a
    budget far above their cost: one on every frame; one below it: none); once the object
    is back it is found within a round, and the next loss starts again with a full scan."""
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle, config=TrackerConfig(lost_scan_ms=1e9))
    scanned: list = []
    levels = tracker.detector.levels
    tracker.detector = RecordingDetector(tracker.detector, scanned)
    assert levels == [(1.0,), (0.5,), (0.25,)]
    noise = np.random.default_rng(0).integers(0, 255, video.load_image(0).shape, dtype=np.uint8)
    lost = [tracker(noise, video.K[0]) for _ in range(6)]
    assert [r.state for r in lost] == ["lost"] * 6 and all(r.detection is not None for r in lost)
    assert scanned == [None, *levels, levels[0], levels[1]]
    starved = Tracker(case.bundle, config=TrackerConfig(lost_scan_ms=1e-6), localizer=tracker.localizer)
    starved.detector = RecordingDetector(starved.detector, scanned)
    assert [starved(noise, video.K[0]).detection is not None for _ in range(6)] == [True] * 4 + [False] * 2
    busy = Tracker(case.bundle, localizer=tracker.localizer)
    busy.detector = RecordingDetector(busy.detector, scanned)
    busy(noise, video.K[0], scan_all=False)  # others wait for the estimator: one scale even at first
    assert scanned[-1] == levels[0]
    back = [tracker(video.load_image(i), video.K[i]).state for i in range(1, 1 + 3)]
    assert "estimated" in back, back
    assert tracker.scans == LostScans()
    full = Tracker(case.bundle, config=TrackerConfig(spread_detection=False), localizer=tracker.localizer)
    full.detector = RecordingDetector(full.detector, scanned)
    assert [full(noise, video.K[0]).detection is not None for _ in range(3)] == [True] * 3
    assert scanned[-3:] == [None] * 3  # every level on every frame


class SlowDetector:
    """A detector that finds nothing and takes `seconds[i]` to scan level i."""

    def __init__(self, levels: list, seconds: list[float], scanned: list):
        self.levels, self.seconds, self.scanned = levels, seconds, scanned

    def __call__(self, image, K, accept=None, scales=None):
        self.scanned.append(scales)
        time.sleep(sum(self.seconds) if scales is None else self.seconds[self.levels.index(scales)])
        return Detection(None, None, 0, 0, StageTimings())


def test_a_lost_stream_spends_its_scan_budget_on_the_levels_in_turn():
    """After the first round each lost frame adds `lost_scan_ms` to the budget and the next level scans once
    the budget pays for a level's mean cost: on 30 ms a frame, with levels of 0, 0 and 150 ms, a scan every
    1-2 frames (the cheap levels never wait for what the slow one costs), the slow level every 5th; the
    levels come round equally often, and a lost frame costs the budget on average."""
    case = tracking_case()
    tracker = Tracker(case.bundle, config=TrackerConfig(lost_scan_ms=30.0))
    levels, scanned = tracker.detector.levels, []
    tracker.detector = SlowDetector(levels, [0.0, 0.0, 0.15], scanned)
    noise = np.random.default_rng(0).integers(0, 255, case.video.load_image(0).shape, dtype=np.uint8)
    results, slow, idle = [], [], []  # frames that scanned the slow level, frames that scanned none
    for frame in range(4 + 80):
        before = len(scanned)
        results.append(tracker(noise, case.video.K[0]))
        slow += [frame] * (len(scanned) > before and scanned[-1] == levels[2])
        idle += [frame] * (len(scanned) == before)
    assert scanned[:4] == [None, *levels] and slow[0] == 3
    counts = [scanned[4:].count(level) for level in levels]
    assert max(counts) - min(counts) <= 1 and 14 <= min(counts), counts
    assert all(b - a in (4, 5, 6) for a, b in zip(slow, slow[1:], strict=False)), slow
    assert all(b - a > 1 for a, b in zip(idle, idle[1:], strict=False)), idle
    # the budget, give or take a scan of the slow level in the window (150 / 80 ms)
    assert 27.0 <= sum(r.timings_ms.total for r in results[4:]) / 80 <= 33.0


class HeldJobs:
    """A `submit` for the tracker whose jobs run only when the test says so (a busy background worker)."""

    def __init__(self, accept: bool = True):
        self.accept = accept
        self.jobs: list[tuple[Future, object]] = []

    def __call__(self, job):
        if not self.accept:
            return None
        future = Future()
        self.jobs.append((future, job))
        return future

    def run(self) -> None:
        for future, job in self.jobs:
            future.set_result(job())
        self.jobs.clear()


def test_a_background_keyframe_check_lets_the_frames_go_on_and_is_checked_on_the_frame_it_is_ready():
    """With a `submit`, the due keyframe estimate runs in the background: its frame and the next ones come
    back tracked by flow, the estimator never runs on a frame, and the first frame after the estimate is
    ready checks the track with it, carried there by flow: a keyframe, accurate, that refreshes the track."""
    case = tracking_case()
    video = case.video
    jobs = HeldJobs()
    tracker = Tracker(case.bundle, config=TrackerConfig(keyframe_interval=2, min_keyframe_gap=1), submit=jobs)
    on_frame = []  # the images the estimator saw
    estimator = tracker.localizer
    assert tracker(video.load_image(0), video.K[0]).state == "estimated"  # no track: found on the frame
    tracker.localizer = lambda image, *a, **kw: on_frame.append(image) or estimator(image, *a, **kw)
    waiting = [tracker(video.load_image(1), video.K[1])]
    assert not jobs.jobs  # not due yet
    waiting += [tracker(video.load_image(i), video.K[i]) for i in (2, 3, 4)]
    assert [r.state for r in waiting] == ["tracked"] * 4 and not any(r.keyframe for r in waiting)
    assert len(jobs.jobs) == 1 and tracker.pending is not None  # asked on frame 2, once
    assert not on_frame and all("estimate" not in r.timings_ms.measured() for r in waiting)
    jobs.run()  # the estimator runs, on frame 2's image
    assert len(on_frame) == 1
    checked = tracker(video.load_image(5), video.K[5])
    assert checked.keyframe and checked.state == "estimated" and tracker.pending is None
    assert len(on_frame) == 1 and "estimate" not in checked.timings_ms.measured()
    rot, trans = pose_change(checked.T_cam_obj, video.T_cam_obj[5])
    assert rot < 2.0 and trans < 0.01, (rot, trans)
    assert tracker.frames_since_keyframe == 0 and len(tracker.keyframes) == 2
    assert tracker(video.load_image(6), video.K[6]).state == "tracked"


def test_a_carried_estimate_keeps_its_matches_on_the_same_frame_and_is_stale_where_they_cannot_follow():
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle)
    image = video.load_image(3)
    gray = to_gray(image)
    estimate = tracker.localizer(
        image, video.K[3], object_crop_box(video.K[3], video.T_cam_obj[3], case.bundle.box)
    )
    assert tracker.strong(estimate)
    pending = PendingKeyframe(None, gray, estimate.T_cam_obj)
    same = tracker._carried(estimate, pending, gray, video.K[3], estimate.T_cam_obj, inliers_only=False)
    assert same.num_inliers == estimate.num_inliers and len(same.correspondences) == len(
        estimate.correspondences
    )
    assert np.abs(same.keypoints_image - estimate.keypoints_image).max() < 0.05
    assert pose_change(same.T_cam_obj, estimate.T_cam_obj)[0] < 0.1
    inliers = tracker._carried(estimate, pending, gray, video.K[3], estimate.T_cam_obj, inliers_only=True)
    assert len(inliers.correspondences) == estimate.num_inliers and inliers.inliers.all()
    blank = np.zeros_like(gray)
    assert (
        tracker._carried(estimate, pending, blank, video.K[3], estimate.T_cam_obj, inliers_only=False) is None
    )


def test_a_busy_background_makes_the_keyframe_check_on_the_frame_once_it_is_overdue():
    """A submit that cannot take the check (every worker busy): the frames go on by flow until the check is
    overdue (twice the keyframe interval), then it is made on the frame, as without a background."""
    case = tracking_case()
    video = case.video
    tracker = Tracker(case.bundle, config=TrackerConfig(keyframe_interval=3), submit=HeldJobs(accept=False))
    results = [tracker(video.load_image(i), video.K[i]) for i in range(8)]
    keyframes = [i for i, r in enumerate(results) if r.keyframe]
    assert keyframes and keyframes[0] == 6, ([r.state for r in results], [r.num_inliers for r in results])


def test_a_background_check_of_a_track_that_was_lost_meanwhile_is_dropped():
    case = tracking_case()
    video = case.video
    jobs = HeldJobs()
    tracker = Tracker(case.bundle, config=TrackerConfig(keyframe_interval=2, min_keyframe_gap=1), submit=jobs)
    for i in range(3):
        tracker(video.load_image(i), video.K[i])
    assert tracker.pending is not None
    lost = tracker(np.zeros_like(video.load_image(3)), video.K[3], estimate=False)
    assert lost.state == "lost" and tracker.pending is None
    jobs.run()
    assert tracker(video.load_image(4), video.K[4]).state == "estimated"  # a new track, not the old check
    assert tracker.pending is None


def test_a_background_keyframe_estimate_that_fails_leaves_the_track_and_asks_again_soon():
    case = tracking_case()
    video = case.video
    config = TrackerConfig(keyframe_interval=2, min_keyframe_gap=1, retry_after_frames=3)
    jobs = HeldJobs()
    tracker = Tracker(case.bundle, config=config, submit=jobs)
    for i in range(3):
        tracker(video.load_image(i), video.K[i])
    ((future, _),) = jobs.jobs
    jobs.jobs.clear()
    future.set_exception(RuntimeError("the estimator failed"))
    after = tracker(video.load_image(3), video.K[3])
    assert after.state == "tracked" and after.keyframe and tracker.pending is None
    assert pose_change(after.T_cam_obj, video.T_cam_obj[3])[0] < 5.0
    assert tracker.next_keyframe == tracker.frames_since_keyframe + 3
    assert not jobs.jobs
    for i in (4, 5, 6):
        tracker(video.load_image(i), video.K[i])
    assert len(jobs.jobs) == 1  # asked again three frames later


def test_a_background_estimate_without_a_pose_whose_matches_contradict_the_track_drops_it():
    """The health check works from the background too: an estimate that found no pose still brings its
    matches, and a tracked pose they do not support is dropped, as it is when the check runs on the frame."""
    case = tracking_case()
    video = case.video
    jobs = HeldJobs()
    tracker = Tracker(case.bundle, config=TrackerConfig(keyframe_interval=2, min_keyframe_gap=1), submit=jobs)
    for i in range(3):
        tracker(video.load_image(i), video.K[i])
    ((future, job),) = jobs.jobs
    jobs.jobs.clear()
    made = job()
    matches = made.correspondences
    wrong = np.random.default_rng(0).permutation(matches.point_ids)  # matched to the wrong 3D points
    future.set_result(
        replace(
            made,
            T_cam_obj=None,
            num_inliers=0,
            inliers=np.zeros(len(matches), bool),
            correspondences=Correspondences(matches.keypoint_ids, wrong, matches.scores),
        )
    )
    checked = tracker(video.load_image(3), video.K[3], estimate=True)
    assert checked.keyframe and checked.state != "tracked", checked.state


def test_a_lost_track_is_searched_in_the_background_and_followed_to_the_frame_where_it_is_found():
    """With a `search`, a stream that loses its object after the first frame is answered at once while the
    search runs: lost (searching), no estimator or detector on its frames. The first frame after the search is
    done starts the track on the searched frame and follows it by flow through the frames received since: an
    accurate pose on that frame, and tracking from there."""
    case = tracking_case()
    video, cut = case.video, case.events["cut"]
    searches = HeldJobs()
    tracker = Tracker(case.bundle, search=searches)
    on_frame = []  # the images the estimator saw
    estimator = tracker.localizer
    assert tracker(video.load_image(0), video.K[0]).state == "estimated"  # the first frame: on the frame
    assert not tracker.searches_in_background and not searches.jobs
    for i in range(1, cut):  # through the occlusion: its searches done at once
        tracker(video.load_image(i), video.K[i])
        searches.run()
    assert tracker.tracking and tracker.searches_in_background
    tracker.localizer = lambda image, *a, **kw: on_frame.append(image) or estimator(image, *a, **kw)
    waiting = [tracker(video.load_image(i), video.K[i]) for i in range(cut, cut + 4)]
    assert [r.state for r in waiting] == ["lost"] * 4 and all(r.searching for r in waiting)
    assert len(searches.jobs) == 1 and not on_frame  # searched once, in the background
    assert all("estimate" not in r.timings_ms.measured() and r.detection is None for r in waiting)
    assert max(r.timings_ms.total for r in waiting) < 50
    searches.run()  # the search starts now, asked on the cut frame: it looks at the newest frame
    assert on_frame and all(np.array_equal(image, video.load_image(cut + 3)) for image in on_frame)
    found = tracker(video.load_image(cut + 4), video.K[cut + 4])
    assert found.state == "estimated" and not found.searching and tracker.searching is None
    rot, trans = pose_change(found.T_cam_obj, video.T_cam_obj[cut + 4])
    assert rot < 2.0 and trans < 0.01, (rot, trans)
    assert tracker.frames_since_keyframe == 1  # the keyframe is the searched frame, one frame back
    assert tracker(video.load_image(cut + 5), video.K[cut + 5]).state == "tracked"


def test_a_frame_too_many_frames_behind_its_search_waits_for_it_and_one_that_finds_nothing_searches_again():
    """A search that waits for a worker keeps only the newest frame, which it looks at when it starts; once it
    runs, the stream's frames wait for it when max_search_frames came after the frame it looks at."""
    case = tracking_case()
    video = case.video
    searches = HeldJobs()
    tracker = Tracker(case.bundle, config=TrackerConfig(max_search_frames=3), search=searches)
    estimator, free = tracker.localizer, threading.Event()
    free.set()
    tracker.localizer = lambda *a, **kw: free.wait(10) and estimator(*a, **kw)
    for i in range(6):  # a track that the flow follows: the stream's searches run in the background
        tracker(video.load_image(i), video.K[i])
    noise = np.random.default_rng(0).integers(0, 255, video.load_image(0).shape, dtype=np.uint8)
    queued = [tracker(noise, video.K[0]) for _ in range(6)]  # the search's frame and five before it starts
    assert all(r.searching for r in queued) and len(searches.jobs) == 1
    assert len(tracker.searching.frames) == 1 and max(r.timings_ms.total for r in queued[1:]) < 50
    ((future, job),) = searches.jobs
    searches.jobs.clear()
    free.clear()  # the search's estimates wait until the test lets them go
    worker = threading.Thread(target=lambda: future.set_result(job()))
    worker.start()
    wait_until(lambda: tracker.searching.started, 10, "the search to start")
    kept = [tracker(noise, video.K[0]) for _ in range(3)]  # three frames after the one searched
    assert all(r.searching for r in kept) and len(tracker.searching.frames) == 4
    behind = []
    waiting = threading.Thread(target=lambda: behind.append(tracker(noise, video.K[0])))
    waiting.start()
    waiting.join(0.3)
    assert waiting.is_alive()  # the fourth frame behind waits for the search
    free.set()  # which finds nothing in the noise
    worker.join(10)
    waiting.join(10)
    (after,) = behind
    assert after.timings_ms.wait >= 250
    assert after.state == "lost" and after.searching and len(searches.jobs) == 1  # a new search, this frame
    ((future, _),) = searches.jobs
    searches.jobs.clear()
    future.set_exception(RuntimeError("the estimator failed"))
    assert tracker(noise, video.K[0]).searching and len(searches.jobs) == 1  # and again


def test_a_search_the_background_cannot_take_is_asked_on_the_next_frame_without_work_on_the_frame():
    case = tracking_case()
    video = case.video
    busy = HeldJobs(accept=False)
    tracker = Tracker(case.bundle, search=busy)
    for i in range(6):
        tracker(video.load_image(i), video.K[i])
    noise = np.random.default_rng(0).integers(0, 255, video.load_image(0).shape, dtype=np.uint8)
    results = [tracker(noise, video.K[0]) for _ in range(3)]
    assert [r.state for r in results] == ["lost"] * 3 and not any(r.searching for r in results)
    assert all(r.detection is None and "estimate" not in r.timings_ms.measured() for r in results)
    assert tracker.scans == LostScans()  # no level went by unscanned
    busy.accept = True
    assert tracker(noise, video.K[0]).searching and len(busy.jobs) == 1


def test_a_stream_whose_frames_the_flow_cannot_follow_searches_on_the_frame():
    """Searches run in the background only where the track they find can be followed to a later frame: not in
    a stream that never tracked (a few frames per second, views that jump), and no longer once a found track
    could not be followed to the frame where it was ready; there each lost frame is searched on the frame."""
    case = tracking_case()
    video = case.video
    searches = HeldJobs()
    tracker = Tracker(case.bundle, search=searches)
    jumps = [tracker(video.load_image(i), video.K[i]) for i in (0, 10, 30)]  # 10-20 frames apart
    assert not searches.jobs and not any(r.searching for r in jumps)
    assert [r.state for r in jumps] == ["estimated"] * 3
    for i in range(31, 37):  # a followed track: now lost frames search in the background
        tracker(video.load_image(i), video.K[i])
    assert tracker.followable
    noise = np.random.default_rng(0).integers(0, 255, video.load_image(0).shape, dtype=np.uint8)
    assert tracker(noise, video.K[0]).searching  # the object gone: searched on this frame's image, nothing
    ((future, _),) = searches.jobs
    searches.jobs.clear()
    found = tracker.localizer(
        video.load_image(5), video.K[5], object_crop_box(video.K[5], video.T_cam_obj[5], case.bundle.box)
    )
    # a search that found the object on a frame the next one cannot be followed from (5 and 37 are far apart)
    object.__setattr__(tracker.searching, "gray", to_gray(video.load_image(5)))
    future.set_result(found)
    assert tracker(video.load_image(37), video.K[37]).state == "estimated"  # lost, and searched on the frame
    assert not tracker.followable and not searches.jobs
