"""Idle and surplus client streams against the real servers on 127.0.0.1: they must not starve health or unary
RPCs, streams beyond the limit are refused, idle ones end after the idle timeout; liveness vs. readiness."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import grpc
import numpy as np
import pytest
import yaml
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2_grpc

from onepose.core.bundle import bundle_to_bytes
from services.client.client import make_frame
from services.common import catalog
from services.common.api import pb
from services.common.server import IDLE_READER_THREAD, LIVENESS, READINESS
from services.common.storage import StoreUnavailable
from tests.helpers.bundles import make_bundle
from tests.helpers.services import Services, base_config, publish_object
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]
OPEN_STREAMS = 3  # the servers' limit of open streams in these tests
ANSWER_S = 5.0  # a generous bound for health and unary answers on a loaded machine (before the fix: never)
SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


class IdleClients:
    """Client streams that send `first` and then nothing until the test ends (or `release()`)."""

    def __init__(self):
        self._stop = threading.Event()
        self.calls: list = []

    def requests(self, *first) -> Iterator:
        yield from first
        self._stop.wait()

    def open(self, method, *first, metadata=()):
        call = (method.future if hasattr(method, "future") else method)(
            self.requests(*first), metadata=metadata
        )
        self.calls.append(call)
        return call

    def release(self) -> None:
        for call in self.calls:
            call.cancel()
        self._stop.set()


@pytest.fixture
def idle_clients():
    clients = IdleClients()
    yield clients
    clients.release()


class ServicesWithChannels(Services):
    """The services, and channels of the test's own (closed with them)."""

    def __init__(self, config):
        super().__init__(config)
        self._channels: list[grpc.Channel] = []

    def channel(self, server: str) -> grpc.Channel:
        channel = grpc.insecure_channel(f"127.0.0.1:{getattr(self, server).port}")
        self._channels.append(channel)
        return channel

    def stop(self) -> None:
        for channel in self._channels:
            channel.close()
        super().stop()


def start_services(tmp_path, idle_timeout_s: float, **overrides) -> Services:
    limits = {"workers": 2, "max_open_streams": OPEN_STREAMS, "max_streams": OPEN_STREAMS}
    config = base_config(
        "file://" + str(tmp_path / "store"),
        stream_idle_timeout_s=idle_timeout_s,
        **{**limits, **overrides},
    )
    s = ServicesWithChannels(config)
    box = SimpleNamespace(min=-np.ones(3), max=np.ones(3))
    publish_object(s.mapper_service.store, "obj-a", bundle_to_bytes(make_bundle()), box)
    return s


@pytest.fixture
def long_idle(tmp_path):
    """Services whose idle timeout outlasts the test: idle streams stay open."""
    s = start_services(tmp_path, idle_timeout_s=600)
    yield s
    s.stop()


@pytest.fixture
def short_idle(tmp_path):
    """Services that end a stream after 1 s without a message, and serve one pose stream at a time."""
    s = start_services(tmp_path, idle_timeout_s=1.0, max_streams=1)
    yield s
    s.stop()


def frame() -> pb.Frame:
    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    return make_frame(image, K, "0")


def health_status(port: int, service: str) -> int:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=ANSWER_S).status


def assert_healthy(port: int, service_name: str) -> None:
    for service in ("", READINESS, service_name):
        assert health_status(port, service) == SERVING, service


def finished(call) -> grpc.RpcError | None:
    """Waits (bounded) until a call ends; returns it as the error it ended with."""
    wait_until(call.done, 30, "the stream to end")
    assert call.code() != grpc.StatusCode.OK, call.code()
    return call


def idle_readers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(IDLE_READER_THREAD)]


def test_idle_upload_streams_leave_health_and_get_object_answering(long_idle, idle_clients):
    s = long_idle
    for _ in range(OPEN_STREAMS):
        idle_clients.open(s.client.mapper.UploadScan, metadata=s.client.metadata)
    wait_until(lambda: s.mapper.open_streams == OPEN_STREAMS, 20, "the idle uploads to be open")

    assert_healthy(s.mapper.port, "onepose.v1.Mapper")
    info = s.client.mapper.GetObject(
        pb.GetObjectRequest(object_id="obj-a"), metadata=s.client.metadata, timeout=ANSWER_S
    )
    assert info.object_id == "obj-a"

    surplus = finished(idle_clients.open(s.client.mapper.UploadScan, metadata=s.client.metadata))
    assert surplus.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert f"limit of {OPEN_STREAMS} open streams" in surplus.details(), surplus.details()
    assert s.mapper.open_streams == OPEN_STREAMS
    assert_healthy(s.mapper.port, "onepose.v1.Mapper")

    idle_clients.release()  # clients that disconnect give their slots back
    wait_until(lambda: s.mapper.open_streams == 0, 20, "the cancelled uploads to release their slots")
    wait_until(lambda: not idle_readers(), 20, "the idle streams' reader threads to end")


def test_idle_pose_streams_leave_health_and_localize_answering(long_idle, idle_clients):
    s = long_idle
    for _ in range(OPEN_STREAMS):
        idle_clients.open(s.client.localizer.StreamPoses, metadata=s.client.metadata)
    wait_until(lambda: s.localizer.open_streams == OPEN_STREAMS, 20, "the idle pose streams to be open")

    assert_healthy(s.localizer.port, "onepose.v1.Localizer")
    response = s.client.localize("obj-a", frame(), timeout=30)  # feature extraction: bounded, not timed
    assert response.result.object_id == "obj-a"

    surplus = finished(idle_clients.open(s.client.localizer.StreamPoses, metadata=s.client.metadata))
    assert surplus.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert f"limit of {OPEN_STREAMS} open streams" in surplus.details(), surplus.details()
    assert_healthy(s.localizer.port, "onepose.v1.Localizer")


def test_open_pose_streams_hold_no_threads(long_idle, idle_clients):
    """The localizer's streams wait for frames on its event loop: opening several configured streams starts
    no reader thread per stream (its frames are worked on a shared pool)."""
    s = long_idle
    config = pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-a"]))
    idle_clients.open(s.client.localizer.StreamPoses, config, metadata=s.client.metadata)
    wait_until(lambda: s.localizer_service.active_streams == 1, 20, "the first pose stream to be configured")
    before = {t.ident for t in threading.enumerate()}
    for _ in range(OPEN_STREAMS - 1):
        idle_clients.open(s.client.localizer.StreamPoses, config, metadata=s.client.metadata)
    wait_until(
        lambda: s.localizer_service.active_streams == OPEN_STREAMS, 20, "the pose streams to be configured"
    )
    # the server's threads (the test's own client threads consume its request iterators)
    started = [
        t.name
        for t in threading.enumerate()
        if t.ident not in before and t.name.startswith(("frames", "rpc", IDLE_READER_THREAD))
    ]
    assert len(started) < OPEN_STREAMS - 1, started


def test_unauthenticated_streams_take_no_slot(long_idle, idle_clients):
    s = long_idle
    calls = [idle_clients.open(s.client.mapper.UploadScan) for _ in range(OPEN_STREAMS + 1)]
    assert {finished(c).code() for c in calls} == {grpc.StatusCode.UNAUTHENTICATED}
    assert s.mapper.open_streams == 0


def _header() -> pb.UploadScanRequest:
    box = pb.Box3D(min=[-1, -1, -1], max=[1, 1, 1])
    return pb.UploadScanRequest(header=pb.ScanHeader(object_id="obj-idle", box=box))


IDLE_CASES = {
    "upload sends nothing": lambda s: (s.client.mapper.UploadScan, ()),
    "upload sends a header only": lambda s: (s.client.mapper.UploadScan, (_header(),)),
    "pose stream sends nothing": lambda s: (s.client.localizer.StreamPoses, ()),
    "reflection stream sends nothing": lambda s: (
        reflection_pb2_grpc.ServerReflectionStub(s.channel("mapper")).ServerReflectionInfo,
        (),
    ),
}


@pytest.mark.parametrize("case", IDLE_CASES)
def test_idle_stream_ends_with_deadline_exceeded_naming_the_timeout(short_idle, idle_clients, case):
    s = short_idle
    method, first = IDLE_CASES[case](s)
    call = finished(idle_clients.open(method, *first, metadata=s.client.metadata))
    assert call.code() == grpc.StatusCode.DEADLINE_EXCEEDED, (call.code(), call.details())
    assert "idle timeout of 1 s" in call.details(), call.details()
    wait_until(lambda: s.mapper.open_streams == 0 == s.localizer.open_streams, 20, "the slots' release")
    wait_until(lambda: not idle_readers(), 20, "the idle stream's reader thread to end")
    assert (
        s.mapper_service.store.list(catalog.scan_prefix("obj-idle", 1)) == []
    )  # a cut upload stores nothing


def test_config_only_pose_stream_ends_after_the_idle_timeout_and_frees_its_slot(short_idle, idle_clients):
    s = short_idle  # one pose stream at a time
    config = pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-a"]))
    call = finished(idle_clients.open(s.client.localizer.StreamPoses, config, metadata=s.client.metadata))
    assert call.code() == grpc.StatusCode.DEADLINE_EXCEEDED, (call.code(), call.details())
    assert "idle timeout of 1 s" in call.details(), call.details()
    wait_until(lambda: s.localizer_service.active_streams == 0, 20, "the pose stream slot's release")
    answers = list(s.client.stream_poses(["obj-a"], iter([frame()])))  # the one slot serves the next client
    assert [a.frame_id for a in answers] == ["0"]


@pytest.mark.parametrize("server", ["mapper", "localizer"])
def test_liveness_stays_serving_while_the_store_is_unreachable(long_idle, monkeypatch, server):
    s = long_idle
    grpc_server, service = getattr(s, server), getattr(s, f"{server}_service")
    name = {"mapper": "onepose.v1.Mapper", "localizer": "onepose.v1.Localizer"}[server]

    def unreachable() -> None:
        raise StoreUnavailable("store unreachable (test)")

    monkeypatch.setattr(service.store, "ping", unreachable)
    wait_until(lambda: health_status(grpc_server.port, READINESS) == NOT_SERVING, 20, "readiness to drop")
    assert health_status(grpc_server.port, name) == NOT_SERVING
    assert health_status(grpc_server.port, "") == SERVING  # the process itself still serves
    monkeypatch.undo()
    wait_until(lambda: health_status(grpc_server.port, READINESS) == SERVING, 20, "readiness to return")


@pytest.mark.parametrize("server", ["mapper", "localizer"])
def test_probes_ask_readiness_and_liveness_by_name(server):
    """k8s restarts on liveness only, readiness and compose's `service_healthy` follow the store."""
    (deployment,) = [
        d
        for d in yaml.safe_load_all((REPO / "deploy" / "k8s" / f"{server}.yaml").read_text())
        if d["kind"] == "Deployment"
    ]
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    assert container["readinessProbe"]["grpc"]["service"] == READINESS
    for probe in ("livenessProbe", "startupProbe"):
        assert container[probe]["grpc"].get("service", "") == LIVENESS, probe
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    assert compose["services"][server]["healthcheck"]["test"][-1] == READINESS
