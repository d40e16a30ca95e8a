"""StreamPoses with tracking: one Tracker per stream and object, states in the responses, boxes honoured."""

from __future__ import annotations

import functools
import json
import threading
import time
from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest

from onepose.core.bundle import bundle_to_bytes
from onepose.localization.detection import Detector
from onepose.tracking.tracker import Tracker
from services.client.client import encode_image, sequence_frames
from services.common.api import pb
from services.localizer.service import KEYFRAME_LANE, SEARCH_LANE, EstimateGate, Verifier
from tests.helpers.services import TOKEN, Services, base_config, pose_error_cm, publish_object
from tests.helpers.tracking_case import tracking_case
from tests.helpers.wait import wait_until


def started_services(tmp_path, **config):
    s = Services(base_config("file://" + str(tmp_path / "store"), **config))
    case = tracking_case()
    publish_object(s.mapper_service.store, "obj-t", bundle_to_bytes(case.bundle), case.bundle.box)
    return s, case


@pytest.fixture
def tracking_services(tmp_path):
    s, case = started_services(tmp_path)
    yield s, case
    s.stop()


@pytest.fixture
def checks_on_the_frame(tmp_path):
    """Keyframe checks and searches run on their frame (ONEPOSE_KEYFRAME_WORKERS=0 and _SEARCH_WORKERS=0)."""
    s, case = started_services(tmp_path, keyframe_workers=0, search_workers=0)
    yield s, case
    s.stop()


def stream(
    services,
    frames,
    box_source,
    disable_tracking=False,
    anchoring=pb.ANCHORING_MODE_UNSPECIFIED,
    lockstep=False,
):
    """Lockstep StreamPoses (the next frame is taken from `frames`, which may be lazy, once the previous
    answer came): no frame is skipped. lockstep: whether the stream says so (else it looks live)."""
    turn = threading.Semaphore(1)

    def requests():
        options = pb.LocalizeOptions(matcher="avg-nn", box_source=box_source)
        config = pb.StreamConfig(
            object_ids=["obj-t"],
            options=options,
            disable_tracking=disable_tracking,
            anchoring=anchoring,
            lockstep=lockstep,
        )
        yield pb.StreamPosesRequest(config=config)
        remaining = iter(frames)
        while turn.acquire() and (frame := next(remaining, None)) is not None:
            yield pb.StreamPosesRequest(frame=frame)

    answers = []
    for response in services.client.localizer.StreamPoses(requests(), metadata=services.client.metadata):
        answers.append(response)
        turn.release()
    return answers


def test_stream_tracks_without_boxes(tracking_services):
    services, case = tracking_services
    frames = list(sequence_frames(case.video, with_pose=False, with_box=False))[:16]
    answers = stream(services, frames, pb.BOX_SOURCE_DETECT)
    assert [a.frame_id for a in answers] == [f.frame_id for f in frames]
    states = [a.results[0].track_state for a in answers]
    assert states[0] == pb.TRACK_STATE_ESTIMATED
    assert states.count(pb.TRACK_STATE_TRACKED) >= 10, states
    for a in answers:
        r = a.results[0]
        assert r.status == pb.POSE_STATUS_OK and r.detail in ("tracked", "estimated")
        assert pose_error_cm(r.pose, case.video.T_cam_obj[int(a.frame_id)]) < 3
    # the first frame is found by detection and the estimator; tracked frames by optical flow, without
    # features or detection (the stages that ran, not wall times, which a loaded machine skews)
    assert answers[0].timings.detect_ms > 0 and answers[0].timings.features_ms > 0
    tracked = [a.timings for a, s in zip(answers, states, strict=True) if s == pb.TRACK_STATE_TRACKED]
    assert all(t.flow_ms > 0 and t.detect_ms == 0 for t in tracked), tracked
    assert sum(t.features_ms == 0 for t in tracked) >= 0.8 * len(tracked), tracked
    # the tracker's own stages reach the response (they used to be dropped): every estimated frame made a
    # keyframe, and one whose estimate ran on it (the first) reports the estimator's time. A background
    # keyframe check that is ready within these frames starts its keyframe on a later frame, carried there
    # by flow: its estimator ran on a worker, not on that frame (CI met one)
    estimated = [a.timings for a, s in zip(answers, states, strict=True) if s == pb.TRACK_STATE_ESTIMATED]
    assert all(t.keyframe_ms > 0 for t in estimated), estimated
    on_frame = [t for t in estimated if t.features_ms > 0]
    assert on_frame and on_frame[0] == answers[0].timings, estimated
    assert all(t.estimate_ms > 0 and t.estimate_ms >= t.features_ms for t in on_frame), estimated
    assert all(t.flow_ms > 0 and t.estimate_ms == 0 for t in estimated if t.features_ms == 0), estimated


def test_stream_without_tracking_and_client_boxes(tracking_services):
    services, case = tracking_services
    frames = list(sequence_frames(case.video, with_pose=False, with_box=True))[:3]
    untracked = stream(services, frames, pb.BOX_SOURCE_FRAME, disable_tracking=True)
    assert all(a.results[0].track_state == pb.TRACK_STATE_UNSPECIFIED for a in untracked)
    assert all(a.results[0].status == pb.POSE_STATUS_OK for a in untracked)
    # a tracking stream honours the client's box: a wrong box finds nothing, the right one re-initialises
    # (on its frame: a stream that never tracked searches on the frame)
    wrong = pb.Frame()
    wrong.CopyFrom(frames[0])
    wrong.box.CopyFrom(pb.Box2D(x0=0, y0=0, x1=20, y1=20))
    answers = stream(services, [wrong, frames[1]], pb.BOX_SOURCE_FRAME)
    assert (
        answers[0].results[0].track_state == pb.TRACK_STATE_LOST
        and answers[0].results[0].status == pb.POSE_STATUS_NOT_FOUND
    )
    assert answers[1].results[0].track_state == pb.TRACK_STATE_ESTIMATED


def test_client_cli_streams_a_video_without_boxes(tracking_services, tmp_path, capsys):
    from services.client.__main__ import main

    services, case = tracking_services
    address = [
        "--mapper",
        f"127.0.0.1:{services.mapper.port}",
        "--localizer",
        f"127.0.0.1:{services.localizer.port}",
        "--token",
        TOKEN,
    ]
    main(
        [
            *address,
            "stream",
            str(case.root / "video"),
            "--object-id",
            "obj-t",
            "--box",
            "detect",
            "--lockstep",
            "--out",
            str(tmp_path),
        ]
    )
    poses = json.loads((tmp_path / "poses.json").read_text())
    states = Counter(p["track_state"] for p in poses if "track_state" in p)
    assert states["TRACK_STATE_TRACKED"] >= len(case.video) / 2, states
    printed = capsys.readouterr().out
    assert (
        f"{states['TRACK_STATE_TRACKED']} tracked" in printed
        and f"{states['TRACK_STATE_ESTIMATED']} estimated" in printed
    )


def test_frames_received_while_busy_are_followed_by_flow_not_skipped(tracking_services):
    """A burst of frames (a client that sent while the server was busy): while the track holds, every frame
    of the backlog is followed by optical flow and answered with its pose, none skipped; only the newest
    frame may run the estimator. Latest-frame-wins would answer most of the burst as skipped."""
    services, case = tracking_services
    frames = list(sequence_frames(case.video, with_pose=False, with_box=True))[:9]
    first_answered = threading.Event()

    def requests():
        options = pb.LocalizeOptions(matcher="avg-nn", box_source=pb.BOX_SOURCE_FRAME)
        yield pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-t"], options=options))
        yield pb.StreamPosesRequest(frame=frames[0])
        first_answered.wait(60)
        for frame in frames[1:]:  # at once: they arrive faster than the server follows them
            yield pb.StreamPosesRequest(frame=frame)

    answers = []
    for response in services.client.localizer.StreamPoses(requests(), metadata=services.client.metadata):
        answers.append(response)
        first_answered.set()
    assert [a.frame_id for a in answers] == [f.frame_id for f in frames]
    assert all(a.status == pb.POSE_STATUS_OK for a in answers), [a.status for a in answers]
    for a in answers:
        assert pose_error_cm(a.results[0].pose, case.video.T_cam_obj[int(a.frame_id)]) < 3
    tracked = [a for a in answers[1:] if a.results[0].track_state == pb.TRACK_STATE_TRACKED]
    assert len(tracked) >= 7 and all(a.timings.features_ms == 0 for a in tracked[:-1])


def hold_the_estimator(services, seconds: float) -> None:
    """Another caller takes the localizer's only estimator slot for `seconds`; returns once it holds it."""
    held = threading.Event()

    def hold() -> None:
        with services.localizer_service.engines.gate.slot():
            held.set()
            time.sleep(seconds)

    threading.Thread(target=hold, daemon=True).start()
    assert held.wait(10)


def held_after_the_first(services, frames, seconds: float, gap_s: float = 0.0) -> Iterator:
    """The frames, lazily for `stream`: the first one is estimated; from the second one on another caller
    holds the estimator for `seconds`. gap_s: a pause before each frame (the client's pace)."""
    for n, frame in enumerate(frames):
        if n == 1:
            hold_the_estimator(services, seconds)
        time.sleep(gap_s)
        yield frame


def test_running_tracks_defer_their_check_while_the_estimator_is_busy(checks_on_the_frame):
    """Checks on the frame: while another caller holds every estimator slot, a running track is not queued
    behind it for its routine keyframe check (every 10 frames): frames keep coming back tracked by flow alone
    until the check is overdue (20 frames, or too few inliers left); only then does a frame wait for the
    slot."""
    services, case = checks_on_the_frame
    frames = list(sequence_frames(case.video, with_pose=False, with_box=True))[:30]
    answers = stream(services, held_after_the_first(services, frames, 3.0), pb.BOX_SOURCE_FRAME)
    assert len(answers) == len(frames) and answers[0].results[0].track_state == pb.TRACK_STATE_ESTIMATED
    first_wait = next(n for n, a in enumerate(answers) if a.timings.wait_ms > 100)  # for the holder
    # the routine check of frame 10 was deferred: the frames before the first wait came back by flow alone
    assert first_wait > 12, [a.results[0].num_inliers for a in answers[:first_wait]]
    before = answers[1:first_wait]
    assert all(a.results[0].track_state == pb.TRACK_STATE_TRACKED for a in before)
    assert all(a.timings.features_ms == 0 and a.timings.wait_ms == 0 for a in before)


def test_a_background_keyframe_check_waits_for_the_estimator_while_no_frame_does(tracking_services):
    """The default: a track's keyframe check runs on a background worker. While another caller holds the
    estimator, no frame waits for it, not even once the check is overdue; once the estimator is free the
    check runs and a later frame applies it (estimated, with no feature work of its own)."""
    services, case = tracking_services
    video = list(sequence_frames(case.video, with_pose=False, with_box=True))
    forth = list(range(18))  # the frames before the occlusion, forth, back and forth again
    frames = [video[i] for i in (*forth, *forth[-2::-1], *forth[1:])]
    answers = stream(services, held_after_the_first(services, frames, 1.5, gap_s=0.05), pb.BOX_SOURCE_FRAME)
    states = [a.results[0].track_state for a in answers]
    assert len(answers) == len(frames) and states[0] == pb.TRACK_STATE_ESTIMATED
    seen = [(round(a.timings.wait_ms), a.results[0].detail, round(a.timings.features_ms)) for a in answers]
    assert all(a.timings.wait_ms < 100 for a in answers), seen
    assert all(a.timings.features_ms == 0 for a in answers[1:]), seen
    checked = [n for n, state in enumerate(states) if n > 0 and state == pb.TRACK_STATE_ESTIMATED]
    assert checked and checked[0] > 15, states  # after the hold (1.5 s: 20+ frames)
    for a in answers:
        assert pose_error_cm(a.results[0].pose, case.video.T_cam_obj[int(a.frame_id)]) < 3


def test_a_stream_without_a_track_estimates_the_newest_frame_once_the_estimator_is_free(tracking_services):
    """The estimator is busy when a stream's first frame comes: the stream waits for it before choosing a
    frame, then estimates the newest one received meanwhile (the older ones are skipped), instead of an
    estimate that comes out as stale as the wait was long."""
    services, case = tracking_services
    frames = list(sequence_frames(case.video, with_pose=False, with_box=True))[:6]
    hold_the_estimator(services, 1.5)

    def requests():
        options = pb.LocalizeOptions(matcher="avg-nn", box_source=pb.BOX_SOURCE_FRAME)
        yield pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-t"], options=options))
        yield pb.StreamPosesRequest(frame=frames[0])
        time.sleep(0.3)  # the stream is waiting for the estimator now
        for frame in frames[1:]:
            yield pb.StreamPosesRequest(frame=frame)

    answers = list(services.client.localizer.StreamPoses(requests(), metadata=services.client.metadata))
    assert [a.frame_id for a in answers] == [f.frame_id for f in frames]
    assert all(a.status == pb.POSE_STATUS_SKIPPED for a in answers[:-1]), [a.status for a in answers]
    last = answers[-1]
    assert last.results[0].track_state == pb.TRACK_STATE_ESTIMATED and last.timings.wait_ms > 800
    assert pose_error_cm(last.results[0].pose, case.video.T_cam_obj[5]) < 3


def test_a_stream_cancelled_while_its_background_check_waits_frees_the_worker_and_the_server_serves_on(
    tracking_services,
):
    """A client that goes away mid-stream while its keyframe check waits for the estimator: the check runs to
    its end without a stream to apply it to, the keyframe worker frees, and the next stream is tracked as
    usual."""
    services, case = tracking_services
    frames = list(sequence_frames(case.video, with_pose=False, with_box=True))[:14]
    verifier = services.localizer_service.verifier
    turn = threading.Semaphore(1)

    def requests():
        options = pb.LocalizeOptions(matcher="avg-nn", box_source=pb.BOX_SOURCE_FRAME)
        yield pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-t"], options=options))
        for n, frame in enumerate(frames):
            turn.acquire()
            if n == 1:
                hold_the_estimator(services, 1.5)
            yield pb.StreamPosesRequest(frame=frame)
        time.sleep(60)  # never ends by itself: the client cancels it

    call = services.client.localizer.StreamPoses(requests(), metadata=services.client.metadata)
    answers = []
    for response in call:
        answers.append(response)
        turn.release()
        if len(answers) == len(frames):
            break
    assert verifier._busy[KEYFRAME_LANE] == 1  # the check of frame 10 waits for the held estimator
    call.cancel()
    wait_until(lambda: verifier._busy[KEYFRAME_LANE] == 0, 30, "the orphaned check to finish")
    again = stream(services, frames, pb.BOX_SOURCE_FRAME)
    states = [a.results[0].track_state for a in again]
    assert states[0] == pb.TRACK_STATE_ESTIMATED and states.count(pb.TRACK_STATE_TRACKED) >= 10, states
    for a in again:
        assert pose_error_cm(a.results[0].pose, case.video.T_cam_obj[int(a.frame_id)]) < 3
    wait_until(lambda: verifier._busy[KEYFRAME_LANE] == 0, 30, "the new stream's check to finish")


@pytest.fixture
def searches_in_the_background(tmp_path):
    """Searches for a lost object run on background workers (ONEPOSE_SEARCH_WORKERS=2)."""
    s, case = started_services(tmp_path, search_workers=2)
    yield s, case
    s.stop()


def with_blank_frames(case, frames: list, at: int, count: int) -> list:
    """The frames with `count` blank ones (the object gone) inserted before frame `at`."""
    blanks = []
    for n in range(count):
        blank = pb.Frame()
        blank.CopyFrom(frames[0])
        blank.frame_id = f"blank-{n}"
        blank.image = encode_image(np.zeros_like(case.video.load_image(0)))
        blanks.append(blank)
    return [*frames[:at], *blanks, *frames[at:]]


def paced(frames, gap_s: float) -> Iterator:
    for frame in frames:
        time.sleep(gap_s)
        yield frame


@pytest.mark.parametrize("anchoring", [pb.ANCHORING_MODE_UNSPECIFIED, pb.ANCHORING_MODE_OFF])
def test_a_stream_that_loses_its_object_is_answered_at_once_while_the_search_runs_and_finds_it_again(
    searches_in_the_background, anchoring
):
    """With search workers, a stream that loses its object after a track searches for it in the background.
    Its frames are answered at once meanwhile (lost, searching; no feature or detector work and no wait on
    the frame), and once the object is back and found, the frame where the search is ready comes back with
    an accurate pose, followed there from the searched frame, and tracking goes on. Fails with searches on
    the frame (ONEPOSE_SEARCH_WORKERS=0, the default): the lost frames run the detector."""
    services, case = searches_in_the_background
    video = list(sequence_frames(case.video, with_pose=False, with_box=False))
    forth = list(range(18))  # the frames before the occlusion, forth, back and forth again
    frames = with_blank_frames(case, [video[i] for i in (*forth, *forth[-2::-1], *forth[1:])], 6, 3)
    answers = stream(services, paced(frames, 1 / 15), pb.BOX_SOURCE_DETECT, anchoring=anchoring)
    results = [a.results[0] for a in answers]
    states = [r.track_state for r in results]
    assert len(answers) == len(frames) and pb.TRACK_STATE_LOST not in states[:6], states
    lost = [n for n, state in enumerate(states) if state == pb.TRACK_STATE_LOST]
    seen = [
        (results[n].detail, round(answers[n].timings.features_ms), round(answers[n].timings.detect_ms))
        for n in lost
    ]
    assert lost[0] == 6 and "searching" in results[6].detail, seen
    assert all(answers[n].timings.features_ms == 0 and answers[n].timings.detect_ms == 0 for n in lost), seen
    assert all(answers[n].timings.wait_ms == 0 for n in lost), seen
    found = next(n for n in range(9, len(states)) if states[n] == pb.TRACK_STATE_ESTIMATED)
    assert found < 9 + 30, states  # found again within 2 s of stream time
    assert pb.TRACK_STATE_LOST not in states[found:], states
    assert states[found + 1 :].count(pb.TRACK_STATE_TRACKED) >= 0.8 * len(states[found + 1 :]), states
    for a in answers[found:]:
        assert pose_error_cm(a.results[0].pose, case.video.T_cam_obj[int(a.frame_id)]) < 3


def test_a_background_search_waits_for_an_estimator_slot_and_then_looks_at_the_newest_frame():
    """The service's searches (an urgent lane of its Verifier) hold an estimator slot from their start:
    while other streams' estimates take the slots a search waits, its stream's frames are answered at once,
    and it looks at the frame that is newest once it has a slot, not at the one it was asked on (fails when
    the search takes its frame when asked: it looks at the blank frame and finds nothing)."""
    case = tracking_case()
    video = case.video
    gate = EstimateGate(1)
    workers = Verifier({SEARCH_LANE: 1}, gate=gate, urgent=(SEARCH_LANE,))
    tracker = Tracker(case.bundle, search=functools.partial(workers.submit, kind=SEARCH_LANE))
    for i in range(6):  # a track that the flow follows: its searches run in the background
        tracker(video.load_image(i), video.K[i])
    estimator, seen = tracker.localizer, []  # the images the search's estimates looked at
    tracker.localizer = lambda image, *a, **kw: seen.append(image) or estimator(image, *a, **kw)
    with gate.slot():  # another stream's estimate
        blank = tracker(np.zeros_like(video.load_image(6)), video.K[6])  # the object gone: a search
        assert blank.searching
        wait_until(lambda: len(gate._waiting[False]) == 1, 10, "the search to wait for the slot")
        back = [tracker(video.load_image(i), video.K[i]) for i in (6, 7)]  # back while the search waits
        assert all(r.searching for r in back) and not seen
    wait_until(lambda: tracker.searching.found.done(), 30, "the search")
    assert seen and all(np.array_equal(image, video.load_image(7)) for image in seen)
    found = tracker(video.load_image(8), video.K[8])
    assert found.state == "estimated"
    assert np.linalg.norm(found.T_cam_obj[:3, 3] - video.T_cam_obj[8][:3, 3]) < 0.03


def test_a_lockstep_stream_searches_on_the_frame_and_answers_no_frame_before_its_search(
    searches_in_the_background,
):
    """A client that processes a recorded video (StreamConfig.lockstep) waits for every answer anyway: even
    with search workers, its lost frames run their search on the frame, and the first frame where the object
    is back is found."""
    services, case = searches_in_the_background
    video = list(sequence_frames(case.video, with_pose=False, with_box=False))
    frames = with_blank_frames(case, video[:12], 6, 2)
    answers = stream(services, frames, pb.BOX_SOURCE_DETECT, lockstep=True)
    results = [a.results[0] for a in answers]
    assert [r.track_state for r in results[6:9]] == [pb.TRACK_STATE_LOST] * 2 + [pb.TRACK_STATE_ESTIMATED]
    assert all(r.detail == "lost" for r in results[6:8]) and all(
        a.timings.detect_ms > 0 for a in answers[6:8]
    )
    for a in answers[8:]:
        assert pose_error_cm(a.results[0].pose, case.video.T_cam_obj[int(a.frame_id)]) < 3


@pytest.mark.parametrize("anchoring", [pb.ANCHORING_MODE_UNSPECIFIED, pb.ANCHORING_MODE_OFF])
@pytest.mark.parametrize("estimator", ["free", "busy"])
def test_a_stream_that_loses_its_object_scans_one_detector_level_per_frame_while_the_estimator_is_busy(
    tracking_services, monkeypatch, anchoring, estimator
):
    """Searches on the frame (the default): streams share the replica's estimator, and while it is busy a lost
    stream scans one of the detector's levels per frame, even its first lost frame; alone, the first lost
    frame scans every level (the object is most likely still there, e.g. after a cut). Whatever the stream's
    anchoring mode: frames without a device pose are tracked by image in the default one too."""
    services, case = tracking_services
    scanned = []
    detect = Detector.__call__

    def spy(self, image, K, accept=None, scales=None):
        scanned.append(scales)
        return detect(self, image, K, accept, scales)

    monkeypatch.setattr(Detector, "__call__", spy)
    video = list(sequence_frames(case.video, with_pose=False, with_box=False))
    frames = with_blank_frames(case, video[:6], 6, 3)  # then the object is gone
    hold = threading.Semaphore(0)
    first_blank = threading.Event()

    def holder() -> None:  # another caller takes the estimator while the stream sees its first blank frame
        first_blank.wait(30)
        with services.localizer_service.engines.gate.slot():
            hold.release()
            time.sleep(1.0)

    if estimator == "busy":
        threading.Thread(target=holder, daemon=True).start()

    def sent():  # the stream's frames, lazily: the first blank one waits until the holder holds the estimator
        for n, frame in enumerate(frames):
            if n == 6 and estimator == "busy":
                first_blank.set()
                assert hold.acquire(timeout=30)
            yield frame

    answers = stream(services, sent(), pb.BOX_SOURCE_DETECT, anchoring=anchoring)
    states = [a.results[0].track_state for a in answers]
    assert pb.TRACK_STATE_LOST not in states[:6] and states[6:] == [pb.TRACK_STATE_LOST] * 3, states
    lost_scans = scanned[-3:]  # one detector run per blank frame
    assert all(scales is not None and len(scales) == 1 for scales in lost_scans[1:]), scanned
    assert (lost_scans[0] is None) == (estimator == "free"), scanned


def test_a_lost_stream_scans_within_its_detector_budget(tmp_path):
    """ONEPOSE_LOST_SCAN_MS reaches the streams' trackers: with a budget far below any scan, a stream whose
    object is gone runs the detector on its first lost frame (every level) and then once per level, and on
    none of its frames after that round."""
    s, case = started_services(tmp_path, lost_scan_ms=1e-6)
    try:
        video = list(sequence_frames(case.video, with_pose=False, with_box=False))
        frames = with_blank_frames(case, video[:6], 3, 8)
        answers = stream(s, frames, pb.BOX_SOURCE_DETECT, lockstep=True)
        states = [a.results[0].track_state for a in answers]
        assert states[3:11] == [pb.TRACK_STATE_LOST] * 8, states
        scanned = [a.timings.detect_ms > 0 for a in answers[3:11]]
        assert scanned == [True] * 4 + [False] * 4, [round(a.timings.detect_ms) for a in answers[3:11]]
    finally:
        s.stop()
