"""Integration tests of the mapper and localizer gRPC servers on 127.0.0.1 (real servers, real storage)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from onepose.core.bundle import bundle_from_bytes, bundle_to_bytes
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo
from services.client.client import (
    OnePoseClient,
    at_their_timestamps,
    make_frame,
    pose_matrix,
    sequence_frames,
)
from services.common import catalog
from services.common.api import matrix_to_pose, pb
from services.common.storage import LocalStore, S3Store
from services.localizer.service import LocalizerService
from tests.helpers.net import free_port
from tests.helpers.services import (
    TOKEN,
    Services,
    base_config,
    finished_rpcs,
    pose_error_cm,
    publish_object,
)
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("scans")
    scan_dir, query_dir = render_demo(root, seed=5, n_scan=24, n_query=6)
    return read_scan(scan_dir), read_scan(query_dir)


@pytest.fixture(scope="session")
def bundle_bytes(scans) -> bytes:
    """One bundle built by the library, published directly where a test is not about mapping."""
    return bundle_to_bytes(build_bundle(scans[0], MappingConfig(pair_matcher=PairMatcherConfig("nn"))))


@pytest.fixture
def services(tmp_path):
    s = Services(base_config("file://" + str(tmp_path / "store")))
    yield s
    s.stop()


@pytest.fixture
def ready(services, scans, bundle_bytes):
    """Services with one published object 'obj-a'."""
    publish_object(services.mapper_service.store, "obj-a", bundle_bytes, scans[0].box)
    return services


def query_frames(scans, with_box: bool = True) -> list[pb.Frame]:
    return list(sequence_frames(scans[1], with_pose=False, with_box=with_box))


def assert_code(call, code: grpc.StatusCode, text: str):
    with pytest.raises(grpc.RpcError) as e:
        result = call()
        if hasattr(result, "__iter__") and not isinstance(result, (bytes, str)):
            list(result)
    assert e.value.code() == code, (e.value.code(), e.value.details())
    assert text in e.value.details(), e.value.details()


def test_register_map_localize_stream(services, scans):
    client = services.client
    upload = client.register_scan(scans[0], "obj-a", progress=False)
    assert upload.object.status == pb.OBJECT_STATUS_QUEUED and upload.object.pending_version == 1
    final = client.wait_for_job(upload.job_id, progress=False, timeout=300)
    assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
    info = client.get_object("obj-a")
    assert info.status == pb.OBJECT_STATUS_READY and info.version == 1 and info.stats.points > 300
    assert [o.object_id for o in client.list_objects()] == ["obj-a"]

    frames = query_frames(scans)
    response = client.localize("obj-a", frames[0], box_source=pb.BOX_SOURCE_FRAME)
    assert response.result.status == pb.POSE_STATUS_OK and response.result.object_version == 1
    assert pose_error_cm(response.result.pose, scans[1].T_cam_obj[0]) < 3
    assert response.timings.features_ms > 0 and response.timings.total_ms >= response.timings.features_ms

    turn = threading.Semaphore(1)

    def lockstep():
        for frame in frames:
            turn.acquire()
            yield frame

    answers = []
    for r in client.stream_poses(["obj-a"], lockstep()):
        answers.append(r)
        turn.release()
    assert [a.frame_id for a in answers] == [f.frame_id for f in frames]
    ok = [a for a in answers if a.results[0].status == pb.POSE_STATUS_OK]
    assert len(ok) >= 5
    for a in ok:
        assert pose_error_cm(a.results[0].pose, scans[1].T_cam_obj[int(a.frame_id)]) < 5


def test_health_reflection_and_auth(ready, scans):
    channel = grpc.insecure_channel(f"127.0.0.1:{ready.localizer.port}")
    health = health_pb2_grpc.HealthStub(channel)
    assert (
        health.Check(health_pb2.HealthCheckRequest(service="onepose.v1.Localizer")).status
        == health_pb2.HealthCheckResponse.SERVING
    )
    frame = query_frames(scans)[0]
    anonymous = OnePoseClient(f"127.0.0.1:{ready.mapper.port}", f"127.0.0.1:{ready.localizer.port}")
    wrong = OnePoseClient(f"127.0.0.1:{ready.mapper.port}", f"127.0.0.1:{ready.localizer.port}", token="nope")
    for client in (anonymous, wrong):
        assert_code(
            lambda client=client: client.localize("obj-a", frame),
            grpc.StatusCode.UNAUTHENTICATED,
            "bearer token",
        )
        assert_code(
            lambda client=client: client.get_object("obj-a"), grpc.StatusCode.UNAUTHENTICATED, "bearer token"
        )
        assert_code(
            lambda client=client: client.stream_poses(["obj-a"], iter([frame])),
            grpc.StatusCode.UNAUTHENTICATED,
            "bearer token",
        )
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    reply = next(
        stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), metadata=ready.client.metadata
        )
    )
    assert "onepose.v1.Localizer" in {s.name for s in reply.list_services_response.service}
    assert ready.client.localize("obj-a", frame).result.status == pb.POSE_STATUS_OK
    channel.close()


def test_rpc_metrics_count_every_finished_call_by_code(ready, scans):
    frame = query_frames(scans)[0]
    methods = ("Mapper/GetObject", "Localizer/Localize", "Localizer/StreamPoses")
    before = {m: finished_rpcs(m) for m in methods}
    anonymous = OnePoseClient(f"127.0.0.1:{ready.mapper.port}", f"127.0.0.1:{ready.localizer.port}")
    assert_code(lambda: anonymous.get_object("obj-a"), grpc.StatusCode.UNAUTHENTICATED, "bearer token")
    assert_code(lambda: ready.client.get_object("nope"), grpc.StatusCode.NOT_FOUND, "nope")
    ready.client.get_object("obj-a")
    ready.client.localize("obj-a", frame)
    assert_code(lambda: ready.client.localize("nope", frame), grpc.StatusCode.NOT_FOUND, "nope")
    list(ready.client.stream_poses(["obj-a"], iter([frame])))

    def added(method: str) -> dict[str, float]:
        now = finished_rpcs(method)
        return {c: n - before[method].get(c, 0) for c, n in now.items() if n > before[method].get(c, 0)}

    wait_until(lambda: added("Localizer/StreamPoses"), 10, "the stream to be counted")  # ends after the reply
    assert added("Mapper/GetObject") == {"UNAUTHENTICATED": 1, "NOT_FOUND": 1, "OK": 1}
    assert added("Localizer/Localize") == {"OK": 1, "NOT_FOUND": 1}
    assert added("Localizer/StreamPoses") == {"OK": 1}


def corrupt(frame: pb.Frame, **changes) -> pb.Frame:
    out = pb.Frame()
    out.CopyFrom(frame)
    for key, value in changes.items():
        if key == "fx":
            out.intrinsics.fx = value
        else:
            setattr(out, key, value)
    return out


@pytest.mark.parametrize(
    "make_request,code,text",
    [
        (
            lambda f: ("obj-a", corrupt(f, image=b"\x89PNG not really")),
            grpc.StatusCode.INVALID_ARGUMENT,
            "cannot be decoded",
        ),
        (lambda f: ("obj-a", corrupt(f, fx=float("nan"))), grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
        (
            lambda f: ("obj-a", corrupt(f, fx=-5.0)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "non-positive focal length",
        ),
        (lambda f: ("obj-a", corrupt(f, width=f.width + 1)), grpc.StatusCode.INVALID_ARGUMENT, "declares"),
        (
            lambda f: ("obj-a", corrupt(f, width=9000, height=9000)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "limit per side",
        ),
        (lambda f: ("obj-a", corrupt(f, image=b"")), grpc.StatusCode.INVALID_ARGUMENT, "empty"),
        (lambda f: ("no-such-object", f), grpc.StatusCode.NOT_FOUND, "no-such-object"),
        (lambda f: ("../../etc", f), grpc.StatusCode.INVALID_ARGUMENT, "invalid object id"),
        (
            lambda f: ("obj-a", corrupt(f, image=os.urandom(9 * 1024 * 1024))),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "",
        ),
    ],
)
def test_localize_bad_input_then_serves(ready, scans, make_request, code, text):
    frame = query_frames(scans)[0]
    object_id, bad = make_request(frame)
    assert_code(lambda: ready.client.localize(object_id, bad), code, text)
    assert ready.client.localize("obj-a", frame).result.status == pb.POSE_STATUS_OK


def test_localize_with_both_matchers_pooled(ready, scans):
    frame = query_frames(scans)[0]
    response = ready.client.localize("obj-a", frame, matcher="gats+avg-nn", box_source=pb.BOX_SOURCE_FRAME)
    assert response.result.status == pb.POSE_STATUS_OK
    assert pose_error_cm(response.result.pose, scans[1].T_cam_obj[0]) < 3


def test_requests_that_name_no_matcher_use_the_replicas_default(tmp_path, scans, bundle_bytes):
    s = Services(base_config("file://" + str(tmp_path / "store"), default_matcher="gats+avg-nn"))
    try:
        publish_object(s.localizer_service.store, "obj-a", bundle_bytes, scans[0].box)
        frame = query_frames(scans)[0]
        response = s.client.localize("obj-a", frame, box_source=pb.BOX_SOURCE_FRAME)
        assert response.result.status == pb.POSE_STATUS_OK
        assert pose_error_cm(response.result.pose, scans[1].T_cam_obj[0]) < 3
        assert next(s.client.stream_poses(["obj-a"], iter([frame]))).status == pb.POSE_STATUS_OK
        s.client.localize("obj-a", frame, matcher="avg-nn")  # one that names a matcher gets it
        used = {key[2] for key in s.localizer_service.engines._engines}
        assert used == {"gats+avg-nn", "avg-nn"}, used
    finally:
        s.stop()


def test_an_unknown_default_matcher_stops_the_localizer_at_its_start(tmp_path):
    with pytest.raises(ValueError, match="ONEPOSE_DEFAULT_MATCHER.*superglue.*avg-nn"):
        config = base_config("file://" + str(tmp_path), default_matcher="superglue")
        LocalizerService(config, LocalStore(tmp_path))


def test_bad_stream_requests(ready, scans):
    frame = query_frames(scans)[0]
    client = ready.client
    assert_code(
        lambda: client.stream_poses(["obj-a"], iter([frame]), matcher="superglue"),
        grpc.StatusCode.INVALID_ARGUMENT,
        "unknown matcher",
    )
    assert_code(lambda: client.stream_poses(["missing"], iter([frame])), grpc.StatusCode.NOT_FOUND, "missing")
    assert_code(
        lambda: client.stream_poses(["obj-a"], iter([corrupt(frame, image=b"junk")])),
        grpc.StatusCode.INVALID_ARGUMENT,
        "cannot be decoded",
    )
    frameless = corrupt(frame)
    frameless.ClearField("box")
    assert_code(
        lambda: client.stream_poses(["obj-a"], iter([frameless]), box_source=pb.BOX_SOURCE_FRAME),
        grpc.StatusCode.INVALID_ARGUMENT,
        "has none",
    )
    record = catalog.read_record(ready.mapper_service.store, "obj-a")
    record.object_id = "not-ready"
    record.version, record.versions = 0, []
    catalog.write_record(ready.mapper_service.store, record)
    assert_code(
        lambda: client.stream_poses(["not-ready"], iter([frame])),
        grpc.StatusCode.FAILED_PRECONDITION,
        "no published version",
    )
    assert [r.status for r in client.stream_poses(["obj-a"], iter([frame]))] == [pb.POSE_STATUS_OK]


def test_lockstep_stream_stopped_early_releases_its_request_thread(ready, scans):
    frames, senders = query_frames(scans), []
    assert len(frames) > 2

    def recorded():
        senders.append(threading.current_thread())  # grpc's request thread runs this generator
        yield from frames

    stream = ready.client.stream_poses_lockstep(["obj-a"], recorded())
    response, _ = next(stream)
    assert response.results[0].status == pb.POSE_STATUS_OK
    stream.close()  # the caller stops reading after one answer
    senders[0].join(timeout=10)
    assert not senders[0].is_alive(), "the request thread still waits for a turn"


def upload(client: OnePoseClient, header: pb.ScanHeader, frames):
    def requests():
        yield pb.UploadScanRequest(header=header)
        for f in frames:
            yield pb.UploadScanRequest(frame=f)

    return client.mapper.UploadScan(requests(), metadata=client.metadata)


def scan_frames(scans) -> list[pb.Frame]:
    return list(sequence_frames(scans[0], with_pose=True))


def test_upload_errors_leave_stored_data_intact(ready, scans):
    store = ready.mapper_service.store
    client = ready.client
    before = sorted(store.list("objects/"))
    header = pb.ScanHeader(
        object_id="obj-a",
        name="a",
        box=pb.Box3D(min=scans[0].box.min.tolist(), max=scans[0].box.max.tolist()),
        replace=True,
    )
    frames = scan_frames(scans)[:5]
    nan_pose = corrupt(frames[2])
    nan_pose.camera_pose.translation[0] = float("nan")
    skewed = corrupt(frames[2])
    skewed.camera_pose.rotation[0] = 3.0
    cases = [
        ([*frames[:2], nan_pose], grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
        ([*frames[:2], skewed], grpc.StatusCode.INVALID_ARGUMENT, "non-rigid"),
        (
            [*frames[:2], corrupt(frames[2], image=b"\xff\xd8 broken jpeg")],
            grpc.StatusCode.INVALID_ARGUMENT,
            "cannot be decoded",
        ),
        (frames[:2], grpc.StatusCode.INVALID_ARGUMENT, "at least 3"),
    ]
    for bad_frames, code, text in cases:
        assert_code(lambda bad_frames=bad_frames: upload(client, header, bad_frames), code, text)
        assert sorted(store.list("objects/")) == before  # nothing half-written, nothing lost
    no_replace = pb.ScanHeader()
    no_replace.CopyFrom(header)
    no_replace.replace = False
    assert_code(lambda: upload(client, no_replace, frames), grpc.StatusCode.ALREADY_EXISTS, "exists")
    bad_id = pb.ScanHeader(object_id="A/../b", box=header.box)
    assert_code(lambda: upload(client, bad_id, frames), grpc.StatusCode.INVALID_ARGUMENT, "invalid object id")
    no_box = pb.ScanHeader(object_id="obj-b")
    assert_code(lambda: upload(client, no_box, frames), grpc.StatusCode.INVALID_ARGUMENT, "box is missing")
    assert_code(
        lambda: client.mapper.UploadScan(
            iter([pb.UploadScanRequest(frame=frames[0])]), metadata=client.metadata
        ),
        grpc.StatusCode.INVALID_ARGUMENT,
        "must be a header",
    )
    assert sorted(store.list("objects/")) == before
    assert client.get_object("obj-a").version == 1
    assert client.localize("obj-a", query_frames(scans)[0]).result.status == pb.POSE_STATUS_OK


def test_upload_limits(tmp_path, scans):
    s = Services(base_config("file://" + str(tmp_path / "store"), max_scan_frames=4, max_scan_bytes=10**9))
    try:
        header = pb.ScanHeader(
            object_id="big", box=pb.Box3D(min=scans[0].box.min.tolist(), max=scans[0].box.max.tolist())
        )
        frames = scan_frames(scans)
        assert_code(
            lambda: upload(s.client, header, frames[:6]),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "limit of 4 frames",
        )
        assert s.mapper_service.store.list("objects/") == []
    finally:
        s.stop()
    s = Services(base_config("file://" + str(tmp_path / "store2"), max_scan_bytes=len(frames[0].image) * 2))
    try:
        assert_code(lambda: upload(s.client, header, frames[:6]), grpc.StatusCode.RESOURCE_EXHAUSTED, "bytes")
        assert s.mapper_service.store.list("objects/") == []
        assert_code(lambda: upload(s.client, header, []), grpc.StatusCode.INVALID_ARGUMENT, "at least 3")
    finally:
        s.stop()


def test_truncated_upload_stores_nothing(ready, scans):
    store = ready.mapper_service.store
    before = sorted(store.list("objects/"))
    header = pb.ScanHeader(
        object_id="obj-cut", box=pb.Box3D(min=scans[0].box.min.tolist(), max=scans[0].box.max.tolist())
    )
    frames = scan_frames(scans)
    uploads_before = sum(finished_rpcs("Mapper/UploadScan").values())
    ok_before = finished_rpcs("Mapper/UploadScan").get("OK", 0)

    def requests():
        yield pb.UploadScanRequest(header=header)
        for f in frames[:4]:
            yield pb.UploadScanRequest(frame=f)
        raise RuntimeError("client crashed mid-upload")

    with pytest.raises(grpc.RpcError) as e:
        ready.client.mapper.UploadScan(requests(), metadata=ready.client.metadata)
    assert e.value.code() in (
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.UNKNOWN,
    )  # the client library reports its own failure as UNKNOWN
    # The client gives up at once, the server only once the cancel reaches it: until its handler has ended
    # the claim record may show (UPLOADING). Once it has, whatever the aborted upload wrote is gone.
    wait_until(
        lambda: sum(finished_rpcs("Mapper/UploadScan").values()) > uploads_before, 10, "the upload to end"
    )
    assert finished_rpcs("Mapper/UploadScan").get("OK", 0) == ok_before  # the server did not accept it
    assert sorted(store.list("objects/")) == before
    assert_code(lambda: ready.client.get_object("obj-cut"), grpc.StatusCode.NOT_FOUND, "obj-cut")


def test_latest_frame_wins(ready, scans):
    frames = query_frames(scans)
    burst = []
    for n in range(24):
        f = corrupt(frames[n % len(frames)])
        f.frame_id = f"b{n:02d}"
        burst.append(f)
    answers = list(ready.client.stream_poses(["obj-a"], iter(burst)))
    ids = [a.frame_id for a in answers]
    assert sorted(ids) == sorted(f.frame_id for f in burst)  # every frame answered exactly once
    skipped = [a for a in answers if a.status == pb.POSE_STATUS_SKIPPED]
    processed = [a for a in answers if a.status == pb.POSE_STATUS_OK]
    assert len(skipped) >= 12 and len(processed) >= 1
    assert processed[-1].frame_id == "b23"  # the newest frame is always processed
    assert all(not a.results for a in skipped)


def test_stream_limit_and_disconnect_release(tmp_path, scans, bundle_bytes):
    s = Services(base_config("file://" + str(tmp_path / "store"), max_streams=2))
    try:
        publish_object(s.localizer_service.store, "obj-a", bundle_bytes, scans[0].box)
        frame = query_frames(scans)[0]
        stops = [threading.Event() for _ in range(2)]

        def held(stop):
            yield frame
            stop.wait(10)

        calls = [s.client.stream_poses(["obj-a"], held(stop)) for stop in stops]
        firsts = [next(c) for c in calls]  # both streams are open and answering
        assert all(f.status == pb.POSE_STATUS_OK for f in firsts)
        assert s.localizer_service.active_streams == 2
        assert_code(
            lambda: s.client.stream_poses(["obj-a"], iter([frame])),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "limit of 2 streams",
        )
        calls[0].cancel()  # a client disconnecting mid-stream
        wait_until(lambda: s.localizer_service.active_streams <= 1, 10, "the cancelled stream's release")
        assert s.localizer_service.active_streams == 1
        assert [r.status for r in s.client.stream_poses(["obj-a"], iter([frame]))] == [pb.POSE_STATUS_OK]
        stops[1].set()
        list(calls[1])
        assert s.localizer_service.active_streams == 0
    finally:
        s.stop()


def test_cache_hit_miss_new_version_and_eviction(tmp_path, scans, bundle_bytes):
    bundle_size = len(bundle_bytes)
    s = Services(base_config("file://" + str(tmp_path / "store"), cache_bytes=int(bundle_size * 1.5)))
    try:
        store = s.localizer_service.store
        cache = s.localizer_service.cache
        for object_id in ("obj-a", "obj-b"):
            publish_object(store, object_id, bundle_bytes, scans[0].box)
        frame = query_frames(scans)[0]
        assert s.client.localize("obj-a", frame).result.object_version == 1
        assert (cache.stats().misses, cache.stats().hits) == (1, 0)
        assert s.client.localize("obj-a", frame).result.status == pb.POSE_STATUS_OK
        assert (cache.stats().misses, cache.stats().hits) == (1, 1)
        assert (
            s.client.localize("obj-b", frame).result.status == pb.POSE_STATUS_OK
        )  # evicts obj-a: only one fits
        assert cache.stats().evictions == 1 and cache.stats().entries == 1
        assert s.client.localize("obj-a", frame).result.status == pb.POSE_STATUS_OK
        assert cache.stats().misses == 3
        # a new version is picked up without a restart, once the version TTL has passed
        record = catalog.read_record(store, "obj-a")
        record.pending_version = 2
        catalog.write_record(store, record)
        catalog.publish(store, "obj-a", 2, bundle_bytes, {"points": 1})
        wait_until(
            lambda: s.client.localize("obj-a", frame).result.object_version == 2, 10, "version 2 to be served"
        )
    finally:
        s.stop()


def test_store_outage_cached_objects_still_localize(tmp_path, scans, bundle_bytes, monkeypatch):
    port = free_port()
    moto = subprocess.Popen(
        [str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        endpoint = f"http://127.0.0.1:{port}"
        for key, value in (
            ("AWS_ACCESS_KEY_ID", "test"),
            ("AWS_SECRET_ACCESS_KEY", "test"),
            ("AWS_DEFAULT_REGION", "us-east-1"),
        ):
            monkeypatch.setenv(key, value)
        monkeypatch.setenv("ONEPOSE_S3_ENDPOINT", endpoint)

        def bucket() -> S3Store | None:
            try:
                return S3Store("outage", endpoint_url=endpoint, create_bucket=True)
            except Exception:  # noqa: BLE001 - not listening yet
                return None

        store = wait_until(bucket, 30, "moto_server to start")
        for object_id in ("cached", "uncached"):
            publish_object(store, object_id, bundle_bytes, scans[0].box)
        s = Services(base_config("s3://outage"))
        try:
            frame = query_frames(scans)[0]
            assert s.client.localize("cached", frame).result.status == pb.POSE_STATUS_OK
            moto.send_signal(signal.SIGKILL)
            moto.wait()
            # the stimulus: let the version TTL pass, so the localizer must ask the (dead) store again
            time.sleep(s.config.version_ttl_s + 0.1)
            assert s.client.localize("cached", frame).result.status == pb.POSE_STATUS_OK
            assert_code(lambda: s.client.localize("uncached", frame), grpc.StatusCode.UNAVAILABLE, "")
            assert_code(lambda: s.client.get_object("cached"), grpc.StatusCode.UNAVAILABLE, "")
        finally:
            s.stop()
    finally:
        if moto.poll() is None:
            moto.kill()


def test_killed_worker_job_is_retried_and_never_half_published(tmp_path, scans, redis_url):
    """A mapping worker SIGKILLed mid-job: the job runs again on another worker, and until it finishes the
    object has no published version (no reader sees a partial bundle)."""
    store_url = "file://" + str(tmp_path / "store")
    s = Services(replace(base_config(store_url), queue=redis_url))
    env = {
        **os.environ,
        "ONEPOSE_STORE": store_url,
        "ONEPOSE_QUEUE": redis_url,
        "ONEPOSE_MAPPING_PAIR_MATCHER": "nn",
        "TQDM_DISABLE": "1",
        # short heartbeats so the abandoned job is noticed within seconds, not the production ~minute
        "ONEPOSE_WORKER_HEARTBEAT_S": "1",
        "ONEPOSE_WORKER_HEARTBEAT_GRACE_S": "2",
        "ONEPOSE_WORKER_MAINTENANCE_S": "1",
        "ONEPOSE_WORKER_POLL_S": "1",
    }
    worker_cmd = [sys.executable, "-m", "services.mapper.worker"]
    first = subprocess.Popen(
        worker_cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    second = None
    try:
        up = s.client.register_scan(scans[0], "obj-k", progress=False)
        deadline = time.time() + 120
        for progress in s.client.watch_job(up.job_id, timeout=120):
            if progress.state == pb.JOB_STATE_RUNNING and progress.stage in ("features", "matching"):
                break
            assert time.time() < deadline
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
        store = LocalStore(tmp_path / "store")
        assert s.client.get_object("obj-k").version == 0
        assert (
            not store.exists(catalog.bundle_key("obj-k", 1))
            or catalog.read_record(store, "obj-k").version == 0
        )
        second = subprocess.Popen(
            worker_cmd,
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        final = s.client.wait_for_job(up.job_id, progress=False, timeout=240)
        assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
        assert final.attempt >= 2
        info = s.client.get_object("obj-k")
        assert info.version == 1 and info.status == pb.OBJECT_STATUS_READY
        assert s.client.localize("obj-k", query_frames(scans)[0]).result.status == pb.POSE_STATUS_OK
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        s.stop()


def test_delete_and_remap(ready, scans):
    client = ready.client
    scan_dir = Path(scans[0].image_paths[0]).parents[1]
    for path in scan_dir.rglob("*"):  # the stored scan of version 1, as an upload leaves it
        if path.is_file() and path.parent.name != "mesh":
            ready.mapper_service.store.put(
                catalog.scan_prefix("obj-a", 1) + str(path.relative_to(scan_dir)), path.read_bytes()
            )
    remap = client.remap_object("obj-a")
    final = client.wait_for_job(remap.job_id, progress=False, timeout=300)
    assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
    assert client.get_object("obj-a").version == 2
    client.delete_object("obj-a")
    assert_code(lambda: client.get_object("obj-a"), grpc.StatusCode.NOT_FOUND, "obj-a")
    assert ready.mapper_service.store.list("objects/") == []
    assert_code(lambda: client.delete_object("obj-a"), grpc.StatusCode.NOT_FOUND, "obj-a")


def test_watch_unknown_job_is_not_found(ready):
    assert_code(
        lambda: ready.client.watch_job("map-nothing-v1-00000000"),
        grpc.StatusCode.NOT_FOUND,
        "map-nothing-v1-00000000",
    )


def test_list_objects_pages(ready, scans, bundle_bytes):
    for n in range(5):
        publish_object(ready.mapper_service.store, f"obj-{n}", bundle_bytes, scans[0].box)
    page = ready.client.mapper.ListObjects(pb.ListObjectsRequest(page_size=2), metadata=ready.client.metadata)
    assert [o.object_id for o in page.objects] == ["obj-0", "obj-1"] and page.next_page_token == "obj-1"
    assert [o.object_id for o in ready.client.list_objects(page_size=2)] == [
        "obj-0",
        "obj-1",
        "obj-2",
        "obj-3",
        "obj-4",
        "obj-a",
    ]
    assert_code(
        lambda: ready.client.mapper.ListObjects(
            pb.ListObjectsRequest(page_size=501), metadata=ready.client.metadata
        ),
        grpc.StatusCode.INVALID_ARGUMENT,
        "page_size",
    )


def test_loadtest_reports(ready, scans):
    from services.client.loadtest import loadtest

    truth = list(scans[1].T_cam_obj)
    result = loadtest(ready.client, "obj-a", query_frames(scans), streams=2, fps=4, duration_s=3, truth=truth)
    assert result["errors"] == {} and result["processed"] >= 2
    assert result["sent"] == result["processed"] + result["skipped"]
    assert result["latency_ms"]["p50"] > 0 and result["latency_ms"]["p99"] >= result["latency_ms"]["p50"]
    accuracy = result["accuracy"]
    assert accuracy["frames"] == result["processed"] and accuracy["5cm5deg"] > 0.5
    of_sent = accuracy["5cm5deg"] * accuracy["frames"] / result["sent"]
    assert accuracy["5cm5deg_of_sent"] == pytest.approx(of_sent)
    assert 0 <= accuracy["5cm5deg_of_sent_within_100ms"] <= accuracy["5cm5deg_of_sent"]
    json.dumps(result)
    # scored against the wrong truth, the same poses are wrong; untracked streams are estimated
    wrong = [T @ np.diag([1.0, -1.0, -1.0, 1.0]) for T in truth]
    untracked = loadtest(
        ready.client, "obj-a", query_frames(scans), 1, 4, 2, disable_tracking=True, truth=wrong
    )
    assert untracked["accuracy"]["5cm5deg"] == 0.0
    assert set(untracked["sources"]) <= {"estimated", "unspecified"}, untracked["sources"]


def test_loadtest_sends_ar_images_on_demand(ready, scans):
    from services.client.loadtest import loadtest

    frames = ar_frames(scans, 1)
    result = loadtest(ready.client, "obj-a", frames, streams=2, fps=10, duration_s=3, on_demand_share=1.0)
    assert result["errors"] == {} and result["processed"] >= 20, result
    assert 0 < result["images_sent"] < result["sent"] / 2, result
    by_device_pose = result["sources"].get("anchored", 0) + result["sources"].get("predicted", 0)
    assert by_device_pose >= result["processed"] / 2, result["sources"]
    assert list(result["by_images"]) == ["on-demand"]
    # a fleet of both kinds: every other stream sends on demand, and each kind is reported on its own
    mixed = loadtest(ready.client, "obj-a", frames, streams=2, fps=10, duration_s=3, on_demand_share=0.5)
    groups = mixed["by_images"]
    assert mixed["errors"] == {} and {g["streams"] for g in groups.values()} == {1}, mixed
    assert groups["always"]["images_sent_per_s_per_stream"] > 8, groups
    assert groups["on-demand"]["images_sent_per_s_per_stream"] < 5, groups
    assert 0 < groups["on-demand"]["anchored_share"] <= 1, groups


def test_a_share_of_on_demand_streams_is_spread_over_the_fleet():
    from services.client.loadtest import on_demand

    assert [on_demand(k, 0.5) for k in range(6)] == [False, True] * 3
    assert [on_demand(k, 0.25) for k in range(8)] == [False, False, False, True] * 2
    assert not any(on_demand(k, 0.0) for k in range(5)) and all(on_demand(k, 1.0) for k in range(5))


def test_loadtest_streams_start_over_the_ramp(ready, scans):
    """Phones arrive over time: with a ramp, stream k starts k/N of it after the first, then runs its full
    duration."""
    from services.client.loadtest import loadtest

    frames = ar_frames(scans, 1)
    result = loadtest(ready.client, "obj-a", frames, streams=2, fps=10, duration_s=1.5, ramp_s=1.6)
    assert result["errors"] == {} and result["ramp_s"] == 1.6
    assert result["wall_s"] >= 1.5 + 0.8, result["wall_s"]  # the second stream started 0.8 s later
    assert result["sent"] >= 2 * 10, result["sent"]  # each ran its own 1.5 s


def test_make_frame_round_trip():
    image = np.zeros((20, 30, 3), np.uint8)
    frame = make_frame(
        image, np.array([[10.0, 0, 15], [0, 10, 10], [0, 0, 1]]), "x", box=np.array([1, 2, 3, 4.0])
    )
    assert (frame.width, frame.height) == (30, 20) and frame.box.x1 == 3 and frame.image[:2] == b"\xff\xd8"


def test_metrics_endpoint_counts_frames(ready, scans):
    import urllib.request

    from prometheus_client import start_http_server

    port = free_port()
    start_http_server(port, addr="127.0.0.1")
    ready.client.localize("obj-a", query_frames(scans)[0])
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    assert 'onepose_stage_seconds_count{stage="features"}' in text
    assert (
        'onepose_bundle_cache_total{event="load"}' in text
        and 'onepose_bundle_cache_total{event="lookup"}' in text
    )
    assert "onepose_active_streams" in text


def test_graceful_shutdown_drains_streams(tmp_path, scans, bundle_bytes):
    s = Services(base_config("file://" + str(tmp_path / "store")))
    publish_object(s.localizer_service.store, "obj-a", bundle_bytes, scans[0].box)
    frames = query_frames(scans)
    release = threading.Event()

    def second_frame_on_release():
        yield frames[0]
        release.wait(10)
        yield frames[1]

    call = s.client.stream_poses(["obj-a"], second_frame_on_release())
    assert next(call).status == pb.POSE_STATUS_OK
    stopper = threading.Thread(target=s.localizer.stop, kwargs={"grace_s": 10})
    stopper.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{s.localizer.port}")
    health = health_pb2_grpc.HealthStub(channel)

    def draining() -> bool:
        try:
            status = health.Check(health_pb2.HealthCheckRequest(), timeout=2).status
        except grpc.RpcError:
            return True  # new RPCs refused
        return status == health_pb2.HealthCheckResponse.NOT_SERVING

    wait_until(draining, 10, "the localizer to start draining")  # the stream is still open here
    release.set()
    rest = list(call)  # the open stream finishes its work inside the grace period
    assert [r.frame_id for r in rest] == [frames[1].frame_id] and rest[0].status == pb.POSE_STATUS_OK
    stopper.join(timeout=15)
    assert not stopper.is_alive()
    with pytest.raises(grpc.RpcError):
        health.Check(health_pb2.HealthCheckRequest(), timeout=2)
    channel.close()
    s.client.close()
    s.mapper.stop(grace_s=1)


def test_client_cli_stream_writes_poses_and_video(ready, scans, tmp_path, capsys):
    from services.client.__main__ import main

    query_dir = Path(scans[1].image_paths[0]).parents[1]
    address = [
        "--mapper",
        f"127.0.0.1:{ready.mapper.port}",
        "--localizer",
        f"127.0.0.1:{ready.localizer.port}",
        "--token",
        TOKEN,
    ]
    main([*address, "stream", str(query_dir), "--object-id", "obj-a", "--out", str(tmp_path)])
    poses = json.loads((tmp_path / "poses.json").read_text())
    assert sorted(p["frame_id"] for p in poses) == sorted(scans[1].frame_ids)
    assert any(p.get("pose_status") == "POSE_STATUS_OK" for p in poses)
    assert (tmp_path / "overlay.mp4").stat().st_size > 1000
    main([*address, "objects"])
    assert "obj-a\tv1\tOBJECT_STATUS_READY" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------------
# AR-session streams: device poses, world anchoring
# ---------------------------------------------------------------------------------------------------------

W_OBJ = np.array(  # the object's pose in the AR session's world: turned about z, 0.8 m away
    [[0.0, -1.0, 0.0, 0.8], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]]
)


def ar_frames(scans, n: int, with_device_pose: bool = True) -> list[pb.Frame]:
    """A still phone over the query's first view for n frames at 30 fps, with device poses that put the
    object at W_OBJ in the world."""
    base = query_frames(scans, with_box=False)[0]
    T_world_cam = W_OBJ @ np.linalg.inv(scans[1].T_cam_obj[0])
    frames = []
    for i in range(n):
        f = corrupt(base, frame_id=f"ar{i:03d}", timestamp=i / 30)
        if with_device_pose:
            f.device_pose.CopyFrom(matrix_to_pose(T_world_cam))
            f.gravity[:] = (T_world_cam[:3, :3].T @ [0, 0, -1.0]).tolist()
        frames.append(f)
    return frames


def test_ar_stream_anchors_the_object_in_the_world(ready, scans):
    frames = ar_frames(scans, 24)
    answers = [a for a, _ in ready.client.stream_poses_lockstep(["obj-a"], iter(frames))]
    results = [a.results[0] for a in answers]
    sources = [r.source for r in results]
    assert sources[0] == pb.POSE_SOURCE_ESTIMATED
    assert pb.POSE_SOURCE_ANCHORED in sources[3:5]  # once three tracked frames agreed in the world
    first_anchored = sources.index(pb.POSE_SOURCE_ANCHORED)
    assert all(s == pb.POSE_SOURCE_ANCHORED for s in sources[first_anchored:])
    T_world_cam = W_OBJ @ np.linalg.inv(scans[1].T_cam_obj[0])
    for r in results:
        assert r.status == pb.POSE_STATUS_OK and 0 < r.confidence <= 1
        world = pose_matrix(r.world_pose)
        assert np.linalg.norm(world[:3, 3] - W_OBJ[:3, 3]) < 0.02  # the estimate's error, not more
        np.testing.assert_allclose(T_world_cam @ pose_matrix(r.pose), world, atol=1e-6)
    # anchored frames do no image work: a fraction of a millisecond of server time against an estimate's tens
    anchored_ms = [a.timings.total_ms for a in answers[first_anchored + 1 :]]
    assert np.median(anchored_ms) < 0.2 * answers[0].timings.total_ms
    assert all(a.timings.features_ms == 0 for a in answers[first_anchored + 1 :])


def test_object_unit_maps_are_not_anchored_in_a_metric_world(ready, scans):
    """A map registered without a scale (object units) streams by image tracking even with device poses, and
    reports no world pose: the device's metres and the map's units do not compose."""
    bundle = bundle_from_bytes(ready_bundle(ready))
    bundle.meta["units"] = "object units"
    publish_object(ready.mapper_service.store, "obj-u", bundle_to_bytes(bundle), scans[0].box)
    answers = [a for a, _ in ready.client.stream_poses_lockstep(["obj-u"], iter(ar_frames(scans, 8)))]
    results = [a.results[0] for a in answers]
    assert all(r.source != pb.POSE_SOURCE_ANCHORED for r in results)
    assert sum(r.status == pb.POSE_STATUS_OK for r in results) >= 6
    assert not any(r.HasField("world_pose") for r in results)


def test_objects_of_one_ar_stream_are_anchored_each_on_its_own(ready, scans):
    """Two objects in one stream: the metric map is anchored in the world, the object-units map beside it
    (the same object, another id) is tracked by image in the same frames; neither changes the other."""
    bundle = bundle_from_bytes(ready_bundle(ready))
    bundle.meta["units"] = "object units"
    publish_object(ready.mapper_service.store, "obj-u2", bundle_to_bytes(bundle), scans[0].box)
    frames = ar_frames(scans, 12)
    answers = [a for a, _ in ready.client.stream_poses_lockstep(["obj-a", "obj-u2"], iter(frames))]
    by_object = {
        oid: [next(r for r in a.results if r.object_id == oid) for a in answers]
        for oid in ("obj-a", "obj-u2")
    }
    metric, units = by_object["obj-a"], by_object["obj-u2"]
    assert pb.POSE_SOURCE_ANCHORED in [r.source for r in metric[3:5]]
    assert all(r.HasField("world_pose") for r in metric)
    assert all(r.source != pb.POSE_SOURCE_ANCHORED and not r.HasField("world_pose") for r in units)
    assert sum(r.status == pb.POSE_STATUS_OK for r in units) >= 10
    for a, u in zip(metric, units, strict=True):  # one object seen twice: the two poses agree
        if a.status == u.status == pb.POSE_STATUS_OK:
            assert np.linalg.norm(pose_matrix(a.pose)[:3, 3] - pose_matrix(u.pose)[:3, 3]) < 0.02


def without_image(frame: pb.Frame) -> pb.Frame:
    bare = pb.Frame()
    bare.CopyFrom(frame)
    bare.ClearField("image")
    return bare


def test_ar_frames_may_omit_the_image_until_a_result_asks_for_it(ready, scans):
    """An AR client sends the image only when the last result asked for it (needs_image): anchored poses go
    on from the device pose alone, and checks are asked for on time."""
    frames, answers, bare = ar_frames(scans, 45), [], []

    def on_demand() -> Iterator[pb.Frame]:
        for i, frame in enumerate(frames):
            if answers and not answers[-1].results[0].needs_image:
                bare.append(i)
                frame = without_image(frame)
            yield frame

    for answer, _ in ready.client.stream_poses_lockstep(["obj-a"], on_demand()):
        answers.append(answer)
    results = [a.results[0] for a in answers]
    assert len(bare) >= 35, bare  # all but the frames that located the object and those a check asked for
    asked = [i + 1 for i, r in enumerate(results) if r.needs_image and i >= 3]
    assert asked and all(
        i not in bare for i in asked
    )  # checks due at 0.5 s got their image on the next frame
    for i in bare:
        r = results[i]
        assert r.status == pb.POSE_STATUS_OK and r.source in (
            pb.POSE_SOURCE_ANCHORED,
            pb.POSE_SOURCE_PREDICTED,
        )
        assert np.linalg.norm(pose_matrix(r.world_pose)[:3, 3] - W_OBJ[:3, 3]) < 0.02
        assert answers[i].timings.decode_ms == 0


def test_a_frame_without_its_image_before_anchoring_asks_for_it(ready, scans):
    bundle = bundle_from_bytes(ready_bundle(ready))
    bundle.meta["units"] = "object units"  # tracked by image: a device pose cannot place it
    publish_object(ready.mapper_service.store, "obj-u3", bundle_to_bytes(bundle), scans[0].box)
    frame = without_image(ar_frames(scans, 1)[0])
    answer = list(ready.client.stream_poses(["obj-a", "obj-u3"], iter([frame])))[0]
    for r in answer.results:
        assert r.needs_image and not r.HasField("pose") and r.status == pb.POSE_STATUS_NOT_FOUND, r


def test_a_live_ar_stream_is_located_in_the_background_while_the_estimator_is_busy(
    tmp_path, scans, bundle_bytes
):
    """With ONEPOSE_LOCATE_WORKERS a live AR stream's frames do not wait for the estimator: while another run
    holds it, they are answered at once without a pose (none skipped); once it frees, the object is located
    on a worker, followed by flow from the located frame, and anchored."""
    ready = Services(base_config("file://" + str(tmp_path / "store"), locate_workers=1))
    try:
        publish_object(ready.mapper_service.store, "obj-a", bundle_bytes, scans[0].box)
        answers = live_ar_stream_under_a_busy_estimator(ready, scans)
    finally:
        ready.stop()
    assert len(answers) == 90 and not any(a.status == pb.POSE_STATUS_SKIPPED for a in answers)
    results = [a.results[0] for a in answers]
    for a, r in zip(answers[:10], results[:10], strict=True):  # the estimator held: no pose, no image work
        assert r.status == pb.POSE_STATUS_NOT_FOUND and r.needs_image and a.timings.features_ms == 0, r
    first = next(i for i, r in enumerate(results) if r.status == pb.POSE_STATUS_OK)
    assert results[first].source == pb.POSE_SOURCE_TRACKED  # followed from the frame it was located on
    sources = [r.source for r in results]
    assert pb.POSE_SOURCE_ANCHORED in sources, sources
    anchored = sources.index(pb.POSE_SOURCE_ANCHORED)
    assert np.linalg.norm(pose_matrix(results[anchored].world_pose)[:3, 3] - W_OBJ[:3, 3]) < 0.02


def live_ar_stream_under_a_busy_estimator(ready: Services, scans) -> list[pb.StreamPosesResponse]:
    """The answers to 90 AR frames streamed live at 30 fps while another run holds the estimator for the
    first 10 answers (2 s at most: a stream that waits for it gets no answer until then)."""
    list(ready.client.stream_poses_lockstep(["obj-a"], iter(ar_frames(scans, 1))))  # the engines built
    gate = ready.localizer_service.engines.gate
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with gate.slot():
            held.set()
            release.wait(2)  # (a stream that waits for the estimator gets no answer until then)

    holder = threading.Thread(target=hold)
    holder.start()
    assert held.wait(10)
    answers = []
    try:
        for answer in ready.client.stream_poses(["obj-a"], at_their_timestamps(ar_frames(scans, 90))):
            answers.append(answer)
            if len(answers) == 10:
                release.set()
    finally:
        release.set()
        holder.join()
    return answers


def test_by_default_a_live_ar_stream_waits_for_the_estimator_to_locate_its_object(ready, scans):
    """ONEPOSE_LOCATE_WORKERS=0: the frames received while the stream waits for the estimator are skipped,
    and the object is located on the stream's newest frame (its first pose)."""
    answers = live_ar_stream_under_a_busy_estimator(ready, scans)
    skipped = [a.status == pb.POSE_STATUS_SKIPPED for a in answers]
    assert skipped[0] and sum(skipped) >= 5
    first = next(a.results[0] for a, s in zip(answers, skipped, strict=True) if not s)
    assert first.status == pb.POSE_STATUS_OK and first.source == pb.POSE_SOURCE_ESTIMATED


@pytest.mark.parametrize(
    ("options", "drop_device_pose"), [({}, True), ({"anchoring": pb.ANCHORING_MODE_OFF}, False)]
)
def test_a_frame_without_its_image_outside_anchoring_is_invalid_argument(
    ready, scans, options, drop_device_pose
):
    frame = without_image(ar_frames(scans, 1)[0])
    if drop_device_pose:
        frame.ClearField("device_pose")
    assert_code(
        lambda: list(ready.client.stream_poses(["obj-a"], iter([frame]), **options)),
        grpc.StatusCode.INVALID_ARGUMENT,
        "image bytes are empty",
    )


def ready_bundle(services) -> bytes:
    return services.mapper_service.store.get(catalog.bundle_key("obj-a", 1))


def test_stream_without_device_poses_is_unchanged(ready, scans):
    """Old clients send no device pose: tracking as before, no world pose; track_state as before."""
    frames = ar_frames(scans, 6, with_device_pose=False)
    results = [a.results[0] for a, _ in ready.client.stream_poses_lockstep(["obj-a"], iter(frames))]
    assert [r.track_state for r in results] == [pb.TRACK_STATE_ESTIMATED] + [pb.TRACK_STATE_TRACKED] * 5
    assert [r.source for r in results] == [pb.POSE_SOURCE_ESTIMATED] + [pb.POSE_SOURCE_TRACKED] * 5
    assert not any(r.HasField("world_pose") for r in results)


def test_anchoring_off_tracks_by_image_and_reports_the_world_pose(ready, scans):
    frames = ar_frames(scans, 6)
    answers = ready.client.stream_poses_lockstep(["obj-a"], iter(frames), anchoring=pb.ANCHORING_MODE_OFF)
    results = [a.results[0] for a, _ in answers]
    assert [r.source for r in results] == [pb.POSE_SOURCE_ESTIMATED] + [pb.POSE_SOURCE_TRACKED] * 5
    assert all(np.linalg.norm(pose_matrix(r.world_pose)[:3, 3] - W_OBJ[:3, 3]) < 0.02 for r in results)


@pytest.mark.parametrize(
    ("change", "text"),
    [
        (lambda f: f.device_pose.rotation.__setitem__(0, float("nan")), "device_pose"),
        (lambda f: f.device_pose.translation.__delitem__(0), "device_pose"),
        (lambda f: f.device_pose.rotation.__setitem__(0, 3.0), "device_pose"),
        (lambda f: f.gravity.__setitem__(slice(None), [0.0, 9.81, 0.0]), "unit vector"),
        (lambda f: f.gravity.__setitem__(slice(None), [0.0, 1.0]), "gravity"),
    ],
    ids=["nan-pose", "short-translation", "not-a-rotation", "gravity-in-m/s2", "gravity-2-values"],
)
def test_bad_ar_frames_are_invalid_argument(ready, scans, change, text):
    frame = ar_frames(scans, 1)[0]
    change(frame)
    assert_code(
        lambda: ready.client.stream_poses(["obj-a"], iter([frame])), grpc.StatusCode.INVALID_ARGUMENT, text
    )
    assert [r.status for r in ready.client.stream_poses(["obj-a"], iter(ar_frames(scans, 1)))] == [
        pb.POSE_STATUS_OK
    ]


def test_bad_anchoring_config_is_invalid_argument(ready, scans):
    frames = ar_frames(scans, 1)
    for options, text in (
        ({"anchoring": 7}, "config.anchoring"),
        ({"verify_interval_s": -1.0}, "verify_interval_s"),
        ({"verify_interval_s": float("nan")}, "verify_interval_s"),
        ({"verify_interval_s": 1e6}, "verify_interval_s"),
    ):
        assert_code(
            lambda options=options: ready.client.stream_poses(["obj-a"], iter(frames), **options),
            grpc.StatusCode.INVALID_ARGUMENT,
            text,
        )


def test_client_cli_streams_an_ar_session_and_reports_accuracy_by_source(services, tmp_path, capsys):
    """`stream --ar-session`: a rendered session of an object mapped from its own scan, with device poses."""
    from onepose.synthetic.ar_session import ARSessionConfig, ObjectMove, ar_video_config, render_ar_session
    from services.client.__main__ import main

    config = ARSessionConfig(
        video=ar_video_config(60, image_size=(320, 240), occlusion=None), moves=(ObjectMove(0.3),), jumps=()
    )
    scan_dir, session_dir = render_ar_session(tmp_path / "ar", "box", seed=2, config=config, n_scan=16)
    scan = read_scan(scan_dir)
    bundle = build_bundle(scan, MappingConfig(pair_matcher=PairMatcherConfig("nn")))
    publish_object(services.mapper_service.store, "obj-ar", bundle_to_bytes(bundle), scan.box)
    address = [
        "--mapper",
        f"127.0.0.1:{services.mapper.port}",
        "--localizer",
        f"127.0.0.1:{services.localizer.port}",
    ]
    out = tmp_path / "out"
    main(
        [
            *address,
            "--token",
            TOKEN,
            "stream",
            "--ar-session",
            str(session_dir),
            "--object-id",
            "obj-ar",
            "--out",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert "by source:" in printed and "right again after the object was moved" in printed
    accuracy = json.loads((out / "accuracy.json").read_text())
    assert accuracy["frames"] == 60  # every frame answered (a recorded session streams in lockstep)
    assert {"estimated", "anchored"} <= set(accuracy["by_source"])
    assert accuracy["by_source"]["anchored"]["5cm5deg"] > 0.5
    poses = json.loads((out / "poses.json").read_text())
    assert all("source" in p and "confidence" in p for p in poses)
