"""A localizer of several processes on one address (services.common.processes), run as deployed
(`python -m services.localizer` on 127.0.0.1): connections spread over the processes, metrics merged, a dead
process replaced, SIGTERM stops them all, a crash at start ends the replica."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from onepose.core.bundle import bundle_to_bytes
from services.client.client import OnePoseClient, make_frame
from services.client.loadtest import loadtest
from services.common import processes
from services.common.api import pb, pb_grpc
from services.common.config import ServiceConfig, env_of
from services.common.storage import LocalStore
from tests.helpers.bundles import make_bundle
from tests.helpers.net import free_port
from tests.helpers.services import TOKEN, publish_object
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]
SERVING = health_pb2.HealthCheckResponse.SERVING
AUTH = [("authorization", f"Bearer {TOKEN}")]
START_S = 90.0  # generous bound on two processes importing torch on a loaded machine


def children_of(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
        except OSError:  # it ended meanwhile
            pass
    return sorted(found)


def socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    return inodes


def tcp_sockets(port: int, state: str) -> set[str]:
    """Inodes of the TCP sockets on local `port` in `state` (01: established, 0A: listening); gRPC listens on
    IPv6 sockets with IPv4-mapped addresses."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if int(cols[1].rpartition(":")[2], 16) == port and cols[3] == state:
                found.add(cols[9])
    return found


def established_connections(pid: int, port: int) -> int:
    """TCP connections accepted on `port` whose sockets process `pid` holds."""
    return len(socket_inodes(pid) & tcp_sockets(port, "01"))


def health_of_new_connection(address: str) -> int:
    """SERVING or not, over a connection of its own (a fresh channel shares none)."""
    with grpc.insecure_channel(address, options=[("grpc.use_local_subchannel_pool", 1)]) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status


def metric(port: int, name: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(name + " "))


class Replica:
    """`python -m services.localizer` with ONEPOSE_LOCALIZER_PROCESSES=2 and a published object."""

    def __init__(self, tmp_path: Path, **env: str):
        store = LocalStore(tmp_path / "store")
        box = SimpleNamespace(min=-np.ones(3), max=np.ones(3))
        publish_object(store, "obj-a", bundle_to_bytes(make_bundle()), box)
        self.port, self.metrics_port = free_port(), free_port()
        self.address = f"127.0.0.1:{self.port}"
        settings = {
            "ONEPOSE_STORE": f"file://{tmp_path / 'store'}",
            "ONEPOSE_LOCALIZER_PROCESSES": "2",
            "ONEPOSE_LOCALIZER_ADDR": self.address,
            "ONEPOSE_METRICS_PORT": str(self.metrics_port),
            "ONEPOSE_AUTH_TOKENS": TOKEN,
            "ONEPOSE_SHUTDOWN_GRACE_S": "2",
            **env,
        }
        self.log = tmp_path / "localizer.log"
        with self.log.open("w") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "services.localizer"],
                cwd=REPO,
                env={**os.environ, **settings},
                stdout=log,
                stderr=log,
            )
        self.started = time.monotonic()  # the children start right after

    def children(self) -> list[int]:
        return children_of(self.process.pid)

    def wait_serving(self) -> list[int]:
        """Both children, once each answers health on its own connections."""
        wait_until(lambda: len(self.children()) == 2, START_S, "two server processes")
        children = self.children()

        def each_serves() -> bool:
            try:
                return all(health_of_new_connection(self.address) == SERVING for _ in range(4)) and all(
                    socket_inodes(pid) & tcp_sockets(self.port, "0A") for pid in children
                )
            except grpc.RpcError:
                return False

        wait_until(each_serves, START_S, "both processes serving", poll_s=0.5)
        return children

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            self.process.wait(60)


@pytest.fixture
def replica(tmp_path) -> Iterator[Replica]:
    r = Replica(tmp_path)
    yield r
    r.stop()


class OpenStreams:
    """Configured pose streams that then send nothing, each on a connection of its own."""

    def __init__(self, address: str):
        self.address = address
        self._stop = threading.Event()
        self.channels: list[grpc.Channel] = []
        self.calls: list = []

    def requests(self) -> Iterator[pb.StreamPosesRequest]:
        yield pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=["obj-a"]))
        self._stop.wait()

    def open(self, count: int) -> None:
        for _ in range(count):
            channel = grpc.insecure_channel(self.address, options=[("grpc.use_local_subchannel_pool", 1)])
            stub = pb_grpc.LocalizerStub(channel)
            self.channels.append(channel)
            self.calls.append(
                stub.StreamPoses(self.requests(), metadata=[("authorization", f"Bearer {TOKEN}")])
            )

    def close(self) -> None:
        self._stop.set()
        for call in self.calls:
            call.cancel()
        for channel in self.channels:
            channel.close()


@pytest.fixture
def open_streams(replica) -> Iterator[OpenStreams]:
    streams = OpenStreams(replica.address)
    yield streams
    streams.close()


def test_each_child_gets_a_share_of_the_cpus(monkeypatch):
    monkeypatch.setattr(processes, "available_cpus", lambda: 4)
    config = ServiceConfig()
    env = processes.child_env(config, 2, "127.0.0.1:5000", None)
    assert env["ONEPOSE_LOCALIZER_PROCESSES"] == "1" and env["ONEPOSE_LOCALIZER_ADDR"] == "127.0.0.1:5000"
    assert (env["ONEPOSE_TORCH_THREADS"], env["ONEPOSE_ESTIMATE_SLOTS"]) == ("2", "1")
    assert env["ONEPOSE_METRICS_PORT"] == "0" and processes.MULTIPROC_ENV not in env
    chosen = processes.child_env(config.__class__(), 4, "127.0.0.1:5000", "/tmp/metrics")
    assert (chosen["ONEPOSE_TORCH_THREADS"], chosen["ONEPOSE_ESTIMATE_SLOTS"]) == ("1", "1")
    assert chosen[processes.MULTIPROC_ENV] == "/tmp/metrics"
    monkeypatch.setenv("ONEPOSE_TORCH_THREADS", "3")  # the operator's choice stands
    assert processes.child_env(ServiceConfig(), 2, "127.0.0.1:5000", None)["ONEPOSE_TORCH_THREADS"] == "3"
    assert env_of(auth_tokens=("a", "b"), grace_s=2.5) == {
        "ONEPOSE_AUTH_TOKENS": "a,b",
        "ONEPOSE_SHUTDOWN_GRACE_S": "2.5",
    }


def test_port_zero_is_reserved_for_the_children():
    address, reservation = processes.reserve_port("127.0.0.1:0")
    try:
        port = int(address.rpartition(":")[2])
        assert port > 0 and reservation is not None
    finally:
        reservation.close()
    assert processes.reserve_port("127.0.0.1:5000") == ("127.0.0.1:5000", None)


def test_connections_spread_over_both_processes_and_metrics_are_merged(replica, open_streams):
    children = replica.wait_serving()
    open_streams.open(16)  # all 16 on one process: a chance of 2 in 65536 with the kernel's hash
    wait_until(lambda: metric(replica.metrics_port, "onepose_active_streams") == 16, 30, "16 open streams")
    per_child = [established_connections(pid, replica.port) for pid in children]
    assert sum(per_child) >= 16 and min(per_child) > 0, per_child
    assert replica.children() == children


def test_the_load_generators_streams_spread_over_both_processes(replica):
    children = replica.wait_serving()
    K = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    frame = make_frame(np.zeros((48, 64, 3), np.uint8), K, "blank", box=np.array([0, 0, 64, 48.0]))
    seen: list[list[int]] = []

    def count_while_running() -> None:
        try:
            wait_until(lambda: sum(established_connections(pid, replica.port) for pid in children) >= 12, 30)
        except AssertionError:
            return
        seen.append([established_connections(pid, replica.port) for pid in children])

    counter = threading.Thread(target=count_while_running)
    counter.start()
    with OnePoseClient(None, replica.address, token=TOKEN) as client:
        result = loadtest(client, "obj-a", [frame], 12, 5, 6, box_source=pb.BOX_SOURCE_FRAME)
    counter.join()
    assert result["errors"] == {} and result["processed"] > 0
    assert seen, "the 12 streams never held 12 connections: they shared"
    assert min(seen[0]) > 0, seen  # all 12 on one process by a chance of 1 in 2048


def test_a_dead_process_is_replaced_and_the_replica_keeps_serving(replica, open_streams):
    first, second = replica.wait_serving()
    open_streams.open(8)
    wait_until(lambda: metric(replica.metrics_port, "onepose_active_streams") == 8, 30, "8 open streams")
    on_first = established_connections(first, replica.port)
    time.sleep(max(0.0, replica.started + processes.CRASH_LOOP_S + 1 - time.monotonic()))  # past a crash loop
    os.kill(first, signal.SIGKILL)
    replacement = wait_until(
        lambda: [pid for pid in replica.children() if pid not in (first, second)], START_S, "a new process"
    )
    assert second in replica.children() and replica.process.poll() is None
    # the dead process's streams are no longer counted; the survivor's stay open
    wait_until(
        lambda: metric(replica.metrics_port, "onepose_active_streams") == 8 - on_first,
        30,
        "streams recounted",
    )
    assert replica.wait_serving() == sorted([second, *replacement])


def test_sigterm_stops_every_process(replica):
    children = replica.wait_serving()
    replica.process.send_signal(signal.SIGTERM)
    assert replica.process.wait(60) == 0
    assert not [pid for pid in children if Path(f"/proc/{pid}").exists()]


def test_a_process_that_fails_at_start_ends_the_replica(tmp_path):
    broken = Replica(tmp_path, ONEPOSE_STORE="ftp://nowhere/objects")
    try:
        assert broken.process.wait(START_S) == 1
        assert "died right after its start" in broken.log.read_text()
    finally:
        broken.stop()
