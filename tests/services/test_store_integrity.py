"""Store integrity under concurrent writers, corrupt records and failing stores (issue 13, items 1, 6, 8).

Concurrent uploads of one id must leave exactly one winner and the other caller told (ALREADY_EXISTS /
ABORTED), never a silent overwrite; a corrupt manifest is DATA_LOSS for that object only; a store that cannot
be written answers UNAVAILABLE and loses nothing.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest

from onepose.core.sequence import Box3D
from services.client.client import make_frame
from services.common import catalog
from services.common.api import pb, pb_grpc
from services.common.storage import LocalStore, PreconditionFailed
from tests.helpers.net import free_port
from tests.helpers.services import TOKEN, Services, base_config, publish_object, start_mapper_process
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]
METADATA = (("authorization", f"Bearer {TOKEN}"),)
BOX = pb.Box3D(min=[-0.1, -0.1, -0.1], max=[0.1, 0.1, 0.1])


@pytest.fixture(params=["local", "s3"])
def store(request):
    return request.getfixturevalue(f"{request.param}_store")


# --- the store's conditional writes -----------------------------------------------------------------


def test_conditional_create_and_update(store):
    store.put("objects/a/manifest.json", b"one", if_none_match=True)
    with pytest.raises(PreconditionFailed):
        store.put("objects/a/manifest.json", b"two", if_none_match=True)
    data, tag = store.get_with_tag("objects/a/manifest.json")
    assert data == b"one"
    # two writers read the same version; the second one's update is refused, not silently applied
    new_tag = store.put("objects/a/manifest.json", b"three", if_match=tag)
    with pytest.raises(PreconditionFailed):
        store.put("objects/a/manifest.json", b"four", if_match=tag)
    assert store.get_with_tag("objects/a/manifest.json") == (b"three", new_tag)
    with pytest.raises(PreconditionFailed):  # the key is gone: an update cannot resurrect it
        store.put("objects/missing/manifest.json", b"x", if_match=tag)
    assert not store.exists("objects/missing/manifest.json")
    assert store.list("") == ["objects/a/manifest.json"]  # no lock or temporary file is listed


def test_concurrent_creates_on_local_store_have_one_winner(local_store):
    writers = 8
    barrier = threading.Barrier(writers, timeout=30)
    outcomes: list[str] = [""] * writers

    def create(i: int) -> None:
        barrier.wait()
        try:
            local_store.put("objects/a/manifest.json", f"writer {i}".encode(), if_none_match=True)
            outcomes[i] = "won"
        except PreconditionFailed:
            outcomes[i] = "lost"

    threads = [threading.Thread(target=create, args=(i,)) for i in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(outcomes) == ["lost"] * (writers - 1) + ["won"]
    assert local_store.get("objects/a/manifest.json") == f"writer {outcomes.index('won')}".encode()


def test_concurrent_record_updates_on_local_store_lose_nothing(local_store):
    """Read-modify-write of one manifest by many threads: every change survives (each retries on conflict)."""
    catalog.write_record(local_store, catalog.ObjectRecord(object_id="a", name="a", feature="xfeat"))
    writers = 6
    barrier = threading.Barrier(writers, timeout=30)

    def add_versions(i: int) -> None:
        barrier.wait()
        for j in range(5):
            catalog.update_record(local_store, "a", lambda r, v=i * 100 + j: r.versions.append(v))

    threads = [threading.Thread(target=add_versions, args=(i,)) for i in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert sorted(catalog.read_record(local_store, "a").versions) == sorted(
        i * 100 + j for i in range(writers) for j in range(5)
    )


# --- concurrent uploads of one id through the mapper ------------------------------------------------


def scan_requests(
    object_id: str, frames: int, seed: int, replace: bool = False
) -> list[pb.UploadScanRequest]:
    """A small valid scan of random images; different seeds give different bytes."""
    rng = np.random.default_rng(seed)
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    header = pb.ScanHeader(object_id=object_id, name=object_id, box=BOX, feature="xfeat", replace=replace)
    requests = [pb.UploadScanRequest(header=header)]
    for i in range(frames):
        pose = np.eye(4)
        pose[:3, 3] = [0.01 * i, 0, 0.5]
        image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        requests.append(pb.UploadScanRequest(frame=make_frame(image, K, f"{seed}-{i}", pose=pose)))
    return requests


def race_uploads(stubs: list[pb_grpc.MapperStub], scans: list[list[pb.UploadScanRequest]]) -> list:
    """Runs the uploads at the same time: each sends its messages, then keeps its stream open until every
    other call has sent all of its messages too or has already ended, so both are in flight at once.
    Returns, per upload, its UploadScanResponse or the grpc.RpcError it ended with."""
    sent = [threading.Event() for _ in scans]
    calls: list[grpc.Future] = []
    started = threading.Event()

    def requests(i: int) -> Iterator[pb.UploadScanRequest]:
        yield from scans[i]
        sent[i].set()
        started.wait(30)
        wait_until(
            lambda: all(sent[j].is_set() or calls[j].done() for j in range(len(scans)) if j != i),
            60,
            "the other uploads to send their scans",
        )

    for i, stub in enumerate(stubs):
        calls.append(stub.UploadScan.future(requests(i), metadata=METADATA, timeout=120))
    started.set()
    outcomes = []
    for call in calls:
        try:
            outcomes.append(call.result())
        except grpc.RpcError as e:
            outcomes.append(e)
    return outcomes


def stored_images(store: LocalStore, object_id: str, version: int) -> list[bytes]:
    prefix = catalog.scan_prefix(object_id, version) + "images/"
    return [store.get(key) for key in store.list(prefix)]


def assert_one_winner(outcomes: list, scans: list, loser_code: grpc.StatusCode, store: LocalStore) -> None:
    winners = [i for i, o in enumerate(outcomes) if isinstance(o, pb.UploadScanResponse)]
    losers = [o for o in outcomes if isinstance(o, grpc.RpcError)]
    assert len(winners) == 1, [getattr(o, "details", lambda: "OK")() for o in outcomes]
    assert [e.code() for e in losers] == [loser_code] * (len(outcomes) - 1), [e.details() for e in losers]
    assert all("obj" in e.details() for e in losers), [e.details() for e in losers]
    won = outcomes[winners[0]]
    record = catalog.read_record(store, "obj")
    assert record.job_id == won.job_id and record.pending_version == won.object.pending_version
    version = won.object.pending_version
    assert stored_images(store, "obj", version) == [r.frame.image for r in scans[winners[0]][1:]]
    # the losers left no scan behind, under the winner's version or any other
    scan_versions = {k.split("/")[2] for k in store.list("objects/obj/") if "/scan/" in k}
    assert scan_versions == {f"v{version:06d}"}


def catalog_box() -> Box3D:
    return Box3D(np.array(BOX.min), np.array(BOX.max))


@pytest.fixture
def services(tmp_path):
    s = Services(base_config("file://" + str(tmp_path / "store"), job_retries=0))
    yield s
    s.stop()


def test_concurrent_uploads_of_a_new_id_have_one_winner(services):
    stub = services.client.mapper
    scans = [scan_requests("obj", 3, seed=1), scan_requests("obj", 4, seed=2)]
    outcomes = race_uploads([stub, stub], scans)
    assert_one_winner(outcomes, scans, grpc.StatusCode.ALREADY_EXISTS, services.mapper_service.store)


def test_concurrent_replacing_uploads_have_one_winner(services):
    store = services.mapper_service.store
    publish_object(store, "obj", b"bundle v1", catalog_box())
    stub = services.client.mapper
    scans = [scan_requests("obj", 3, seed=1, replace=True), scan_requests("obj", 4, seed=2, replace=True)]
    outcomes = race_uploads([stub, stub], scans)
    assert_one_winner(outcomes, scans, grpc.StatusCode.ABORTED, store)
    assert catalog.read_record(store, "obj").version == 1  # the published version is untouched
    assert store.get(catalog.bundle_key("obj", 1)) == b"bundle v1"


@contextlib.contextmanager
def mapper_process(store_url: str) -> Iterator[pb_grpc.MapperStub]:
    """A mapper server in its own process (as a second replica is deployed), on a free port."""
    port = free_port()
    proc = start_mapper_process(store_url, port, ONEPOSE_METRICS_PORT="0", ONEPOSE_JOB_RETRIES="0")
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=120)
        yield pb_grpc.MapperStub(channel)
    finally:
        channel.close()
        proc.kill()
        proc.wait(30)


def test_two_mapper_processes_on_one_store_race_one_id(tmp_path):
    store_url = "file://" + str(tmp_path / "store")
    with mapper_process(store_url) as first, mapper_process(store_url) as second:
        scans = [scan_requests("obj", 3, seed=1), scan_requests("obj", 4, seed=2)]
        outcomes = race_uploads([first, second], scans)
        assert_one_winner(outcomes, scans, grpc.StatusCode.ALREADY_EXISTS, LocalStore(tmp_path / "store"))


# --- a corrupt manifest -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "garbage",
    [b"\x00\xffnot json{", b"[1, 2]", b'{"object_id": "bad", "unknown": 1}', b'{"object_id": "other"}'],
    ids=["bytes", "not-an-object", "unknown-field", "wrong-id"],
)
def test_corrupt_manifest_is_data_loss_for_that_object_only(services, garbage):
    store = services.mapper_service.store
    for object_id in ("aaa", "bad", "zzz"):
        publish_object(store, object_id, b"bundle", catalog_box())
    store.put(catalog.manifest_key("bad"), garbage)
    client = services.client

    listed = client.mapper.ListObjects(pb.ListObjectsRequest(page_size=10), metadata=METADATA)
    assert [o.object_id for o in listed.objects] == ["aaa", "zzz"]
    assert list(listed.corrupt_object_ids) == ["bad"]
    assert [o.object_id for o in client.list_objects(page_size=1)] == ["aaa", "zzz"]  # paging goes past it

    frame = scan_requests("q", 1, seed=3)[1].frame
    for call in (lambda: client.get_object("bad"), lambda: client.localize("bad", frame)):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == grpc.StatusCode.DATA_LOSS, e.value.details()
        assert "'bad'" in e.value.details() and "corrupt" in e.value.details()
        assert "manifest.json" not in e.value.details()  # names the object, not a storage key
    assert client.get_object("aaa").version == 1
    client.delete_object("bad")  # a corrupt object can still be deleted
    assert store.list("objects/bad/") == []


# --- a store that cannot be written ---------------------------------------------------------------------


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[None]:
    """`path` and everything under it unwritable, for root too (the immutable flag) or by permissions."""
    if os.geteuid() == 0:
        chattr = shutil.which("chattr")
        if chattr is None or subprocess.run([chattr, "-R", "+i", str(path)], capture_output=True).returncode:
            pytest.skip("running as root without a working chattr: cannot make a directory read-only")
        try:
            yield
        finally:
            subprocess.run([chattr, "-R", "-i", str(path)], check=True)
        return
    modes = {p: p.stat().st_mode for p in [path, *path.rglob("*")]}
    for p in modes:
        p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        yield
    finally:
        for p, mode in modes.items():
            p.chmod(mode)


def test_read_only_store_answers_unavailable_and_loses_nothing(services):
    store = services.mapper_service.store
    publish_object(store, "kept", b"bundle", catalog_box())
    before = {key: store.get(key) for key in store.list("")}
    stub = services.client.mapper
    with read_only(store.root):
        for call in (
            lambda: stub.UploadScan(iter(scan_requests("new", 3, seed=1)), metadata=METADATA),
            lambda: stub.UploadScan(iter(scan_requests("kept", 3, seed=1, replace=True)), metadata=METADATA),
            lambda: stub.DeleteObject(pb.DeleteObjectRequest(object_id="kept"), metadata=METADATA),
        ):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value.details()
        assert services.client.get_object("kept").version == 1  # the server keeps serving
    assert {key: store.get(key) for key in store.list("")} == before


def test_failing_s3_store_answers_unavailable(s3_endpoint, monkeypatch):
    """A bucket that does not exist (a misconfigured or removed store): UNAVAILABLE, not INTERNAL."""
    monkeypatch.setenv("ONEPOSE_S3_ENDPOINT", s3_endpoint)
    s = Services(replace(base_config("s3://no-such-bucket-integrity"), s3_endpoint=s3_endpoint))
    try:
        with pytest.raises(grpc.RpcError) as e:
            s.client.mapper.UploadScan(iter(scan_requests("new", 3, seed=1)), metadata=METADATA)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value.details()
    finally:
        s.stop()


def test_rejected_upload_releases_its_claim(services):
    """The claim an upload takes at its header is undone when the upload fails: a new id is gone again, a
    replaced object is back as it was (so a correct upload can follow at once)."""
    store = services.mapper_service.store
    publish_object(store, "kept", b"bundle", catalog_box())
    before = catalog.read_record(store, "kept")
    stub = services.client.mapper
    for object_id, replace_ in (("new", False), ("kept", True)):
        requests = scan_requests(object_id, 3, seed=1, replace=replace_)
        requests[2].frame.image = b"\xff\xd8 not a jpeg"
        with pytest.raises(grpc.RpcError) as e:
            stub.UploadScan(iter(requests), metadata=METADATA)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
    assert store.list("objects/new/") == []
    after = catalog.read_record(store, "kept")
    assert (after.version, after.pending_version, after.status, after.job_id) == (
        before.version,
        before.pending_version,
        before.status,
        before.job_id,
    )
    assert (
        stub.UploadScan(iter(scan_requests("new", 3, seed=2)), metadata=METADATA).object.pending_version == 1
    )
