"""No pending version waits for ever: the mapper's reconciler gives every queued, mapping or uploading
object a live job or a terminal state with a reason (issue: objects stuck in MAPPING after a job failed
against a read-only store, or UPLOADING after a mapper died mid-upload)."""

from __future__ import annotations

import json
import time

import pytest

from services.common import catalog
from services.common.errors import ConcurrentChange
from services.common.jobs import InProcessQueue, JobState
from services.common.storage import KeyNotFound, LocalStore
from services.mapper.service import MapperService
from tests.helpers.services import base_config
from tests.helpers.wait import wait_until

PENDING = (catalog.ObjectStatus.QUEUED, catalog.ObjectStatus.MAPPING)


@pytest.fixture
def mapper(tmp_path):
    store = LocalStore(tmp_path / "store")
    queue = InProcessQueue(allowed_modules=("services.", "tests.helpers."))
    service = MapperService(
        base_config("file://" + str(tmp_path / "store"), reconcile_interval_s=0.2), store, queue
    )
    yield service
    service.close()


def failed_job(queue: InProcessQueue, job_id: str, tmp_path) -> None:
    queue.submit(
        "tests.helpers.jobs:fail_first",
        {"counter": str(tmp_path / job_id), "failures": 99},
        job_id=job_id,
        retries=0,
    )
    wait_until(lambda: queue.status(job_id).state == JobState.FAILED, 10, "the job to fail")


def record(object_id: str, status: catalog.ObjectStatus, job_id: str, version: int = 0, **fields):
    return catalog.ObjectRecord(
        object_id=object_id,
        name=object_id,
        feature="xfeat",
        box_min=[-0.1] * 3,
        box_max=[0.1] * 3,
        version=version,
        versions=list(range(1, version + 1)),
        pending_version=version + 1,
        status=status,
        job_id=job_id,
        **fields,
    )


@pytest.mark.parametrize("version", [0, 1])
def test_a_job_that_failed_without_recording_it_ends_the_pending_version(mapper, tmp_path, version):
    """The job failed (e.g. its last attempt could not write to a read-only store): the record still says
    MAPPING with an empty error. The reconciler writes the job's outcome."""
    failed_job(mapper.queue, "job-a", tmp_path)
    catalog.write_record(mapper.store, record("mug", catalog.ObjectStatus.MAPPING, "job-a", version))
    mapper.reconcile()
    after = catalog.read_record(mapper.store, "mug")
    assert after.status == (catalog.ObjectStatus.READY if version else catalog.ObjectStatus.FAILED)
    assert "mapping v" in after.error and "planned failure" in after.error, after.error
    assert after.version == version  # a published version stays published


def test_reconciler_runs_periodically_not_only_at_start_up(mapper, tmp_path):
    mapper.start_reconciling()
    failed_job(mapper.queue, "job-b", tmp_path)
    catalog.write_record(mapper.store, record("cup", catalog.ObjectStatus.QUEUED, "job-b"))
    wait_until(
        lambda: catalog.read_record(mapper.store, "cup").status == catalog.ObjectStatus.FAILED,
        10,
        "the reconciler to fail the stuck object",
    )


def test_running_and_queued_jobs_are_left_alone(mapper, tmp_path):
    marker = tmp_path / "go"
    for job_id, object_id, status in (("job-c", "live", "mapping"), ("job-d", "next", "queued")):
        mapper.queue.submit(
            "tests.helpers.jobs:wait_for_file", {"path": str(marker)}, job_id=job_id, retries=0
        )
        catalog.write_record(mapper.store, record(object_id, catalog.ObjectStatus(status), job_id))
    wait_until(lambda: mapper.queue.status("job-c").state == JobState.RUNNING, 10, "job-c to run")
    mapper.reconcile()
    assert catalog.read_record(mapper.store, "live").status == catalog.ObjectStatus.MAPPING
    assert catalog.read_record(mapper.store, "next").status == catalog.ObjectStatus.QUEUED
    marker.write_text("")


def test_a_lost_job_without_its_scan_is_failed_with_a_reason(mapper):
    catalog.write_record(mapper.store, record("lost", catalog.ObjectStatus.MAPPING, "job-unknown"))
    mapper.reconcile()
    after = catalog.read_record(mapper.store, "lost")
    assert after.status == catalog.ObjectStatus.FAILED and "was lost" in after.error


def test_an_upload_that_never_finished_is_released_after_the_stale_bound(mapper):
    store = mapper.store
    stale = time.time() - mapper.config.upload_stale_s - 1
    # a new object whose upload died: its frames and its record go, the id is free again
    catalog.write_record(store, record("new", catalog.ObjectStatus.UPLOADING, "up-1"))
    store.put(catalog.scan_prefix("new", 1) + "images/000000.png", b"frame")
    # an object with a published version: it is READY again with the reason, v1 untouched
    catalog.write_record(store, record("old", catalog.ObjectStatus.UPLOADING, "up-2", version=1))
    store.put(catalog.scan_prefix("old", 2) + "images/000000.png", b"frame")
    # an upload still going on
    catalog.write_record(store, record("busy", catalog.ObjectStatus.UPLOADING, "up-3"))
    for object_id in ("new", "old"):  # write_record stamps the time: age the two stale ones
        manifest = json.loads(store.get(catalog.manifest_key(object_id)))
        store.put(catalog.manifest_key(object_id), json.dumps({**manifest, "updated": stale}).encode())
    assert catalog.read_record(store, "new").updated == pytest.approx(stale)
    mapper.reconcile()
    with pytest.raises(KeyNotFound):
        catalog.read_record(store, "new")
    assert not store.list(catalog.object_prefix("new"))
    old = catalog.read_record(store, "old")
    assert (old.status, old.version, old.pending_version) == (catalog.ObjectStatus.READY, 1, 0)
    assert "never finished" in old.error
    assert not store.list(catalog.scan_prefix("old", 2))
    assert catalog.read_record(store, "busy").status == catalog.ObjectStatus.UPLOADING


def test_an_object_deleted_during_a_round_does_not_stop_the_round(mapper, tmp_path, monkeypatch):
    """Records are listed, then ended one by one: one deleted in between (KeyNotFound) or changing under
    every retry (ConcurrentChange) is skipped, and the others still get their outcome."""
    for job_id, object_id in (("job-x", "gone"), ("job-y", "busy"), ("job-z", "stuck")):
        failed_job(mapper.queue, job_id, tmp_path)
        catalog.write_record(mapper.store, record(object_id, catalog.ObjectStatus.MAPPING, job_id))
    update = catalog.update_record

    def racing(store, object_id, change):
        if object_id == "gone":
            store.delete_prefix(catalog.object_prefix("gone"))
        if object_id == "busy":
            raise ConcurrentChange("changed under every retry")
        return update(store, object_id, change)

    monkeypatch.setattr(catalog, "update_record", racing)
    mapper.reconcile()
    assert catalog.read_record(mapper.store, "stuck").status == catalog.ObjectStatus.FAILED
    assert catalog.read_record(mapper.store, "busy").status == catalog.ObjectStatus.MAPPING  # next round


def put_files(
    store, object_id: str, version: int, names=("scan/scan.json", "bundle.safetensors")
) -> list[str]:
    keys = [catalog.version_prefix(object_id, version) + name for name in names]
    for key in keys:
        store.put(key, b"x")
    return keys


@pytest.mark.parametrize("backend", ["local", "s3"])
def test_sweep_removes_only_what_no_record_references(backend, local_store, request):
    store = local_store if backend == "local" else request.getfixturevalue("s3_store")
    # a deleted object whose files stayed (its delete's second step never ran)
    gone = put_files(store, "gone", 1)
    # published v1 and v3; v2's job wrote its bundle but never recorded it; v4 is being uploaded; a record
    # whose newest reference is v3 can have a v5 folder only from a claim being made: it stays too
    record = catalog.ObjectRecord(object_id="cup", name="cup", feature="xfeat", version=3, versions=[1, 3])
    record.pending_version, record.status = 4, catalog.ObjectStatus.UPLOADING
    catalog.write_record(store, record)
    kept = put_files(store, "cup", 1) + put_files(store, "cup", 3) + put_files(store, "cup", 4)
    orphan = put_files(store, "cup", 2)
    above = put_files(store, "cup", 5)
    # a corrupt record: its files wait until it is mended or deleted
    store.put(catalog.manifest_key("bad"), b"{not json")
    corrupt = put_files(store, "bad", 1)
    swept = catalog.sweep_orphans(store)
    assert sorted(swept) == sorted(gone + orphan)
    remaining = set(store.list("objects/"))
    assert all(k in remaining for k in kept + above + corrupt) and not any(k in remaining for k in swept)
    assert catalog.read_record(store, "cup").versions == [1, 3]
    assert catalog.sweep_orphans(store) == []  # nothing left to sweep


def test_reconcile_rounds_sweep_orphans(tmp_path):
    """Sweeps run within reconcile rounds, at most every sweep interval (each lists every stored key)."""
    store = LocalStore(tmp_path / "store")
    queue = InProcessQueue(allowed_modules=("services.",))
    config = base_config(store.root.as_uri(), reconcile_interval_s=0.1, sweep_interval_s=1.5)
    mapper = MapperService(config, store, queue)
    try:
        first = put_files(store, "gone", 1)
        mapper.start_reconciling()  # the first round sweeps
        assert not any(store.exists(k) for k in first)
        second = put_files(store, "also-gone", 1)
        time.sleep(0.5)  # a few rounds, none of them due to sweep
        assert all(store.exists(k) for k in second)
        wait_until(lambda: not any(store.exists(k) for k in second), timeout_s=10, what="the next sweep")
    finally:
        mapper.close()
