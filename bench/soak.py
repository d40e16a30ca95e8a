"""Soak test of the services on loopback: mixed traffic for a bounded time while processes are killed.

    python bench/soak.py --out bench/results/soak [--minutes 30] [--deployments embedded distributed]

Per deployment (embedded: file store + in-process queue; distributed: Redis + RQ worker + the S3 test
server, moto), the mapper, the localizer (and the worker) run as separate processes, and these actors run
at once until the time is up:

- uploads of new objects and replacements of ready ones (while at most two objects map);
- races: two uploads of one new id at once, or two replacements of one object (exactly one may win);
- uploads cut short: cancelled by the client or past their deadline after a few frames, and upload
  streams that send nothing (the server must end them);
- pose streams that idle (config only, or nothing), and streams that send frames, then cancel or end;
- Localize bursts on ready objects, deletes of random objects (mapping ones included);
- health checks of both servers every 0.2 s;
- a killer: `kill -9` of a random server process every few minutes, restarted after a second or two.

Then traffic stops, every process is brought back, the objects settle (bounded), and the checks run:
every object READY or FAILED with a reason, every READY object localizes a query frame, no cut-short
upload left anything visible, every race had one winner whose scan is the stored one, no stored file is
unreferenced, no unexpected status code (INTERNAL, UNKNOWN, DATA_LOSS), RSS of each process over time.
Caches are bounded small (128 MiB of bundles, 8 engines), so that they fill within minutes and a growing RSS
after that is a leak. Prints a table per deployment and writes OUT/DEPLOYMENT.md and OUT/DEPLOYMENT.json
(with the machine) as each deployment ends.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
from common import REPO, machine_info, write_results
from grpc_health.v1 import health_pb2, health_pb2_grpc

from onepose.evaluation.viz import markdown_table
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo
from services.client.client import OnePoseClient, sequence_frames
from services.common import catalog
from services.common.api import box3d_to_proto, pb
from services.common.errors import CorruptRecord
from services.common.storage import KeyNotFound, store_from_url

TOKEN = "soak"
METADATA = (("authorization", f"Bearer {TOKEN}"),)
IDLE_TIMEOUT_S = 5.0
RECONCILE_S = 15.0
CACHE_BYTES = 128 * 1024 * 1024
UNEXPECTED = {"INTERNAL", "UNKNOWN", "DATA_LOSS"}
UNSETTLED = {pb.OBJECT_STATUS_UPLOADING, pb.OBJECT_STATUS_QUEUED, pb.OBJECT_STATUS_MAPPING}
FAKE_AWS = {"AWS_ACCESS_KEY_ID": "soak", "AWS_SECRET_ACCESS_KEY": "soak", "AWS_DEFAULT_REGION": "us-east-1"}


def code_name(e: grpc.RpcError) -> str:
    return e.code().name if isinstance(e, grpc.Call) and e.code() else "UNKNOWN"


# --- processes ---------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serving(address: str, timeout_s: float = 2.0) -> bool:
    with grpc.insecure_channel(address) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(), timeout=timeout_s
            )
            return reply.status == health_pb2.HealthCheckResponse.SERVING
        except grpc.RpcError:
            return False


@dataclass
class Role:
    """One server process, restartable (each start is a new pid: RSS is summarised per pid)."""

    name: str
    command: list[str]
    env: dict[str, str]
    log: Path
    address: str = ""  # health-checked after a start; empty: no gRPC server (the RQ worker)
    proc: subprocess.Popen | None = None

    def start(self) -> None:
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(
                self.command,
                cwd=REPO,
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group, killed as a whole
            )
        deadline = time.time() + 120
        while self.address and not serving(self.address):
            if self.proc.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"{self.name} did not start: {self.log.read_text()[-2000:]}")
            time.sleep(0.3)

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.alive():
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class Deployment:
    """The processes of one deployment; `killable` roles are the ones the killer picks from."""

    def __init__(self, kind: str, work: Path):
        self.kind, self.work = kind, work
        (work / "logs").mkdir(parents=True, exist_ok=True)
        self.helpers: list[subprocess.Popen] = []
        env = {
            **os.environ,
            "ONEPOSE_AUTH_TOKENS": TOKEN,
            "ONEPOSE_STREAM_IDLE_TIMEOUT_S": str(IDLE_TIMEOUT_S),
            "ONEPOSE_RECONCILE_INTERVAL_S": str(RECONCILE_S),
            "ONEPOSE_SWEEP_INTERVAL_S": str(RECONCILE_S),
            "ONEPOSE_UPLOAD_STALE_S": "60",
            "ONEPOSE_JOB_TIMEOUT_S": "900",
            "ONEPOSE_VERSION_TTL_S": "1",
            # bounded caches, reached within minutes: after that a growing RSS is a leak, not a cache
            "ONEPOSE_CACHE_BYTES": str(CACHE_BYTES),
            "ONEPOSE_MAX_ENGINES": "8",
            "ONEPOSE_LOG_LEVEL": "WARNING",
            "ONEPOSE_METRICS_PORT": "0",
            "TQDM_DISABLE": "1",
        }
        if kind == "embedded":
            env |= {"ONEPOSE_STORE": f"file://{work / 'store'}", "ONEPOSE_QUEUE": "inprocess"}
        else:
            env |= FAKE_AWS | self._start_redis_and_s3()
        self.store = store_from_url(env["ONEPOSE_STORE"], env.get("ONEPOSE_S3_ENDPOINT", ""))
        self.mapper_addr = f"127.0.0.1:{free_port()}"
        self.localizer_addr = f"127.0.0.1:{free_port()}"
        env |= {"ONEPOSE_MAPPER_ADDR": self.mapper_addr, "ONEPOSE_LOCALIZER_ADDR": self.localizer_addr}
        python = sys.executable
        self.roles = [
            Role(
                "mapper", [python, "-m", "services.mapper"], env, work / "logs/mapper.log", self.mapper_addr
            ),
            Role(
                "localizer",
                [python, "-m", "services.localizer"],
                env,
                work / "logs/localizer.log",
                self.localizer_addr,
            ),
        ]
        if kind == "distributed":  # second-scale heartbeats: a killed worker's job is taken up quickly
            worker_env = env | {
                "ONEPOSE_WORKER_HEARTBEAT_S": "2",
                "ONEPOSE_WORKER_HEARTBEAT_GRACE_S": "4",
                "ONEPOSE_WORKER_MAINTENANCE_S": "5",
                "ONEPOSE_WORKER_POLL_S": "2",
            }
            self.roles.append(
                Role("worker", [python, "-m", "services.mapper.worker"], worker_env, work / "logs/worker.log")
            )

    def _start_redis_and_s3(self) -> dict[str, str]:
        redis_port, s3_port = free_port(), free_port()
        redis_bin = shutil.which("redis-server")
        moto_bin = shutil.which("moto_server") or shutil.which(
            "moto_server", path=str(Path(sys.executable).parent)
        )
        if not redis_bin or not moto_bin:
            raise SystemExit("the distributed deployment needs redis-server and moto_server on PATH")
        logs = self.work / "logs"
        cmd = [
            redis_bin,
            "--port",
            str(redis_port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
        ]
        self.helpers.append(
            subprocess.Popen(cmd, stdout=open(logs / "redis.log", "wb"), stderr=subprocess.STDOUT)
        )
        s3 = [moto_bin, "-H", "127.0.0.1", "-p", str(s3_port)]
        self.helpers.append(
            subprocess.Popen(s3, stdout=open(logs / "moto.log", "wb"), stderr=subprocess.STDOUT)
        )
        endpoint = f"http://127.0.0.1:{s3_port}"
        for _ in range(100):
            try:
                with urllib.request.urlopen(endpoint, timeout=1):
                    break
            except OSError:
                time.sleep(0.2)
        for key, value in FAKE_AWS.items():
            os.environ.setdefault(key, value)
        store_from_url("s3://soak/objects-store", endpoint, create_bucket=True)
        return {
            "ONEPOSE_STORE": "s3://soak/objects-store",
            "ONEPOSE_S3_ENDPOINT": endpoint,
            "ONEPOSE_QUEUE": f"redis://127.0.0.1:{redis_port}/0",
        }

    def role(self, name: str) -> Role:
        return next(r for r in self.roles if r.name == name)

    def start(self) -> None:
        for role in self.roles:
            role.start()

    def stop(self) -> None:
        for role in self.roles:
            role.stop()
        for helper in self.helpers:
            helper.terminate()
            helper.wait(10)


# --- the record of what happened ---------------------------------------------------------------


class Ledger:
    """Every request's (kind, status code, latency), every event, violations, RSS samples."""

    def __init__(self, start: float):
        self.start = start
        self.lock = threading.Lock()
        self.codes: Counter = Counter()  # (kind, code)
        self.latency_ms: dict[str, list[float]] = defaultdict(list)  # kind -> latencies of OK answers
        self.events: list[tuple[float, str]] = []
        self.violations: list[str] = []
        self.rss: dict[str, list[tuple[float, int, float]]] = defaultdict(list)  # role -> (t, pid, MB)
        self.cut_short: list[str] = []  # ids of uploads cut short before any version of theirs existed
        self.races: list[dict] = []
        self.idle_open_s: dict[str, list[float]] = defaultdict(list)  # how long idle streams stayed open

    def request(self, kind: str, code: str, latency_ms: float | None = None) -> None:
        with self.lock:
            self.codes[kind, code] += 1
            if code == "OK" and latency_ms is not None:
                self.latency_ms[kind].append(latency_ms)

    def event(self, text: str) -> None:
        with self.lock:
            self.events.append((time.time() - self.start, text))

    def violation(self, text: str) -> None:
        with self.lock:
            self.violations.append(text)
        print("VIOLATION:", text, flush=True)


# --- traffic -----------------------------------------------------------------------------------


class Traffic:
    """The actors of one deployment; each runs in its own thread until `stop` is set."""

    def __init__(self, deployment: Deployment, ledger: Ledger, scans: list, query, seed: int):
        self.d, self.ledger = deployment, ledger
        self.scans, self.query = scans, query
        self.query_frames = list(sequence_frames(query, with_pose=False))
        self.stop = threading.Event()
        self.rng = random.Random(seed)
        self.rng_lock = threading.Lock()
        self.counter = 0

    # helpers

    def client(self) -> OnePoseClient:
        return OnePoseClient(self.d.mapper_addr, self.d.localizer_addr, token=TOKEN)

    def uniform(self, a: float, b: float) -> float:
        with self.rng_lock:
            return self.rng.uniform(a, b)

    def choice(self, items: list):
        with self.rng_lock:
            return self.rng.choice(items)

    def new_id(self, prefix: str) -> str:
        with self.rng_lock:
            self.counter += 1
            return f"{prefix}-{self.counter:04d}"

    def pause(self, a: float, b: float) -> bool:
        """Sleep a random time; False once the soak is over."""
        return not self.stop.wait(self.uniform(a, b))

    def call(self, kind: str, fn: Callable[[], object]):
        """fn() timed and recorded under `kind`; returns (result or None, code)."""
        t0 = time.perf_counter()
        try:
            result = fn()
        except grpc.RpcError as e:
            self.ledger.request(kind, code_name(e))
            if code_name(e) in UNEXPECTED:
                self.ledger.violation(f"{kind}: {code_name(e)} {e.details()}")
            return None, code_name(e)
        self.ledger.request(kind, "OK", (time.perf_counter() - t0) * 1000)
        return result, "OK"

    def objects(self, client: OnePoseClient) -> list[pb.ObjectInfo]:
        found, code = self.call("ListObjects", lambda: list(client.list_objects()))
        return found or []

    def ready_ids(self, client: OnePoseClient, prefix: str = "") -> list[str]:
        return [
            o.object_id
            for o in self.objects(client)
            if o.status == pb.OBJECT_STATUS_READY and o.object_id.startswith(prefix)
        ]

    def upload(self, client: OnePoseClient, object_id: str, scan_index: int, replace: bool = False):
        scan = self.scans[scan_index]
        return self.call(
            "UploadScan",
            lambda: client.register_scan(
                scan, object_id, name=f"scan{scan_index}", replace=replace, progress=False
            ),
        )

    def forever(self, actor: Callable[[OnePoseClient], None]) -> Callable[[], None]:
        """Runs `actor` in a loop with a fresh client each round (a reconnect, as a phone does)."""

        def loop() -> None:
            while not self.stop.is_set():
                with self.client() as client:
                    try:
                        actor(client)
                    except Exception as e:  # an actor's own bug must not end the soak silently
                        self.ledger.violation(f"actor {actor.__name__} raised {e!r}")
                        self.stop.wait(1)

        return loop

    # actors

    def uploads(self, client: OnePoseClient) -> None:
        if not self.pause(15, 35):
            return
        busy = [o for o in self.objects(client) if o.status in UNSETTLED]
        if len(busy) >= 2:  # the mapper is at most two jobs behind
            return
        ready = self.ready_ids(client, "obj-")
        if ready and self.uniform(0, 1) < 0.3:
            object_id = self.choice(ready)
            _, code = self.upload(client, object_id, self.choice([0, 1]), replace=True)
            self.ledger.event(f"replace {object_id}: {code}")
        else:
            object_id = self.new_id("obj")
            _, code = self.upload(client, object_id, self.choice([0, 1]))
            self.ledger.event(f"upload {object_id}: {code}")

    def races(self, client: OnePoseClient) -> None:
        """Two uploads of one id at once, from two connections: one wins, the other is refused."""
        if not self.pause(90, 150):
            return
        existing = self.ready_ids(client, "race-")
        replace = bool(existing) and self.uniform(0, 1) < 0.5
        object_id = self.choice(existing) if replace else self.new_id("race")
        barrier, outcomes = threading.Barrier(2), {}

        def one(index: int) -> None:
            with self.client() as own:
                barrier.wait()
                outcomes[index] = self.upload(own, object_id, index, replace=replace)[1]

        threads = [threading.Thread(target=one, args=(i,)) for i in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        self.ledger.races.append(
            {"object_id": object_id, "replace": replace, "codes": [outcomes[0], outcomes[1]]}
        )
        self.ledger.event(f"race {object_id} replace={replace}: {outcomes}")
        winners = [i for i in (0, 1) if outcomes[i] == "OK"]
        if len(winners) == 2:
            self.ledger.violation(f"race on {object_id}: both uploads succeeded")
        losers = [outcomes[i] for i in (0, 1) if outcomes[i] != "OK"]
        if winners and any(
            code not in ("ALREADY_EXISTS", "ABORTED", "FAILED_PRECONDITION") for code in losers
        ):
            self.ledger.violation(f"race on {object_id}: the loser got {losers}")
        if len(winners) == 1:
            self.ledger.races[-1]["winner"] = f"scan{winners[0]}"

    def cut_short_uploads(self, client: OnePoseClient) -> None:
        """Header and a few frames of a new object, never the end: cancelled, or past the deadline."""
        if not self.pause(20, 45):
            return
        object_id = self.new_id("cut")
        scan = self.scans[0]
        frames = list(sequence_frames(scan, with_pose=True))[: int(self.uniform(1, 8))]
        header = pb.ScanHeader(
            object_id=object_id, name="cut", box=box3d_to_proto(scan.box), feature="xfeat", expect_end=True
        )
        held = threading.Event()

        def requests() -> Iterator[pb.UploadScanRequest]:
            yield pb.UploadScanRequest(header=header)
            for frame in frames:
                yield pb.UploadScanRequest(frame=frame)
            held.wait(60)  # the client stalls: no end message

        how = self.choice(["cancel", "deadline"])
        timeout = self.uniform(1, 3) if how == "deadline" else None
        future = client.mapper.UploadScan.future(requests(), metadata=METADATA, timeout=timeout)
        if how == "cancel":
            self.stop.wait(self.uniform(1, 3))
            future.cancel()
        try:
            future.result(timeout=30)
            self.ledger.request("UploadScan (cut short)", "OK")
            self.ledger.violation(f"upload {object_id} cut short ({how}) answered OK")
        except grpc.FutureCancelledError:
            self.ledger.request("UploadScan (cut short)", "CANCELLED")
        except grpc.RpcError as e:
            self.ledger.request("UploadScan (cut short)", code_name(e))
        finally:
            held.set()
        self.ledger.cut_short.append(object_id)

    def idle_streams(self, client: OnePoseClient) -> None:
        """Streams that send nothing (or a pose stream's config only): the server ends them."""
        if not self.pause(10, 25):
            return
        kind = self.choice(["StreamPoses (config only)", "StreamPoses (nothing)", "UploadScan (nothing)"])
        held = threading.Event()
        ready = self.ready_ids(client)

        def requests(first: list) -> Iterator:
            yield from first
            held.wait(120)

        t0 = time.perf_counter()
        try:
            if kind == "UploadScan (nothing)":
                client.mapper.UploadScan(requests([]), metadata=METADATA, timeout=60)
            else:
                config = (
                    [pb.StreamPosesRequest(config=pb.StreamConfig(object_ids=ready[:1]))] if ready else []
                )
                first = config if kind == "StreamPoses (config only)" else []
                for _ in client.localizer.StreamPoses(requests(first), metadata=METADATA, timeout=60):
                    pass
            code = "OK"
        except grpc.RpcError as e:
            code = code_name(e)
        finally:
            held.set()
        waited = time.perf_counter() - t0
        self.ledger.request(kind, code, waited * 1000)
        if code == "DEADLINE_EXCEEDED":  # the server ended it (or, past 60 s, the client's own deadline)
            if waited > IDLE_TIMEOUT_S + 10:
                self.ledger.violation(f"{kind}: an idle stream stayed open {waited:.0f} s")
            with self.ledger.lock:
                self.ledger.idle_open_s[kind].append(waited)

    def streams(self, client: OnePoseClient) -> None:
        """A pose stream at 5 fps for a few seconds, then cancelled or ended by the client."""
        ready = self.ready_ids(client)
        if not ready:
            self.stop.wait(3)
            return
        object_id, n_frames = self.choice(ready), int(self.uniform(20, 150))
        cancel_after = self.uniform(1, 10) if self.uniform(0, 1) < 0.4 else None

        def frames() -> Iterator[pb.Frame]:
            for i in range(n_frames):
                if self.stop.is_set():
                    return
                frame = pb.Frame()
                frame.CopyFrom(self.query_frames[i % len(self.query_frames)])
                frame.frame_id = f"s{i}"
                yield frame
                time.sleep(0.2)

        call = client.stream_poses([object_id], frames(), box_source=pb.BOX_SOURCE_FRAME)
        if cancel_after:
            threading.Timer(cancel_after, call.cancel).start()
        statuses: Counter = Counter()
        try:
            for response in call:
                statuses[pb.PoseStatus.Name(response.status) if response.status else "answered"] += 1
            code = "OK"
        except grpc.RpcError as e:
            code = code_name(e)
        self.ledger.request("StreamPoses", code)
        if code not in ("OK", "CANCELLED"):
            self.stop.wait(1)  # the localizer is down or refused: reconnect a second later, as a phone does
        with self.ledger.lock:
            self.ledger.codes["stream frames", "answered"] += sum(statuses.values())

    def localize_bursts(self, client: OnePoseClient) -> None:
        if not self.pause(3, 10):
            return
        ready = self.ready_ids(client)
        if not ready:
            return
        for _ in range(int(self.uniform(3, 10))):
            object_id, frame = self.choice(ready), self.choice(self.query_frames)
            response, code = self.call(
                "Localize",
                lambda o=object_id, f=frame: client.localize(
                    o, f, box_source=pb.BOX_SOURCE_FRAME, timeout=30
                ),
            )
            if response is not None:
                with self.ledger.lock:
                    self.ledger.codes["Localize pose", pb.PoseStatus.Name(response.result.status)] += 1

    def deletes(self, client: OnePoseClient) -> None:
        if not self.pause(60, 120):
            return
        objects = [o for o in self.objects(client) if o.object_id.startswith("obj-")]
        if len(objects) <= 2:
            return
        mapping = [o for o in objects if o.status in UNSETTLED]
        target = self.choice(mapping if mapping and self.uniform(0, 1) < 0.5 else objects)
        _, code = self.call("DeleteObject", lambda: client.delete_object(target.object_id))
        self.ledger.event(f"delete {target.object_id} ({pb.ObjectStatus.Name(target.status)}): {code}")

    def health(self) -> None:
        channels = {name: grpc.insecure_channel(addr) for name, addr in self.addresses().items()}
        stubs = {name: health_pb2_grpc.HealthStub(c) for name, c in channels.items()}
        while not self.stop.wait(0.2):
            for name, stub in stubs.items():
                self.call(
                    f"health {name}", lambda s=stub: s.Check(health_pb2.HealthCheckRequest(), timeout=2)
                )
        for c in channels.values():
            c.close()

    def addresses(self) -> dict[str, str]:
        return {"mapper": self.d.mapper_addr, "localizer": self.d.localizer_addr}

    def killer(self, every_s: tuple[float, float]) -> None:
        while self.pause(*every_s):
            role = self.d.role(self.choice([r.name for r in self.d.roles]))
            role.kill()
            self.ledger.event(f"kill -9 {role.name}")
            self.stop.wait(self.uniform(1, 3))
            role.start()
            self.ledger.event(f"restarted {role.name}")

    def rss(self) -> None:
        while not self.stop.wait(5):
            for role in self.d.roles:
                if role.alive():
                    mb = rss_mb(role.proc.pid)
                    if mb is not None:
                        with self.ledger.lock:
                            self.ledger.rss[role.name].append(
                                (time.time() - self.ledger.start, role.proc.pid, mb)
                            )

    def run(self, seconds: float, kill_every_s: tuple[float, float]) -> None:
        threads = [threading.Thread(target=self.health), threading.Thread(target=self.rss)]
        threads.append(threading.Thread(target=self.killer, args=(kill_every_s,)))
        actors = [self.uploads, self.races, self.cut_short_uploads, self.localize_bursts, self.deletes]
        actors += [self.idle_streams] * 3 + [self.streams]
        threads += [threading.Thread(target=self.forever(actor)) for actor in actors]
        for t in threads:
            t.start()
        self.stop.wait(seconds)
        self.stop.set()
        for t in threads:
            t.join()


# --- the checks at the end ---------------------------------------------------------------------


def settle(d: Deployment, ledger: Ledger, limit_s: float) -> list[pb.ObjectInfo]:
    """Every process back, then wait until no object uploads, queues or maps (at most limit_s)."""
    for role in d.roles:
        if not role.alive():
            role.start()
    deadline = time.time() + limit_s
    with OnePoseClient(d.mapper_addr, d.localizer_addr, token=TOKEN) as client:
        while True:
            try:
                objects = list(client.list_objects())
            except grpc.RpcError:
                objects = None
            if objects is not None and not any(o.status in UNSETTLED for o in objects):
                return objects
            if time.time() > deadline:
                stuck = [o.object_id for o in objects or [] if o.status in UNSETTLED]
                ledger.violation(f"not settled after {limit_s:.0f} s: {stuck}")
                return objects or []
            time.sleep(2)


def orphan_keys(store) -> list[str]:
    """Stored files that no record references: strict, since nothing runs any more."""
    orphans = []
    for key in store.list("objects/"):
        object_id, part = key.split("/")[1], key.split("/")[2]
        if part == "manifest.json":
            continue
        try:
            record = catalog.read_record(store, object_id)
        except (KeyNotFound, CorruptRecord):
            orphans.append(key)
            continue
        referenced = {f"v{v:06d}" for v in {*record.versions, record.version, record.pending_version} - {0}}
        if part not in referenced:
            orphans.append(key)
    return orphans


def check(d: Deployment, ledger: Ledger, traffic: Traffic, objects: list[pb.ObjectInfo]) -> dict:
    statuses = Counter(pb.ObjectStatus.Name(o.status) for o in objects)
    with OnePoseClient(d.mapper_addr, d.localizer_addr, token=TOKEN) as client:
        for o in objects:
            if o.status == pb.OBJECT_STATUS_FAILED and not o.error:
                ledger.violation(f"{o.object_id} FAILED without a reason")
            if o.status == pb.OBJECT_STATUS_READY:
                poses = []
                for frame in traffic.query_frames[:3]:
                    try:
                        r = client.localize(o.object_id, frame, box_source=pb.BOX_SOURCE_FRAME)
                        poses.append(r.result.status == pb.POSE_STATUS_OK)
                    except grpc.RpcError as e:
                        ledger.violation(
                            f"READY {o.object_id} does not localize: {code_name(e)} {e.details()}"
                        )
                        break
                if poses and not any(poses):
                    ledger.violation(f"READY {o.object_id} finds no pose in 3 query frames")
        listed = {o.object_id for o in objects}
        for object_id in ledger.cut_short:
            if object_id in listed:
                ledger.violation(f"upload {object_id} was cut short, but the object exists")
        for race in ledger.races:
            winner = race.get("winner")
            if winner and race["object_id"] in listed:
                info = next(o for o in objects if o.object_id == race["object_id"])
                if info.name != winner and not race["replace"]:
                    ledger.violation(
                        f"race {race['object_id']}: stored {info.name}, the winner sent {winner}"
                    )
    time.sleep(RECONCILE_S + 5)  # a reconcile round sweeps what a kill left behind
    orphans = orphan_keys(d.store)
    if orphans:
        ledger.violation(f"{len(orphans)} unreferenced files: {orphans[:5]}")
    return {"objects": dict(statuses), "orphans": orphans}


def rss_summary(ledger: Ledger) -> list[dict]:
    """Per process incarnation of 5 min or more: RSS after 1/3 of its life, at its end, and the peak."""
    rows = []
    for role, samples in ledger.rss.items():
        by_pid: dict[int, list[tuple[float, float]]] = defaultdict(list)
        for t, pid, mb in samples:
            by_pid[pid].append((t, mb))
        for pid, series in by_pid.items():
            t = np.array([s[0] for s in series])
            if len(t) < 2 or t[-1] - t[0] < 300:
                continue
            mb = np.array([s[1] for s in series])
            third = mb[t >= t[0] + (t[-1] - t[0]) / 3][0]
            rows.append(
                {
                    "role": role,
                    "pid": pid,
                    "minutes": round(float(t[-1] - t[0]) / 60, 1),
                    "rss_third_mb": round(float(third), 1),
                    "rss_end_mb": round(float(mb[-1]), 1),
                    "rss_peak_mb": round(float(mb.max()), 1),
                }
            )
    return rows


def percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if values else None


def soak(kind: str, minutes: float, work: Path, scans: list, query, seed: int) -> dict:
    d = Deployment(kind, work / kind)
    start = time.time()
    ledger = Ledger(start)
    try:
        d.start()
        traffic = Traffic(d, ledger, scans, query, seed)
        kill_every = (120.0, 300.0) if minutes >= 10 else (40.0, 80.0)
        traffic.run(minutes * 60, kill_every)
        objects = settle(d, ledger, limit_s=900)
        outcome = check(d, ledger, traffic, objects)
    finally:
        d.stop()
    latency = {
        kind: {"n": len(v), "p50": percentile(v, 50), "p99": percentile(v, 99), "max": percentile(v, 100)}
        for kind, v in ledger.latency_ms.items()
    }
    return {
        "deployment": kind,
        "minutes": minutes,
        "cache_mib": CACHE_BYTES // 2**20,
        "wall_s": round(time.time() - start, 1),
        "requests": [{"kind": k, "code": c, "n": n} for (k, c), n in sorted(ledger.codes.items())],
        "latency_ms": latency,
        "events": ledger.events,
        "races": ledger.races,
        "cut_short": len(ledger.cut_short),
        "idle_open_s": {k: {"n": len(v), "max": round(max(v), 1)} for k, v in ledger.idle_open_s.items()},
        "rss": rss_summary(ledger),
        "rss_samples": {role: s for role, s in ledger.rss.items()},
        "violations": ledger.violations,
        **outcome,
    }


TITLE = "Soak: mixed traffic on loopback while processes are killed"


def table(columns: list[str], rows: list[list]) -> str:
    return markdown_table([dict(zip(columns, row, strict=True)) for row in rows], columns)


def report(result: dict) -> str:
    counts: dict[str, Counter] = defaultdict(Counter)
    for row in result["requests"]:
        counts[row["kind"]][row["code"]] += row["n"]
    rows = [
        [kind, ", ".join(f"{c} {n}" for c, n in sorted(codes.items()))]
        for kind, codes in sorted(counts.items())
    ]
    lat = result["latency_ms"]
    timing = [
        [kind, v["n"], v["p50"], v["p99"], v["max"]]
        for kind, v in sorted(lat.items())
        if kind.startswith(("health", "Localize", "ListObjects", "UploadScan", "DeleteObject"))
    ]
    kills = [text for _, text in result["events"] if text.startswith("kill")]
    killed = ", ".join(f"{text.removeprefix('kill -9 ')} {n}" for text, n in Counter(kills).items())
    rss = [
        [r["role"], r["pid"], r["minutes"], r["rss_third_mb"], r["rss_end_mb"], r["rss_peak_mb"]]
        for r in result["rss"]
    ]
    parts = [
        f"## {result['deployment']}: {result['minutes']} min of traffic "
        f"({result['wall_s']:.0f} s with settling)",
        f"Processes killed: {len(kills)} ({killed}). Uploads cut short: {result['cut_short']}. "
        f"Races: {len(result['races'])}. Objects at the end: {result['objects']}. "
        f"Unreferenced files: {len(result['orphans'])}. Localizer cache: {result['cache_mib']} MiB.",
        "**Requests by status code**",
        table(["request", "status codes"], rows),
        "**Latency of answered requests (ms)**",
        table(["request", "n", "p50", "p99", "max"], timing),
        "**How long idle streams stayed open (s)**",
        table(
            ["stream", "n", "max"], [[k, v["n"], v["max"]] for k, v in sorted(result["idle_open_s"].items())]
        ),
        "**RSS per process incarnation of 5 min or more (MB)**",
        table(["role", "pid", "minutes", "after 1/3", "end", "peak"], rss),
        "**Violations**: " + ("none" if not result["violations"] else ""),
    ]
    parts += [f"- {v}" for v in result["violations"]]
    return "\n\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/soak"))
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument(
        "--deployments", nargs="*", choices=["embedded", "distributed"], default=["embedded", "distributed"]
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="onepose-soak-"))
    print(f"work folder: {work}", flush=True)
    scan_a, query = (read_scan(p) for p in render_demo(work / "data-a", seed=5, n_scan=16, n_query=6))
    scan_b = read_scan(render_demo(work / "data-b", seed=5, n_scan=12, n_query=1)[0])
    results = []
    for kind in args.deployments:  # each deployment's results are written as soon as it ends
        results.append(soak(kind, args.minutes, work, [scan_a, scan_b], query, args.seed))
        args.out.mkdir(parents=True, exist_ok=True)  # the raw record first: a report bug loses nothing
        (args.out / f"{kind}.json").write_text(json.dumps(results[-1], default=float))
        record = {"machine": machine_info(), **results[-1]}
        write_results(args.out, kind, TITLE, report(results[-1]), record)
        print(report(results[-1]), flush=True)
    shutil.rmtree(work, ignore_errors=True)
    if any(r["violations"] for r in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
