"""One replica as several server processes on one address: a localizer process holds about one core however
many it may use, because its per-frame work (gRPC's sync machinery, thread hand-overs, the handler) runs
under one interpreter lock. `bench/results/loadtest_ar` measures it.

Each child is the single-process server (`python -m services.<role>`, one process) bound to the same address;
gRPC sets SO_REUSEPORT on Linux, so the kernel spreads new connections over the children and a stream stays
on its connection's process. The children share the CPUs out: torch threads and estimator slots are divided
between them. This parent loads no torch and serves no RPC. It forwards SIGTERM/SIGINT, replaces a child that
dies after running a while, ends the replica (exit 1) when one dies within `CRASH_LOOP_S` of its start
(a crash loop is the orchestrator's to report), and serves the children's Prometheus metrics merged
(prometheus_client's multiprocess mode: counters and histograms summed, gauges summed over live children).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from .config import ServiceConfig, env_of
from .cpus import available_cpus

log = logging.getLogger("onepose.processes")

CRASH_LOOP_S = 30.0  # a child that exits sooner after its start (it imports torch first) ends the replica
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"  # read by prometheus_client when a child imports it
_PR_SET_PDEATHSIG = 1


def process_count(config: ServiceConfig) -> int:
    return config.localizer_processes or available_cpus()


def reserve_port(address: str) -> tuple[str, socket.socket | None]:
    """`address` with a concrete port. Port 0 picks a free one, held by a bound (not listening) SO_REUSEPORT
    socket until the children have bound it too; the caller closes the returned socket."""
    host, _, port = address.rpartition(":")
    if int(port):
        return address, None
    bare = host.strip("[]")
    sock = socket.socket(socket.AF_INET6 if ":" in bare else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((bare, 0))
    return f"{host}:{sock.getsockname()[1]}", sock


def child_env(config: ServiceConfig, processes: int, address: str, metrics_dir: str | None) -> dict[str, str]:
    """The settings of one child: one process, the resolved address, no metrics endpoint of its own, and its
    share of the CPUs where the operator left the counts to the service."""
    cpus = available_cpus()
    threads = config.torch_threads or max(1, cpus // processes)
    slots = config.estimate_slots or max(1, cpus // threads // processes)
    env = {
        **os.environ,
        **env_of(
            localizer_processes=1,
            localizer_addr=address,
            metrics_port=0,
            torch_threads=threads,
            estimate_slots=slots,
        ),
    }
    if metrics_dir:
        env[MULTIPROC_ENV] = metrics_dir
    return env


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies, so no orphan keeps serving the port."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class Replica:
    """The children of one replica and what the parent does with them."""

    def __init__(
        self, role: str, config: ServiceConfig, processes: int, address: str, metrics_dir: str | None
    ):
        self.command = [sys.executable, "-m", f"services.{role}"]
        self.env = child_env(config, processes, address, metrics_dir)
        self.metrics_dir = metrics_dir
        self.grace_s = config.grace_s
        self.children: dict[subprocess.Popen, float] = {}  # child -> its start time
        for _ in range(processes):
            self.spawn()

    def spawn(self) -> None:
        child = subprocess.Popen(self.command, env=self.env, preexec_fn=_die_with_parent)
        self.children[child] = time.monotonic()

    def reap(self) -> bool:
        """Replaces the children that died after running a while; False when one died soon after its start."""
        for child, started in list(self.children.items()):
            if child.poll() is None:
                continue
            del self.children[child]
            self.forget(child.pid)
            uptime = time.monotonic() - started
            fields = {"pid": child.pid, "exit_code": child.returncode, "uptime_s": round(uptime, 1)}
            if uptime < CRASH_LOOP_S:
                log.error("server process died right after its start", extra={"fields": fields})
                return False
            log.warning("server process died; starting another", extra={"fields": fields})
            self.spawn()
        return True

    def forget(self, pid: int) -> None:
        if self.metrics_dir:
            from prometheus_client import multiprocess

            multiprocess.mark_process_dead(pid, self.metrics_dir)

    def stop(self) -> None:
        """SIGTERM to every child (each drains its streams within the grace), SIGKILL to the late ones."""
        for child in self.children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s + 10
        for child in self.children:
            try:
                child.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


def serve_processes(role: str, config: ServiceConfig, address: str) -> int:
    """Run `process_count(config)` servers of `role` on `address` until SIGTERM/SIGINT; returns the exit code
    (1 when a child crashed right after its start)."""
    processes = process_count(config)
    address, reservation = reserve_port(address)
    metrics_dir = tempfile.mkdtemp(prefix="onepose-metrics-") if config.metrics_port else None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    replica = Replica(role, config, processes, address, metrics_dir)
    log.info(f"{role} serving from {processes} processes", extra={"fields": {"address": address}})
    if metrics_dir:
        from prometheus_client import CollectorRegistry, multiprocess, start_http_server

        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=metrics_dir)
        start_http_server(config.metrics_port, registry=registry)
    healthy = True
    try:
        while healthy and not stop.wait(0.5):
            healthy = replica.reap()
    finally:
        replica.stop()
        if reservation:
            reservation.close()
        if metrics_dir:
            shutil.rmtree(Path(metrics_dir), ignore_errors=True)
    return 0 if healthy else 1
