import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from services.common.jobs import (
    InProcessQueue,
    JobNotFound,
    JobStatus,
    RQQueue,
    check_job_func,
    queue_from_url,
)
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]
TEST_MODULES = ("services.", "tests.helpers.")
F = "tests.helpers.jobs"
# job ids are global in a Redis server (not per queue): unique per run, so runs sharing one never meet
RUN = uuid.uuid4().hex[:8]


def wait_state(queue, job_id: str, states: set[str], timeout_s: float = 15) -> JobStatus:
    return wait_until(
        lambda: (s := queue.status(job_id)).state in states and s, timeout_s, f"{job_id} in {states}"
    )


def test_check_job_func():
    assert check_job_func("services.mapper.jobs:build", ["services."]) == "services.mapper.jobs:build"
    for bad in [
        "os:system",
        "services",
        "services.x",
        "services.x:",
        "services.x:a.b",
        "servicesx.y:f",
        "a:b:c",
    ]:
        with pytest.raises(ValueError):
            check_job_func(bad, ["services."])


def test_queue_from_url(redis_url):
    for url in ("", "inprocess"):
        q = queue_from_url(url, TEST_MODULES)
        assert isinstance(q, InProcessQueue)
        q.close()
    q = queue_from_url(redis_url, TEST_MODULES)
    assert isinstance(q, RQQueue)
    q.close()
    with pytest.raises(ValueError):
        queue_from_url("amqp://x", TEST_MODULES)


# ------------------------------------------------------------------------------------------ in-process


@pytest.fixture
def inprocess():
    q = InProcessQueue(workers=1, allowed_modules=TEST_MODULES)
    yield q
    q.close()


def test_inprocess_success_with_progress(inprocess, tmp_path):
    gate = tmp_path / "go"
    inprocess.submit(f"{F}:wait_for_file", {"path": str(gate)}, "a")
    inprocess.submit(f"{F}:add", {"a": 2, "b": 3}, "b")
    running = wait_state(inprocess, "a", {"running"})
    wait_until(lambda: inprocess.status("a").stage == "waiting", 15, "progress")
    st = inprocess.status("a")
    assert (st.fraction, st.attempt, st.error, st.result) == (0.25, 1, None, None) and running.job_id == "a"
    assert st.message.startswith("pid ")
    assert inprocess.status("b").state == "queued" and inprocess.depth() == 1  # one worker, busy
    gate.touch()
    assert wait_state(inprocess, "a", {"succeeded"}).result == {"waited": True}
    b = wait_state(inprocess, "b", {"succeeded"})
    assert (b.result, b.fraction, b.stage, b.attempt) == ({"sum": 5}, 1.0, "adding", 1)
    assert inprocess.depth() == 0


def test_inprocess_retry_then_succeed(inprocess, tmp_path):
    inprocess.submit(f"{F}:fail_first", {"counter": str(tmp_path / "n"), "failures": 2}, "j", retries=2)
    st = wait_state(inprocess, "j", {"succeeded", "failed"})
    assert (st.state, st.attempt, st.result, st.error) == ("succeeded", 3, {"calls": 3}, None)


def test_inprocess_fails_after_retries(inprocess, tmp_path):
    inprocess.submit(f"{F}:fail_first", {"counter": str(tmp_path / "n"), "failures": 9}, "j", retries=1)
    st = wait_state(inprocess, "j", {"succeeded", "failed"})
    assert (st.state, st.attempt, st.error) == ("failed", 2, "RuntimeError: planned failure 2")


def test_inprocess_forgets_oldest_finished_jobs():
    q = InProcessQueue(workers=1, allowed_modules=TEST_MODULES, keep_finished=3)
    try:
        for n in range(5):
            q.submit(f"{F}:add", {"a": n, "b": 0}, f"j{n}")
        wait_state(q, "j4", {"succeeded"})
        for n in (0, 1):
            with pytest.raises(JobNotFound):
                q.status(f"j{n}")
        assert [q.status(f"j{n}").result for n in (2, 3, 4)] == [{"sum": 2}, {"sum": 3}, {"sum": 4}]
    finally:
        q.close()


def test_inprocess_rejects_bad_submissions(inprocess):
    with pytest.raises(ValueError, match="not under an allowed package"):
        inprocess.submit("os:system", {"command": "true"}, "x")
    with pytest.raises(ValueError, match="does not exist"):
        inprocess.submit(f"{F}:nope", {}, "x")
    with pytest.raises(TypeError, match="JSON"):
        inprocess.submit(f"{F}:add", {"a": object(), "b": 1}, "x")
    with pytest.raises(JobNotFound):
        inprocess.status("x")


def test_inprocess_submit_is_idempotent(inprocess, tmp_path):
    counter = str(tmp_path / "n")
    assert inprocess.submit(f"{F}:fail_first", {"counter": counter, "failures": 0}, "j") == "j"
    assert inprocess.submit(f"{F}:fail_first", {"counter": counter, "failures": 0}, "j") == "j"
    wait_state(inprocess, "j", {"succeeded"})
    inprocess.close()
    assert Path(counter).read_text() == "1"


# ------------------------------------------------------------------------------------------------- RQ


@pytest.fixture
def rq_queue(redis_url):
    q = RQQueue(
        redis_url, name=f"test-{uuid.uuid4().hex[:8]}", job_timeout_s=60, allowed_modules=TEST_MODULES
    )
    yield q
    q.close()


@pytest.fixture
def start_worker(redis_url, rq_queue, tmp_path):
    """Start `python -c run_worker(...)` subprocesses on the test's queue, with second-scale heartbeats."""
    procs = []

    def start() -> subprocess.Popen:
        code = (
            "from services.common.jobs import WorkerTiming, run_worker; "
            f"run_worker({redis_url!r}, {rq_queue._queue.name!r}, timing=WorkerTiming(1, 2, 1, 1), "
            f"allowed_modules={TEST_MODULES!r})"
        )
        env = dict(os.environ, PYTHONPATH=str(REPO))
        log = open(tmp_path / f"worker-{len(procs)}.log", "wb")
        proc = subprocess.Popen(
            [sys.executable, "-c", code], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT
        )
        log.close()
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_rq_success_with_progress(rq_queue, start_worker, tmp_path):
    gate = tmp_path / "go"
    rq_queue.submit(f"{F}:wait_for_file", {"path": str(gate)}, f"job-1-{RUN}")
    st = rq_queue.status(f"job-1-{RUN}")
    assert (st.state, st.attempt, rq_queue.depth()) == ("queued", 0, 1)
    start_worker()
    st = wait_until(lambda: (s := rq_queue.status(f"job-1-{RUN}")).stage == "waiting" and s, 15, "progress")
    assert (st.state, st.fraction, st.attempt, rq_queue.depth()) == ("running", 0.25, 1, 0)
    gate.touch()
    st = wait_state(rq_queue, f"job-1-{RUN}", {"succeeded", "failed"})
    assert (st.state, st.result, st.fraction, st.stage, st.error) == (
        "succeeded",
        {"waited": True},
        1.0,
        "done",
        None,
    )
    with pytest.raises(JobNotFound):
        rq_queue.status("no-such-job")


def test_rq_retry_then_succeed_and_failure(rq_queue, start_worker, tmp_path):
    rq_queue.submit(
        f"{F}:fail_first", {"counter": str(tmp_path / "a"), "failures": 1}, f"flaky-{RUN}", retries=2
    )
    rq_queue.submit(
        f"{F}:fail_first", {"counter": str(tmp_path / "b"), "failures": 9}, f"broken-{RUN}", retries=1
    )
    start_worker()
    flaky = wait_state(rq_queue, f"flaky-{RUN}", {"succeeded", "failed"})
    assert (flaky.state, flaky.attempt, flaky.result) == ("succeeded", 2, {"calls": 2})
    broken = wait_state(rq_queue, f"broken-{RUN}", {"succeeded", "failed"})
    assert (broken.state, broken.attempt, broken.error) == ("failed", 2, "RuntimeError: planned failure 2")
    assert (tmp_path / "b").read_text() == "2"


def test_rq_submit_is_idempotent(rq_queue, start_worker, tmp_path):
    counter = str(tmp_path / "n")
    for _ in range(2):
        assert (
            rq_queue.submit(f"{F}:fail_first", {"counter": counter, "failures": 0}, f"once-{RUN}")
            == f"once-{RUN}"
        )
    assert rq_queue.depth() == 1
    start_worker()
    wait_state(rq_queue, f"once-{RUN}", {"succeeded"})
    assert (
        rq_queue.submit(f"{F}:fail_first", {"counter": counter, "failures": 0}, f"once-{RUN}")
        == f"once-{RUN}"
    )
    assert rq_queue.depth() == 0 and Path(counter).read_text() == "1"


def test_rq_worker_runs_only_allowed_functions(redis_url, rq_queue, start_worker):
    import rq
    from rq.serializers import JSONSerializer

    with pytest.raises(ValueError):
        rq_queue.submit("os:system", {"command": "true"}, "x")
    # a submitter allowed more than the worker is: the worker's own allow-list decides
    lax = RQQueue(redis_url, name=rq_queue._queue.name, allowed_modules=("json",))
    lax.submit("json:dumps", {"obj": 1}, f"outside-{RUN}")
    lax.close()
    # a message forged straight into Redis, naming a function instead of the entry point
    raw = rq.Queue(rq_queue._queue.name, connection=rq_queue._redis, serializer=JSONSerializer)
    raw.enqueue(f"{F}.add", a=1, b=2, job_id=f"forged-{RUN}")
    start_worker()
    outside = wait_state(rq_queue, f"outside-{RUN}", {"succeeded", "failed"})
    assert outside.state == "failed" and "not under an allowed package" in outside.error
    forged = wait_state(rq_queue, f"forged-{RUN}", {"succeeded", "failed"})
    assert forged.state == "failed" and forged.error.startswith("PermissionError: refusing to run")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"  # zombies are dead
    except FileNotFoundError:
        return False


def test_rq_job_of_a_killed_worker_is_retried_by_another(rq_queue, start_worker, tmp_path):
    marker = tmp_path / "horse.pid"
    rq_queue.submit(f"{F}:hang_first", {"marker": str(marker)}, f"crash-{RUN}", retries=2)
    first = start_worker()
    wait_until(lambda: rq_queue.status(f"crash-{RUN}").stage == "hanging", 15, "the job to start")
    horse = int(marker.read_text())
    killed_at = time.monotonic()
    first.send_signal(signal.SIGKILL)
    first.wait(5)
    wait_until(lambda: not _alive(horse), 15, "the work horse to die with its worker")
    assert rq_queue.status(f"crash-{RUN}").state == "running"  # nobody has noticed yet
    start_worker()
    st = wait_state(rq_queue, f"crash-{RUN}", {"succeeded", "failed"}, timeout_s=25)
    print(f"killed job retried and finished {time.monotonic() - killed_at:.1f} s after SIGKILL")
    assert (st.state, st.attempt, st.result["first_pid"]) == ("succeeded", 2, horse)
    assert st.result["pid"] != horse


def test_rq_job_whose_work_horse_is_killed_is_retried(rq_queue, start_worker, tmp_path):
    """The horse killed alone (the OOM killer's choice): its worker sees it and retries at once."""
    rq_queue.submit(f"{F}:die_first", {"marker": str(tmp_path / "m1")}, f"oom-{RUN}", retries=1)
    rq_queue.submit(f"{F}:die_first", {"marker": str(tmp_path / "m2")}, f"oom-final-{RUN}", retries=0)
    start_worker()
    st = wait_state(rq_queue, f"oom-{RUN}", {"succeeded", "failed"})
    assert (st.state, st.attempt, st.result) == ("succeeded", 2, {"survived": True})
    st = wait_state(rq_queue, f"oom-final-{RUN}", {"succeeded", "failed"})
    assert (st.state, st.attempt, st.stage) == ("failed", 1, "dying")
    assert "terminated unexpectedly" in st.error and "signal 9" in st.error


def test_inprocess_attempt_past_the_timeout_fails_without_retry_and_frees_the_worker():
    """A job that keeps reporting ends at its next report; the worker takes the next job."""
    q = InProcessQueue(workers=1, allowed_modules=TEST_MODULES, job_timeout_s=0.3)
    try:
        q.submit(f"{F}:report_forever", {"seconds": 30}, "long", retries=2)
        q.submit(f"{F}:add", {"a": 1, "b": 2}, "next")
        st = wait_state(q, "long", {"failed", "succeeded"})
        assert st.state == "failed" and st.attempt == 1 and "job timeout of 0.3 s" in st.error
        assert wait_state(q, "next", {"succeeded", "failed"}).result == {"sum": 3}
    finally:
        q.close()


def test_inprocess_silent_job_is_reported_failed_at_the_timeout_and_stays_failed():
    q = InProcessQueue(workers=1, allowed_modules=TEST_MODULES, job_timeout_s=0.3)
    try:
        q.submit(f"{F}:silent_sleep", {"seconds": 1.0}, "hung")
        st = wait_state(q, "hung", {"failed", "succeeded"})
        assert st.state == "failed" and "job timeout" in st.error
        time.sleep(1.2)  # the thread returns now: its result must not revive the job
        assert q.status("hung").state == "failed" and q.status("hung").result is None
    finally:
        q.close()


def test_inprocess_hung_job_past_the_timeout_frees_its_worker_slot():
    """A job hung in a call that never reports again (its thread cannot be killed) gives its slot up once
    the timeout is noticed: the next job runs beside the stuck thread instead of waiting for it; close()
    does not wait for the stuck thread either."""
    q = InProcessQueue(workers=1, allowed_modules=TEST_MODULES, job_timeout_s=0.3)
    try:
        q.submit(f"{F}:silent_sleep", {"seconds": 30.0}, "hung")
        q.submit(f"{F}:add", {"a": 1, "b": 2}, "next")
        assert wait_state(q, "hung", {"failed", "succeeded"}).state == "failed"
        assert wait_state(q, "next", {"succeeded", "failed"}, timeout_s=5).result == {"sum": 3}
    finally:
        started = time.monotonic()
        q.close()
        assert time.monotonic() - started < 5
