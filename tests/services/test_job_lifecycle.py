"""An upload, a mapping job and a deletion that end early or abnormally (client cancel, deadline, mapper
killed mid-job, store failing, object deleted while mapping) leave every object READY or FAILED with a
reason, and nothing in the store that no manifest references."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from onepose.readers import read_scan
from onepose.synthetic.render import render_demo
from services.client.client import OnePoseClient, sequence_frames
from services.common import catalog
from services.common.api import pb
from services.common.storage import KeyNotFound, LocalStore
from tests.helpers.net import free_port
from tests.helpers.services import TOKEN, Services, base_config, start_mapper_process
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    scan_dir, _ = render_demo(tmp_path_factory.mktemp("scans"), seed=5, n_scan=16, n_query=1)
    return read_scan(scan_dir)


@pytest.fixture
def services(tmp_path):
    # idle client streams end after 10 s: longer than the deadline the tests give, so that ends them first
    s = Services(base_config("file://" + str(tmp_path / "store"), stream_idle_timeout_s=10.0))
    yield s
    s.stop()


def scan_header(scan, object_id: str, replace: bool = False) -> pb.ScanHeader:
    box = pb.Box3D(min=scan.box.min.tolist(), max=scan.box.max.tolist())
    return pb.ScanHeader(object_id=object_id, box=box, replace=replace)


def object_keys(store, object_id: str) -> list[str]:
    return store.list(catalog.object_prefix(object_id))


def upload_settled(store, object_id: str) -> bool:
    """Nothing stored, or the upload committed (the record no longer claims the version for an upload)."""
    if not object_keys(store, object_id):
        return True
    try:
        return catalog.read_record(store, object_id).status != catalog.ObjectStatus.UPLOADING
    except KeyNotFound:  # released its claim, still deleting the frames
        return False


def interrupted_upload(services, scan, object_id: str, ending: str, expect_end: bool) -> None:
    """Header + 5 frames, then the client cancels or its deadline expires while the stream is open; returns
    once the server's handler has finished (cleaned up, or committed the upload)."""
    store = services.mapper_service.store
    frames = list(sequence_frames(scan, with_pose=True))
    release = threading.Event()
    header = scan_header(scan, object_id)
    header.expect_end = expect_end

    def requests():
        yield pb.UploadScanRequest(header=header)
        for frame in frames[:5]:
            yield pb.UploadScanRequest(frame=frame)
        release.wait(60)  # the stream stays open, as a stalled client's does

    call = services.client.mapper.UploadScan.future(
        requests(), metadata=services.client.metadata, timeout=None if ending == "cancel" else 4
    )
    try:
        wait_until(
            lambda: call.done() or len(store.list(catalog.scan_prefix(object_id, 1) + "images/")) == 5,
            30,
            "the 5 frames to be stored",
        )
        if ending == "cancel":
            call.cancel()
        wait_until(call.done, 30, "the call to end")
        with pytest.raises(grpc.FutureCancelledError if ending == "cancel" else grpc.RpcError):
            call.result()
        wait_until(lambda: upload_settled(store, object_id), 60, "the upload handler to clean up or commit")
    finally:
        release.set()


@pytest.mark.parametrize("expect_end", [False, True], ids=["old-client", "end-marker"])
@pytest.mark.parametrize("ending", ["cancel", "deadline"])
def test_interrupted_upload_stores_nothing_and_the_id_stays_free(services, scan, ending, expect_end):
    """The end of a cancelled stream looks like the end of the scan to the handler, some of the time: a few
    rounds each, so that the race is lost at least once without the fix."""
    store = services.mapper_service.store
    rounds = 1 if expect_end else (8 if ending == "cancel" else 2)
    for round_ in range(rounds):
        object_id = f"cut-{round_}"
        interrupted_upload(services, scan, object_id, ending, expect_end)
        assert object_keys(store, object_id) == []
        with pytest.raises(grpc.RpcError) as e:
            services.client.get_object(object_id)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
    # a later, complete upload of the id is accepted as new
    upload = services.client.register_scan(scan, "cut-0", progress=False)
    assert upload.object.pending_version == 1


@pytest.mark.parametrize(
    "tail,text",
    [
        ([], "without its scan end"),
        ([pb.UploadScanRequest(end=pb.ScanEnd(frame_count=4))], "frame_count is 4, but 5 frames came"),
        (
            [pb.UploadScanRequest(end=pb.ScanEnd(frame_count=5)), pb.UploadScanRequest(end=pb.ScanEnd())],
            "nothing may follow the scan end",
        ),
    ],
    ids=["missing", "wrong-count", "after-end"],
)
def test_scan_end_marker_is_checked(services, scan, tail, text):
    store = services.mapper_service.store
    header = scan_header(scan, "marked")
    header.expect_end = True
    frames = [pb.UploadScanRequest(frame=f) for f in list(sequence_frames(scan, with_pose=True))[:5]]
    requests = [pb.UploadScanRequest(header=header), *frames, *tail]
    with pytest.raises(grpc.RpcError) as e:
        services.client.mapper.UploadScan(iter(requests), metadata=services.client.metadata)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and text in e.value.details(), e.value.details()
    assert object_keys(store, "marked") == []


def wait_running(client, job_id: str) -> None:
    """Returns once the job is building the map (past the download, before the publish)."""
    for progress in client.watch_job(job_id, timeout=120):
        if progress.state == pb.JOB_STATE_RUNNING and progress.stage in ("features", "matching"):
            return
        assert progress.state != pb.JOB_STATE_SUCCEEDED, "the job ended before the test could act"
    raise AssertionError("the job never reached mapping")


def test_delete_during_mapping_leaves_no_orphan_bundle(services, scan):
    store = services.mapper_service.store
    upload = services.client.register_scan(scan, "doomed", progress=False)
    wait_running(services.client, upload.job_id)
    services.client.delete_object("doomed")
    final = services.client.wait_for_job(upload.job_id, progress=False, timeout=300)
    # the job ends on its first attempt (no retries against a deleted object), and leaves nothing behind
    assert final.attempt == 1 and final.state == pb.JOB_STATE_SUCCEEDED, final
    assert "deleted" in final.message
    assert object_keys(store, "doomed") == []
    with pytest.raises(grpc.RpcError) as e:
        services.client.get_object("doomed")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND


def serving(port: int) -> bool:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        try:
            health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=1)
            return True
        except grpc.RpcError:
            return False


def start_mapper(store_url: str, port: int) -> subprocess.Popen:
    return start_mapper_process(store_url, port)


def test_mapper_killed_mid_job_resumes_it_on_restart(tmp_path, scan):
    """kill -9 of an embedded-queue mapper mid-job loses the queue; the restarted mapper finds the object
    still MAPPING and maps it again, so it ends READY instead of staying MAPPING for ever."""
    store_url = "file://" + str(tmp_path / "store")
    port = free_port()
    client = OnePoseClient(f"127.0.0.1:{port}", f"127.0.0.1:{free_port()}", token=TOKEN)
    mapper = start_mapper(store_url, port)
    try:
        wait_until(lambda: mapper.poll() is None and serving(port), 60, "the mapper to serve")
        upload = client.register_scan(scan, "survivor", progress=False)
        wait_running(client, upload.job_id)
        os.killpg(mapper.pid, signal.SIGKILL)
        mapper.wait()
        assert catalog.read_record(LocalStore(tmp_path / "store"), "survivor").status == "mapping"
        mapper = start_mapper(store_url, port)
        wait_until(lambda: mapper.poll() is None and serving(port), 60, "the mapper to serve again")
        final = client.wait_for_job(upload.job_id, progress=False, timeout=300)  # the same job id goes on
        assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
        info = client.get_object("survivor")
        assert (info.status, info.version, info.pending_version) == (pb.OBJECT_STATUS_READY, 1, 0)
    finally:
        client.close()
        if mapper.poll() is None:
            os.killpg(mapper.pid, signal.SIGKILL)
