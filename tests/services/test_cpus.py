"""A service process sizes torch from the CPUs it may use, waits passively, maps below localization, and
checks anchored objects below its streams."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from services.common.cpus import available_cpus, set_passive_waits
from services.localizer.service import EstimateGate, Verifier
from tests.helpers.wait import wait_until

AFFINITY = len(os.sched_getaffinity(0))


@pytest.mark.parametrize(
    ("cpu_max", "expected"),
    [
        ("max 100000\n", AFFINITY),
        ("50000 100000\n", 1),  # half a CPU rounds up to one thread
        ("150000 100000\n", min(AFFINITY, 2)),
        ("100000000 100000\n", AFFINITY),  # a quota above the affinity: the affinity counts
        ("garbage\n", AFFINITY),
    ],
)
def test_available_cpus_follow_the_cgroup_quota_and_affinity(tmp_path, cpu_max, expected):
    path = tmp_path / "cpu.max"
    path.write_text(cpu_max)
    assert available_cpus(path) == expected
    assert available_cpus(tmp_path / "missing") == AFFINITY


def test_passive_waits_unless_the_operator_chose(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    set_passive_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    set_passive_waits()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


@pytest.mark.parametrize(("role", "lowered"), [("mapper", 7), ("worker", 7), ("localizer", 0)])
def test_mapping_processes_run_at_a_lower_priority_with_the_configured_threads(role, lowered):
    code = (
        "import os, torch; from services.common.config import ServiceConfig; "
        "from services.common.cpus import configure_cpus; before = os.nice(0); "
        f"threads = configure_cpus(ServiceConfig(), {role!r}); "
        "print(threads, torch.get_num_threads(), os.nice(0) - before)"
    )
    env = {**os.environ, "ONEPOSE_TORCH_THREADS": "1", "ONEPOSE_MAPPING_NICE": "7"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1", str(lowered)], out.stderr


@pytest.mark.parametrize(
    ("setting", "runtime", "sessions"), [("auto", "onnxruntime", "[(512, 512)]"), ("torch", "torch", "[]")]
)
def test_a_localizer_runs_xfeat_on_onnxruntime_by_default_with_its_crop_size_exported_before_serving(
    tmp_path, setting, runtime, sessions
):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    code = (
        "from services.common.config import ServiceConfig; from services.common.cpus import configure_cpus; "
        "from services.common.storage import LocalStore; "
        "from services.localizer.service import LocalizerService; "
        "from onepose.features.extractors import onnx_network, xfeat_runtime; config = ServiceConfig(); "
        f"configure_cpus(config, 'localizer'); LocalizerService(config, LocalStore({str(tmp_path)!r})); "
        "print(xfeat_runtime(), sorted(onnx_network().sessions) if xfeat_runtime() == 'onnxruntime' else [])"
    )
    env = {k: v for k, v in os.environ.items() if k != "ONEPOSE_XFEAT_RUNTIME"}
    if setting != "auto":
        env["ONEPOSE_XFEAT_RUNTIME"] = setting
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == f"{runtime} {sessions}", out.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities are Linux's")
def test_background_checks_run_below_the_frames_threads():
    def priority() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    own = priority()
    checked = Verifier({"estimate": 1}, nice=5).submit(priority, "estimate")
    assert checked is not None and checked.result(timeout=10) == min(own + 5, 19)
    assert priority() == own  # the thread that submitted it (a stream's) keeps its priority
    assert Verifier({"estimate": 1}).submit(priority, "estimate").result(timeout=10) == own
    # a lost stream's search is its only way to a pose: it keeps the frames' priority, and the estimator's
    # gate takes it in line with the streams, not behind them
    gate = EstimateGate(1)
    lanes = Verifier({"estimate": 1, "search": 1}, nice=5, gate=gate, urgent=("search",))

    def priority_and_background() -> tuple[int, bool]:
        return priority(), getattr(gate._local, "background", False)

    assert lanes.submit(priority_and_background, "search").result(timeout=10) == (own, False)
    assert lanes.submit(priority_and_background, "estimate").result(timeout=10) == (min(own + 5, 19), True)


def test_the_verifier_has_a_place_to_claim_until_every_worker_is_busy_with_one_in_line():
    release = threading.Event()
    verifier = Verifier({"estimate": 1, "flow": 1}, claims_per_worker={"estimate": 2})
    stream, other = object(), object()
    assert verifier.claim(stream, "estimate")
    running = verifier.submit(release.wait, "estimate", owner=stream)
    assert running is not None
    assert verifier.submit(lambda: None, "estimate") is None  # unclaimed: only on a free worker
    # a claim's image comes a frame later: the lane takes one claim more while its worker checks
    assert verifier.claim(other, "estimate") and not verifier.claim(stream, "estimate")
    queued = verifier.submit(lambda: "next in line", "estimate", owner=other)
    assert queued is not None and not queued.done()
    assert not verifier.claim(stream, "estimate")  # one checking, one in line: full
    flow = verifier.submit(lambda: "flow", "flow")  # flow checks do not wait behind an estimator check
    assert flow is not None and flow.result(timeout=10) == "flow"
    release.set()
    running.result(timeout=10)
    assert queued.result(timeout=10) == "next in line"
    wait_until(lambda: verifier.claim(stream, "estimate"), 10, "the worker freed")


def test_a_kind_of_check_without_workers_of_its_own_runs_on_the_first_lane():
    release = threading.Event()
    verifier = Verifier({"estimate": 1, "flow": 0})
    running = verifier.submit(release.wait, "flow")
    assert running is not None and verifier.submit(lambda: None, "estimate") is None
    release.set()
    running.result(timeout=10)
    with pytest.raises(ValueError, match="no check workers"):
        Verifier({"estimate": 0, "flow": 0})


def test_a_claimed_place_waits_for_its_stream_and_only_for_a_while():
    """When a worker frees, one stream is asked for an image to check on, not every stream at once."""
    verifier = Verifier({"estimate": 1}, claim_s=0.5)
    first, second = object(), object()
    assert verifier.claim(first, "estimate")
    assert not verifier.claim(second, "estimate")  # promised to the first stream's next frame
    assert verifier.submit(lambda: None, "estimate", owner=second) is None
    wait_until(lambda: verifier.claim(second, "estimate"), 10, "the unused claim to expire")
    assert not verifier.claim(first, "estimate")
    done = verifier.submit(lambda: "checked", "estimate", owner=second)
    assert done is not None and done.result(timeout=10) == "checked"
    lane = Verifier({"estimate": 1}, claim_s=0.5, claims_per_worker={"estimate": 2})
    assert lane.claim(first, "estimate") and lane.claim(second, "estimate")
    assert not lane.claim(object(), "estimate")


def test_background_checks_report_their_time_and_stages_to_the_metrics():
    """A keyframe estimate or search that runs on a check worker answers no frame of its own: its time and
    stages reach Prometheus here, by the kind of check."""
    from prometheus_client import REGISTRY

    from onepose.core.timings import StageTimings

    def sample(name: str, **labels: str) -> float:
        return REGISTRY.get_sample_value(name, labels) or 0.0

    class Estimate:
        timings_ms = StageTimings(features=12.0, matching=3.0, total=20.0)

    verifier = Verifier({"estimate": 1, "keyframe": 1, "flow": 0})
    count = sample("onepose_background_seconds_count", kind="keyframe")
    features = sample("onepose_background_stage_seconds_sum", kind="keyframe", stage="features")
    assert isinstance(verifier.submit(Estimate, "keyframe").result(timeout=10), Estimate)
    assert sample("onepose_background_seconds_count", kind="keyframe") == count + 1
    assert sample("onepose_background_stage_seconds_sum", kind="keyframe", stage="features") == pytest.approx(
        features + 0.012
    )

    def failing():
        raise RuntimeError("estimator failed")

    flows = sample("onepose_background_seconds_count", kind="flow")  # no flow workers: on the first lane
    with pytest.raises(RuntimeError):
        verifier.submit(failing, "flow").result(timeout=10)
    assert sample("onepose_background_seconds_count", kind="flow") == flows + 1


def test_a_job_expected_by_the_gate_goes_before_background_runs_that_wait_for_it():
    """A worker's job for a stream with no other way to a pose (an AR stream's location) counts as in line
    from its submission: a background check waiting for the estimator does not slip in before it starts."""
    gate, order = EstimateGate(1), []
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with gate.slot():
            held.set()
            release.wait(10)

    def background() -> None:
        gate.in_background()
        with gate.slot():
            order.append("background")

    holder, waiter = threading.Thread(target=hold), threading.Thread(target=background)
    holder.start()
    assert held.wait(10)
    waiter.start()
    wait_until(lambda: len(gate._waiting[True]) == 1, 10, "the background run in line")
    gate.expect()  # submitted; its worker has not started it yet
    release.set()
    holder.join(10)
    time.sleep(0.2)
    assert order == []  # the slot is free, and kept for the expected job
    gate.run_expected(lambda: order.append("expected"))
    waiter.join(10)
    assert order == ["expected", "background"]
    # an urgent lane's jobs are expected from their submission, and counted off when they run
    lanes = Verifier({"estimate": 1, "locate": 1}, gate=gate, urgent=("locate",))
    assert lanes.submit(lambda: gate._expected, "locate").result(timeout=10) == 0
