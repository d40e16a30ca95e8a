"""The mapping job, run by the in-process queue or by RQ workers on other machines."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from onepose.core.bundle import bundle_to_bytes
from onepose.core.scan import ScanKind
from onepose.core.sequence import Box3D, PosedSequence
from onepose.features.extractors import FeatureConfig
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.readers.scan import REGISTERED, read_scan_input, scan_kind, scan_manifest
from onepose.registration.register import register_scan

from ..common import catalog
from ..common.config import ServiceConfig
from ..common.messages import redact
from ..common.storage import KeyNotFound, store_from_url

log = logging.getLogger("onepose.mapper.jobs")


def map_object(
    progress: Callable[[str, float, str], None],
    store_url: str,
    object_id: str,
    version: int,
    scan_version: int,
    feature: str,
    pair_matcher: str = "",
    job_id: str = "",  # empty for jobs queued before the record named its job
    box: list[float] | None = None,  # min then max: replaces the scan's (or the found) box
) -> dict:
    """Build `version` of an object from the scan stored with `scan_version`, then publish it.

    Safe to run again after a crash: the bundle key is overwritten atomically and the manifest is
    only updated once the bundle is complete. A job whose object was deleted, or whose version now belongs
    to another job (the id deleted and uploaded again), ends at once without a retry, touching nothing but
    the bundle it wrote itself.
    """
    # the S3 endpoint of the process running the job (the mapper, or a worker elsewhere), not the submitter's
    store = store_from_url(store_url, ServiceConfig().s3_endpoint)

    def mapping(record: catalog.ObjectRecord) -> None:
        check_owner(record, version, job_id)
        record.status = catalog.ObjectStatus.MAPPING

    try:
        catalog.update_record(store, object_id, mapping)
    except (KeyNotFound, Superseded) as e:
        return abandon(progress, object_id, version, str(e))
    progress("download", 0.0, f"fetching scan v{scan_version}")
    scan_dir = Path(tempfile.mkdtemp(prefix=f"scan-{object_id}-"))
    t0 = time.perf_counter()
    try:
        catalog.download_scan(store, object_id, scan_version, into=scan_dir)
        seq, registration, start = registered_scan(store, object_id, scan_version, scan_dir, progress)
        if box is not None:
            seq = dataclasses.replace(seq, box=Box3D(np.asarray(box[:3], float), np.asarray(box[3:], float)))
        if registration is not None:
            seq = dataclasses.replace(seq, extra={**seq.extra, "units": registration["units"]})
        config = MappingConfig(
            features=FeatureConfig(feature),
            pair_matcher=PairMatcherConfig(pair_matcher) if pair_matcher else None,
        )
        span = 0.95 - start
        bundle = build_bundle(seq, config, lambda stage, f: progress(stage, start + span * f, stage))
        stats = {
            **bundle.mapping_stats,
            "frames": len(seq) if registration is None else registration["frames"],
            "mapping_seconds": time.perf_counter() - t0,
        }
        if registration is not None:
            stats["registration"] = registration
        progress("publishing", 0.97, f"{stats['points']} points")
        check_owner(catalog.read_record(store, object_id), version, job_id)
        try:
            catalog.publish(store, object_id, version, bundle_to_bytes(bundle), stats, seq.box)
        except KeyNotFound:  # deleted after the check: the bundle just written is nobody's
            store.delete_prefix(catalog.bundle_key(object_id, version))
            raise
    except Exception as e:
        if isinstance(e, Superseded) or not store.exists(catalog.manifest_key(object_id)):
            return abandon(progress, object_id, version, str(e))
        # the scan's own file names, not where this process downloaded it
        error = f"mapping v{version} failed: {redact(str(e).replace(str(scan_dir), 'scan'))}"

        def failed(record: catalog.ObjectRecord) -> None:
            check_owner(record, version, job_id)
            record.status = catalog.ObjectStatus.READY if record.version else catalog.ObjectStatus.FAILED
            record.error = error

        try:
            catalog.update_record(store, object_id, failed)
        except (KeyNotFound, Superseded) as gone:
            return abandon(progress, object_id, version, str(gone))
        raise
    finally:
        shutil.rmtree(scan_dir, ignore_errors=True)
    log.info("published", extra={"fields": {"object_id": object_id, "version": version, **stats}})
    progress("done", 1.0, f"published v{version}")
    return {"object_id": object_id, "version": version, "points": stats["points"]}


def registered_scan(
    store, object_id: str, scan_version: int, scan_dir: Path, progress: Callable[[str, float, str], None]
) -> tuple[PosedSequence, dict | None, float]:
    """(posed scan, registration report or None, job fraction done) of a downloaded scan. A scan without a
    box or poses is registered once: its result is stored beside it (registered.json), and later attempts and
    remaps of the same scan reuse it, so the object frame a corrected box refers to stays the same."""
    if (scan_dir / REGISTERED).is_file():
        return (
            read_scan(scan_dir, REGISTERED),
            json.loads((scan_dir / REGISTERED).read_text())["registration"],
            0.05,
        )
    if scan_kind(scan_dir) == ScanKind.POSED:
        return read_scan(scan_dir), None, 0.05
    messages = {"sfm": "structure from motion", "box": "finding the box", "scale": "scale"}
    registration = register_scan(
        read_scan_input(scan_dir), progress=lambda stage, f: progress(stage, 0.05 + 0.4 * f, messages[stage])
    )
    seq, report = registration.sequence, registration.report
    manifest = scan_manifest(
        seq.name,
        seq.box,
        [str(p.relative_to(scan_dir)) for p in seq.image_paths],
        seq.K,
        seq.T_cam_obj,
        frame_ids=seq.frame_ids,
    )
    manifest["registration"] = report
    store.put(catalog.scan_prefix(object_id, scan_version) + REGISTERED, json.dumps(manifest).encode())
    return seq, report, 0.45


class Superseded(Exception):
    """The object's pending version belongs to another job now."""


def check_owner(record: catalog.ObjectRecord, version: int, job_id: str) -> None:
    """Superseded when another job claimed `version` of this object (it was deleted and uploaded again)."""
    if job_id and record.pending_version == version and record.job_id != job_id:
        raise Superseded(f"version {version} of {record.object_id!r} belongs to job {record.job_id} now")


def abandon(progress: Callable[[str, float, str], None], object_id: str, version: int, why: str) -> dict:
    """End a job whose object is gone or taken over: nothing to publish, nothing to retry."""
    log.info("mapping abandoned", extra={"fields": {"object_id": object_id, "version": version, "why": why}})
    progress("abandoned", 1.0, f"object {object_id!r} was deleted or re-uploaded while mapping v{version}")
    return {"object_id": object_id, "version": version, "abandoned": True}
