"""One localizer / detector per (object, version, matcher) for the whole replica: unary calls and streams
share them, so no request re-derives the matcher's view of a map (issue: Localize built a new Localizer and
matcher per call, re-clustering or re-encoding the map every time)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest

from onepose.core.bundle import bundle_to_bytes
from services.common.storage import LocalStore
from services.localizer.service import EstimateGate, LocalizerService
from tests.helpers.bundles import make_bundle
from tests.helpers.services import base_config, publish_object


def publish(store, object_id: str, version: int, seed: int = 0) -> None:
    bundle = make_bundle(seed)
    publish_object(store, object_id, bundle_to_bytes(bundle), bundle.box, version)


@pytest.fixture
def localizer(tmp_path) -> LocalizerService:
    store = LocalStore(tmp_path / "store")
    publish(store, "mug", 1)
    publish(store, "cup", 1, seed=1)
    config = replace(base_config("file://" + str(tmp_path / "store")), version_ttl_s=0.0)
    return LocalizerService(config, store)


def test_unary_calls_and_streams_share_one_engine(localizer):
    _, first = localizer._engine({}, "mug", "kmeans-nn", "localizer")
    _, again = localizer._engine({}, "mug", "kmeans-nn", "localizer")  # the next unary call
    assert again is first and localizer.engines.builds == 1
    stream_a, stream_b = {}, {}
    _, tracker_a = localizer._engine(stream_a, "mug", "kmeans-nn", "tracker")
    _, tracker_b = localizer._engine(stream_b, "mug", "kmeans-nn", "tracker")
    assert tracker_a is not tracker_b  # a tracker's state is its stream's
    assert tracker_a.localizer is first and tracker_b.localizer is first
    assert tracker_a.detector is tracker_b.detector
    assert localizer.engines.builds == 2  # the localizer and one detector
    _, other = localizer._engine({}, "mug", "gats", "localizer")
    assert other is not first  # another matcher, another engine


def test_a_new_version_replaces_the_engine(localizer, tmp_path):
    _, v1 = localizer._engine({}, "mug", "avg-nn", "localizer")
    publish(localizer.store, "mug", 2, seed=3)
    version, v2 = localizer._engine({}, "mug", "avg-nn", "localizer")
    assert version == 2 and v2 is not v1 and v2.bundle is not v1.bundle
    assert len(localizer.engines) == 1  # v1's engine (and so its bundle) is not kept


def test_engines_are_bounded_and_built_once_under_concurrency(localizer):
    localizer.engines.max_entries = 2
    engines, errors = [], []

    def call():
        try:
            engines.append(localizer._engine({}, "cup", "kmeans-nn", "localizer")[1])
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=call) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len({id(e) for e in engines}) == 1 and localizer.engines.builds == 1
    for matcher in ("avg-nn", "gats", "kmeans-nn"):
        localizer._engine({}, "mug", matcher, "localizer")
    assert len(localizer.engines) == 2  # the least recently used went


def test_the_estimator_gate_serves_waiting_streams_in_order_and_background_checks_last():
    gate = EstimateGate(1)
    order: list[str] = []
    started: list[threading.Event] = []

    def run(name: str, background: bool) -> None:
        if background:
            gate.in_background()
        started[-1].set()
        with gate.slot():
            order.append(name)

    threads = []
    with gate.slot():  # every slot busy: the runs below queue, a check first
        for name, background in [("check", True), ("stream-1", False), ("stream-2", False)]:
            started.append(threading.Event())
            threads.append(threading.Thread(target=run, args=(name, background)))
            threads[-1].start()
            started[-1].wait(5)
            time.sleep(0.05)  # in the gate's line before the next one comes
        assert gate.busy() and order == []
    for thread in threads:
        thread.join(5)
    assert order == ["stream-1", "stream-2", "check"]


def test_with_two_slots_freed_at_once_both_waiters_run_at_once():
    """The first in line leaving the line wakes the next: a waiter that was woken by a release, found
    itself second and went back to waiting must not sit out a slot that is free (it did, in about 1 of 7
    rounds, until the next release)."""
    gate = EstimateGate(2)
    hold_s = 0.15

    def one_round() -> float:
        release, holding = threading.Event(), [threading.Event(), threading.Event()]
        ran_at: dict[str, float] = {}

        def holder(i: int) -> None:
            with gate.slot():
                holding[i].set()
                release.wait(5)

        def waiter(name: str) -> None:
            with gate.slot():
                ran_at[name] = time.monotonic()
                time.sleep(hold_s)  # the other waiter must get the second slot meanwhile

        holders = [threading.Thread(target=holder, args=(i,)) for i in range(2)]
        for thread in holders:
            thread.start()
        for event in holding:
            assert event.wait(5)
        waiters = [threading.Thread(target=waiter, args=(name,)) for name in ("first", "second")]
        for n, thread in enumerate(waiters, 1):
            thread.start()
            deadline = time.monotonic() + 5
            while len(gate._waiting[False]) < n:  # in line, in this order
                assert time.monotonic() < deadline
                time.sleep(0.001)
        with gate._free:  # both slots are released while neither waiter can run yet
            release.set()
            time.sleep(0.02)
        for thread in holders + waiters:
            thread.join(5)
        return abs(ran_at["first"] - ran_at["second"])

    gaps = [one_round() for _ in range(40)]
    assert max(gaps) < hold_s * 0.66, sorted(gaps)[-3:]
