"""Mapper gRPC service: scan upload, mapping jobs, object catalog. A thin adapter over the library."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np

from onepose.core.scan import BoardSpec, ScaleSource, ScanKind
from onepose.core.sequence import DataError
from onepose.features.extractors import EXTRACTORS
from onepose.readers.scan import scan_manifest

from ..common import catalog
from ..common.api import (
    box3d_from_proto,
    frame_box,
    frame_gravity,
    frame_image,
    frame_intrinsics,
    frame_label,
    pb,
    pb_grpc,
    pose_to_matrix,
)
from ..common.config import ServiceConfig
from ..common.errors import AlreadyExists, ConcurrentChange, CorruptRecord, LimitExceeded, grpc_errors
from ..common.jobs import JobNotFound, JobQueue, JobState
from ..common.messages import echo, redact
from ..common.server import QUEUE_DEPTH
from ..common.states import JOB_STATE, OBJECT_STATUS
from ..common.storage import KeyNotFound, ObjectStore, StoreError

log = logging.getLogger("onepose.mapper")

MAP_JOB = "services.mapper.jobs:map_object"
JOB_ID = re.compile(r"map-(?P<object_id>.+)-v(?P<version>\d+)-[0-9a-f]{8}")
# what WatchJob accepts: the ids _submit makes, and any other queue-safe id of sane length
JOB_ID_CHARS = re.compile(r"[A-Za-z0-9_-]{1,128}")
MIN_SCAN_FRAMES = 3
MIN_REGISTRATION_FRAMES = 8  # scans without a box or poses (onepose.registration.register.MIN_FRAMES)
SCAN_KINDS = {
    pb.SCAN_KIND_UNSPECIFIED: ScanKind.POSED,
    pb.SCAN_KIND_POSED: ScanKind.POSED,
    pb.SCAN_KIND_POSED_NO_BOX: ScanKind.POSED_NO_BOX,
    pb.SCAN_KIND_UNPOSED: ScanKind.UNPOSED,
}
SCAN_KIND_PB = {
    ScanKind.POSED_NO_BOX.value: pb.SCAN_KIND_POSED_NO_BOX,
    ScanKind.UNPOSED.value: pb.SCAN_KIND_UNPOSED,
}
SCALE_SOURCE_PB = {
    "none": pb.SCALE_SOURCE_NONE,
    "board": pb.SCALE_SOURCE_MARKER_BOARD,
    "dimension": pb.SCALE_SOURCE_KNOWN_DIMENSION,
    "metric": pb.SCALE_SOURCE_METRIC_POSES,
}
DIMENSIONS = {
    pb.BOX_DIMENSION_LENGTH: "length",
    pb.BOX_DIMENSION_WIDTH: "width",
    pb.BOX_DIMENSION_HEIGHT: "height",
}
CANCEL_GRACE_S = 0.5  # wait for a cancel notice after an upload without a scan-end message
MAX_NAME_CHARS = 256


def registration_info(report: dict | None) -> pb.Registration | None:
    if not report:
        return None
    return pb.Registration(
        kind=SCAN_KIND_PB[report["kind"]],
        frames=report["frames"],
        registered_frames=report["registered_frames"],
        models=report["models"],
        scale_source=SCALE_SOURCE_PB[report["scale_source"]],
        metres_per_unit=report["metres_per_unit"],
        scale_spread=0.0 if not np.isfinite(report["scale_spread"]) else report["scale_spread"],
        metric=report["units"] == "metres",
        box_points=report["box_points"],
    )


def scale_source(header: pb.ScanHeader, kind: ScanKind) -> ScaleSource:
    """The header's scale source, checked: for unposed scans only."""
    if not header.HasField("scale") or header.scale.kind == pb.SCALE_SOURCE_UNSPECIFIED:
        return ScaleSource()
    if kind != ScanKind.UNPOSED:
        raise DataError(
            f"header.scale: a scale source is for unposed scans; a {kind.value} scan is metric already"
        )
    scale = header.scale
    if scale.kind == pb.SCALE_SOURCE_NONE:
        return ScaleSource()
    if scale.kind == pb.SCALE_SOURCE_MARKER_BOARD:
        if not scale.HasField("board"):
            raise DataError("header.scale: a marker-board scale needs the board's layout (scale.board)")
        b = scale.board
        return ScaleSource(
            "board",
            BoardSpec(
                b.squares_x, b.squares_y, b.square_length_m, b.marker_length_m, b.dictionary or "DICT_4X4_50"
            ),
        )
    if scale.kind == pb.SCALE_SOURCE_KNOWN_DIMENSION:
        if scale.dimension not in DIMENSIONS:
            raise DataError(
                "header.scale: a known-dimension scale needs scale.dimension (length, width or height)"
            )
        return ScaleSource(
            "dimension", dimension_axis=DIMENSIONS[scale.dimension], dimension_m=scale.dimension_m
        )
    raise DataError(
        f"header.scale.kind {scale.kind} cannot be asked for (METRIC_POSES is what posed scans report)"
    )


def object_info(record: catalog.ObjectRecord) -> pb.ObjectInfo:
    s = record.stats
    return pb.ObjectInfo(
        registration=registration_info(s.get("registration")),
        object_id=record.object_id,
        version=record.version,
        status=OBJECT_STATUS[record.status],
        name=record.name,
        feature=record.feature,
        error=redact(record.error),
        pending_version=record.pending_version,
        box=pb.Box3D(min=record.box_min, max=record.box_max),
        stats=pb.ObjectStats(
            frames=s.get("frames", 0),
            points=s.get("points", 0),
            images=s.get("images", 0),
            mean_track_length=s.get("mean_track_length", 0.0),
            mapping_seconds=s.get("mapping_seconds", 0.0),
            bundle_bytes=s.get("bundle_bytes", 0),
        ),
    )


def new_job_id(object_id: str, version: int) -> str:
    return f"map-{object_id}-v{version}-{uuid.uuid4().hex[:8]}"  # parsed back by JOB_ID


def check_claim(record: catalog.ObjectRecord, claim: catalog.ObjectRecord) -> None:
    """ConcurrentChange unless `record` still holds the upload `claim` (its version and job id)."""
    if (record.pending_version, record.job_id) != (claim.pending_version, claim.job_id):
        raise ConcurrentChange(
            f"object {claim.object_id!r} was taken by another upload (version {record.pending_version}) "
            f"while version {claim.pending_version} was sent; nothing stored"
        )


def image_extension(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return "png"
    if data.startswith(b"\xff\xd8"):
        return "jpg"
    raise DataError("frame image must be JPEG or PNG")


class MapperService(pb_grpc.MapperServicer):
    def __init__(self, config: ServiceConfig, store: ObjectStore, queue: JobQueue):
        self.config = config
        self.store = store
        self.queue = queue
        self._closed = threading.Event()
        self._last_sweep = -math.inf  # monotonic time of the last sweep of unreferenced files

    def ready(self) -> bool:
        self.store.ping()
        return True

    def _header(self, request: pb.UploadScanRequest) -> tuple[pb.ScanHeader, str, ScanKind, ScaleSource]:
        if request.WhichOneof("item") != "header":
            raise DataError("the first UploadScan message must be a header")
        header = request.header
        catalog.validate_object_id(header.object_id, "header.object_id")
        if len(header.name) > MAX_NAME_CHARS:
            raise DataError(f"header.name {echo(header.name)} is longer than {MAX_NAME_CHARS} characters")
        feature = header.feature or "xfeat"
        if feature not in EXTRACTORS:
            raise DataError(
                f"header.feature: unknown feature {echo(feature)}; choose one of {sorted(EXTRACTORS)}"
            )
        if header.kind not in SCAN_KINDS:
            raise DataError(f"header.kind: unknown scan kind {header.kind}")
        kind = SCAN_KINDS[header.kind]
        if kind == ScanKind.POSED and not header.HasField("box"):
            raise DataError("scan header: 3D box is missing (send kind POSED_NO_BOX to have it found)")
        if kind != ScanKind.POSED and header.HasField("box"):
            raise DataError(
                f"scan header: a {kind.value} scan has its box found; send no box (or kind POSED)"
            )
        return header, feature, kind, scale_source(header, kind)

    def _store_frames(
        self,
        requests: Iterator[pb.UploadScanRequest],
        object_id: str,
        version: int,
        header: pb.ScanHeader,
        kind: ScanKind,
        scale: ScaleSource,
    ) -> int:
        """Validate and store every frame, then scan.json; returns the frame count."""
        prefix = catalog.scan_prefix(object_id, version)
        # ids: the client's, reported back by registration; gravity: where the object's up is, when known
        names, ids, Ks, poses, boxes, gravity = [], [], [], [], [], []
        sizes: list[tuple[int, int]] = []
        first_with_id: dict[str, int] = {}  # frame_id -> index of the frame that sent it
        total = 0
        ended = False
        for request in requests:
            n = len(names)
            if ended:
                raise DataError(f"message {n + 3}: nothing may follow the scan end")
            if request.WhichOneof("item") == "end":
                if request.end.frame_count != n:
                    raise DataError(
                        f"scan end: frame_count is {request.end.frame_count}, but {n} frames came"
                    )
                ended = True
                continue
            if request.WhichOneof("item") != "frame":
                raise DataError(f"message {n + 2}: expected a frame or the scan end after the header")
            frame = request.frame
            where = f"frame {n} ({frame_label(frame)})"
            if frame.frame_id:
                if frame.frame_id in first_with_id:
                    raise DataError(
                        f"{where}: duplicate frame_id, frame {first_with_id[frame.frame_id]} has the same one"
                    )
                first_with_id[frame.frame_id] = n
            if n + 1 > self.config.max_scan_frames:
                raise LimitExceeded(f"scan exceeds the limit of {self.config.max_scan_frames} frames")
            total += len(frame.image)
            if total > self.config.max_scan_bytes:
                raise LimitExceeded(f"scan exceeds the limit of {self.config.max_scan_bytes} bytes")
            image = frame_image(
                frame, where, self.config.max_frame_side
            )  # decodes: rejects corrupt images now
            if kind == ScanKind.UNPOSED and not frame.HasField("intrinsics"):
                K = None  # estimated by registration; then no frame may have them, and all share a size
                if Ks and Ks[0] is not None:
                    raise DataError(
                        f"{where}: intrinsics are missing while frame 0 has them; send them for all or none"
                    )
                if sizes and sizes[0] != image.shape[:2]:
                    raise DataError(
                        f"{where}: without intrinsics every frame must have frame 0's size "
                        f"{sizes[0][1]}x{sizes[0][0]}, got {image.shape[1]}x{image.shape[0]}"
                    )
            else:
                K = frame_intrinsics(frame, where)
                if Ks and Ks[0] is None:
                    raise DataError(
                        f"{where}: intrinsics are given while frame 0 has none; send them for all or none"
                    )
            sizes.append(image.shape[:2])
            if kind == ScanKind.UNPOSED:
                if frame.HasField("camera_pose"):
                    raise DataError(f"{where}: unposed scans carry no camera_pose (send kind POSED_NO_BOX)")
                T = None
            elif not frame.HasField("camera_pose"):
                raise DataError(f"{where}: {kind.value} scan frames need camera_pose")
            else:
                T = pose_to_matrix(frame.camera_pose, where)
            box = frame_box(frame, where)
            name = f"images/{n:06d}.{image_extension(frame.image)}"
            self.store.put(prefix + name, frame.image)
            names.append(name)
            ids.append(frame.frame_id or Path(name).stem)
            g = frame_gravity(frame, where)
            gravity.append(np.full(3, np.nan) if g is None else g)
            Ks.append(K)
            poses.append(T)
            boxes.append(np.full(4, np.nan) if box is None else box)
        if header.expect_end and not ended:
            raise DataError(
                f"the upload stopped after {len(names)} frames without its scan end; nothing stored"
            )
        least = MIN_SCAN_FRAMES if kind == ScanKind.POSED else MIN_REGISTRATION_FRAMES
        if len(names) < least:
            raise DataError(f"{kind.value} scan has {len(names)} frames; at least {least} are needed")
        manifest = scan_manifest(
            header.name or object_id,
            box3d_from_proto(header.box, "scan header") if kind == ScanKind.POSED else None,
            names,
            None if Ks[0] is None else np.stack(Ks),
            None if poses[0] is None else np.stack(poses),
            np.stack(boxes),
            kind=kind,
            scale=scale,
            frame_ids=ids,
            gravity=np.stack(gravity),
        )
        self.store.put(prefix + "scan.json", json.dumps(manifest).encode())
        return len(names)

    def _submit(self, record: catalog.ObjectRecord, version: int, scan_version: int) -> str:
        """Queue `record.job_id`, the mapping job of `version`, which the stored record already names."""
        job_id = record.job_id
        self.queue.submit(
            MAP_JOB,
            {
                "store_url": self.config.store,
                "object_id": record.object_id,
                "version": version,
                "scan_version": scan_version,
                "feature": record.feature,
                "pair_matcher": self.config.mapping_pair_matcher,
                "job_id": job_id,  # the job checks that the record still names it before it publishes
                # the record's box (a posed scan's, or a corrected one); none: the scan's own or the found one
                "box": [*record.box_min, *record.box_max] if record.box_min else None,
            },
            job_id=job_id,
            retries=self.config.job_retries,
        )
        QUEUE_DEPTH.set(self.queue.depth())
        log.info(
            "queued mapping",
            extra={"fields": {"object_id": record.object_id, "version": version, "job_id": job_id}},
        )
        return job_id

    def reconcile(self) -> None:
        """Give every pending version a way out, at start-up and then every ONEPOSE_RECONCILE_INTERVAL_S:
        a queued or mapping object whose job the queue no longer knows (the embedded queue dies with its
        process) is queued again under its job id if its scan is complete, else failed with a reason; one
        whose job failed or ended without recording it (e.g. its last write met a read-only store) gets the
        job's outcome; an upload nobody finished within ONEPOSE_UPLOAD_STALE_S is released. Then files that
        no record references are swept (catalog.sweep_orphans), at most every ONEPOSE_SWEEP_INTERVAL_S."""
        token = ""
        try:
            while True:
                records, _, token = catalog.list_records(self.store, 500, token)
                for record in records:
                    self._reconcile_one(record)
                if not token:
                    break
            if time.monotonic() - self._last_sweep >= self.config.sweep_interval_s:
                catalog.sweep_orphans(self.store)
                self._last_sweep = time.monotonic()
        except StoreError as e:  # the mapper starts anyway (health says NOT_SERVING); the next round retries
            log.warning("cannot reconcile pending versions: %s", e)

    def _reconcile_one(self, record: catalog.ObjectRecord) -> None:
        """One listed record. One deleted or changed meanwhile is left to the request that changed it (or to
        the next round) instead of stopping this round; an unavailable store stops it."""
        try:
            if record.status in (catalog.ObjectStatus.QUEUED, catalog.ObjectStatus.MAPPING):
                self._reconcile_job(record)
            elif (
                record.status == catalog.ObjectStatus.UPLOADING
                and time.time() - record.updated > self.config.upload_stale_s
            ):
                self._release_stale_upload(record)
        except (KeyNotFound, ConcurrentChange, CorruptRecord) as e:
            log.info(
                "reconcile skipped an object",
                extra={"fields": {"object_id": record.object_id, "why": str(e)}},
            )

    def start_reconciling(self) -> None:
        """reconcile() now, then every ONEPOSE_RECONCILE_INTERVAL_S on a daemon thread until stopped."""
        self.reconcile()
        interval = self.config.reconcile_interval_s
        if interval > 0:

            def loop() -> None:
                while not self._closed.wait(interval):
                    try:
                        self.reconcile()
                    except Exception:  # a bug here must not stop the next round
                        log.exception("reconcile failed")

            threading.Thread(target=loop, name="onepose-reconcile", daemon=True).start()

    def stop_reconciling(self) -> None:
        self._closed.set()

    def close(self) -> None:
        """Stop reconciling, drop queued jobs and wait for running ones."""
        self.stop_reconciling()
        self.queue.close()

    def _reconcile_job(self, record: catalog.ObjectRecord) -> None:
        try:
            status = self.queue.status(record.job_id)
        except JobNotFound:
            self._resume(record)
            return
        version = record.pending_version
        if status.state == JobState.FAILED:
            self._end_pending(record, f"mapping v{version} failed: {status.error or 'no reason given'}")
        elif (
            status.state == JobState.SUCCEEDED
        ):  # a finished job publishes before it ends: its write was lost
            self._end_pending(record, f"mapping v{version} ended but its result was not recorded; remap")

    def _end_pending(self, record: catalog.ObjectRecord, error: str) -> None:
        """A terminal state for the pending version of `record`, if its job still holds it."""

        def ended(current: catalog.ObjectRecord) -> None:
            pending = (catalog.ObjectStatus.QUEUED, catalog.ObjectStatus.MAPPING)
            if current.job_id == record.job_id and current.status in pending:
                current.status = (
                    catalog.ObjectStatus.READY if current.version else catalog.ObjectStatus.FAILED
                )
                current.error = error

        log.warning(
            "ending a pending version", extra={"fields": {"object_id": record.object_id, "why": error}}
        )
        catalog.update_record(self.store, record.object_id, ended)

    def _resume(self, record: catalog.ObjectRecord) -> None:
        # an upload's scan lies in its own version, a remap's in the newest earlier version holding one
        scans = [
            v
            for v in range(record.pending_version, 0, -1)
            if self.store.exists(catalog.scan_prefix(record.object_id, v) + "scan.json")
        ]
        if scans:
            log.info("resuming lost mapping", extra={"fields": {"object_id": record.object_id}})
            self._submit(record, record.pending_version, scans[0])
            return
        self._end_pending(
            record, f"mapping v{record.pending_version} was lost (mapper restarted) and its scan is gone"
        )

    def _release_stale_upload(self, record: catalog.ObjectRecord) -> None:
        """An upload whose process died before its commit: its frames go, and so does the claim (a new
        object's record too, so that the id is free again); a late commit then fails with ABORTED."""
        version = record.pending_version
        self.store.delete_prefix(catalog.scan_prefix(record.object_id, version))
        if record.version == 0 and not record.versions:
            self._release_claim(record, None)
            return

        def released(current: catalog.ObjectRecord) -> None:
            if current.job_id == record.job_id and current.status == catalog.ObjectStatus.UPLOADING:
                current.status, current.pending_version, current.job_id = catalog.ObjectStatus.READY, 0, ""
                current.error = f"the upload of v{version} never finished; upload it again"

        catalog.update_record(self.store, record.object_id, released)

    @grpc_errors
    def UploadScan(self, request_iterator, context):
        header, feature, kind, scale = self._header(next(request_iterator, pb.UploadScanRequest()))
        object_id = header.object_id
        previous: catalog.ObjectRecord | None = None
        try:
            record, tag = catalog.read_record_tagged(self.store, object_id)
            if not header.replace:
                raise AlreadyExists(f"object {object_id!r} exists; set replace to upload a new version")
            previous = dataclasses.replace(record)
            record.feature = feature
        except KeyNotFound:
            record = catalog.ObjectRecord(object_id=object_id, name=header.name or object_id, feature=feature)
            tag = None
        if kind == ScanKind.POSED:
            box = box3d_from_proto(header.box, "scan header")
            record.box_min, record.box_max = box.min.tolist(), box.max.tolist()
        else:  # found by the mapping job, in the object frame it registers
            record.box_min, record.box_max = [], []
        version = record.next_version()
        # Claim the version before storing a frame: a concurrent upload of the same id (another thread or
        # mapper replica) loses here (ALREADY_EXISTS, ABORTED) or, if it claimed a newer version meanwhile,
        # this one loses at its commit (ABORTED); none writes into another's scan. The job id marks the claim.
        record.pending_version, record.status, record.error, record.job_id = (
            version,
            catalog.ObjectStatus.UPLOADING,
            "",
            new_job_id(object_id, version),
        )
        catalog.write_record(self.store, record, create=tag is None, if_match=tag)
        claim = dataclasses.replace(record)
        call_ended = threading.Event()
        context.add_callback(call_ended.set)
        try:
            frames = self._store_frames(request_iterator, object_id, version, header, kind, scale)
            log.info(
                "stored scan",
                extra={"fields": {"object_id": object_id, "version": version, "frames": frames}},
            )
            # A client's cancel or expired deadline can also end the request stream as if the scan were
            # complete: only a call still open at the commit point publishes the upload (checked last, so that
            # the cancellation, which gRPC reports separately from the stream's end, has had every chance to
            # arrive).
            # Without the scan-end message (older clients) a cancel right after the last frame can look like
            # the stream's end: give its notice a moment to arrive.
            grace_s = 0.0 if header.expect_end else CANCEL_GRACE_S
            if call_ended.wait(grace_s) or not context.is_active() or context.time_remaining() <= 0:
                self.store.delete_prefix(catalog.scan_prefix(object_id, version))
                log.info("upload cancelled", extra={"fields": {"object_id": object_id, "version": version}})
                context.abort(
                    grpc.StatusCode.CANCELLED, f"upload of {object_id!r} was cancelled; nothing stored"
                )
            record = self._commit_claim(claim)
            job_id = self._submit(record, version, version)
        except BaseException:
            # a rejected, cancelled or superseded upload leaves nothing behind; earlier versions are untouched
            self.store.delete_prefix(catalog.scan_prefix(object_id, version))
            self._release_claim(claim, previous)
            raise
        return pb.UploadScanResponse(object=object_info(record), job_id=job_id)

    def _commit_claim(self, claim: catalog.ObjectRecord) -> catalog.ObjectRecord:
        """Mark the claimed version QUEUED, if the record still holds the claim. Other changes made during the
        upload (an earlier version's job publishing or failing) are kept; ABORTED if another upload or a
        delete took the object meanwhile."""

        def queued(record: catalog.ObjectRecord) -> None:
            check_claim(record, claim)
            record.feature, record.box_min, record.box_max = claim.feature, claim.box_min, claim.box_max
            record.status, record.error = catalog.ObjectStatus.QUEUED, ""

        try:
            return catalog.update_record(self.store, claim.object_id, queued)
        except KeyNotFound:
            raise ConcurrentChange(
                f"object {claim.object_id!r} was deleted during the upload; nothing stored"
            ) from None

    def _release_claim(self, claim: catalog.ObjectRecord, previous: catalog.ObjectRecord | None) -> None:
        """Undo an upload's claim if the record still holds it: put back the claim fields of `previous`, or
        delete the record the upload created (`previous` None). A request that changed it since stands."""
        manifest = catalog.manifest_key(claim.object_id)
        try:
            if previous is None:
                # check, then delete (not every S3 backend has conditional deletes): an upload claiming the id
                # in between loses nothing, its own commit then fails with ABORTED
                check_claim(catalog.read_record(self.store, claim.object_id), claim)
                self.store.delete_prefix(manifest)
                return

            def released(record: catalog.ObjectRecord) -> None:
                check_claim(record, claim)
                record.pending_version, record.status = previous.pending_version, previous.status
                record.error, record.job_id = previous.error, previous.job_id

            catalog.update_record(self.store, claim.object_id, released)
        except ConcurrentChange:
            pass
        except (StoreError, CorruptRecord) as e:  # KeyNotFound included; the original error matters more
            log.warning("could not release the upload claim of %r: %s", claim.object_id, e)

    @grpc_errors
    def RemapObject(self, request, context):
        if request.feature and request.feature not in EXTRACTORS:
            raise DataError(
                f"feature: unknown feature {echo(request.feature)}; choose one of {sorted(EXTRACTORS)}"
            )
        record, tag = catalog.read_record_tagged(self.store, catalog.validate_object_id(request.object_id))
        scan_version = max([record.version, *record.versions])
        if scan_version == 0:
            raise DataError(f"object {record.object_id!r} has no mapped version to remap from yet")
        if request.feature:
            record.feature = request.feature
        if request.HasField("box"):
            box = box3d_from_proto(request.box, "remap request")
            record.box_min, record.box_max = box.min.tolist(), box.max.tolist()
        version = record.next_version()
        record.pending_version, record.status, record.error, record.job_id = (
            version,
            catalog.ObjectStatus.QUEUED,
            "",
            new_job_id(record.object_id, version),
        )
        catalog.write_record(self.store, record, if_match=tag)  # ABORTED if changed since read
        job_id = self._submit(record, version, scan_version)
        return pb.UploadScanResponse(object=object_info(record), job_id=job_id)

    @grpc_errors
    def WatchJob(self, request, context):
        if not request.job_id:
            raise DataError("job_id is empty")
        if not JOB_ID_CHARS.fullmatch(request.job_id):
            raise DataError(f"job_id {echo(request.job_id)} is not valid: use 1-128 characters [A-Za-z0-9_-]")
        last = None
        while context.is_active():
            try:
                status = self.queue.status(request.job_id)
            except JobNotFound:
                raise JobNotFound(
                    f"no job {request.job_id!r} (never submitted, or forgotten since)"
                ) from None
            progress = pb.JobProgress(
                job_id=status.job_id,
                state=JOB_STATE[status.state],
                stage=status.stage,
                fraction=status.fraction,
                message=redact(status.error or status.message),
                attempt=status.attempt,
            )
            if progress != last:
                if match := JOB_ID.fullmatch(request.job_id):
                    progress.object_id, progress.version = match["object_id"], int(match["version"])
                yield progress
                last = progress
            if status.state in (JobState.SUCCEEDED, JobState.FAILED):
                return
            time.sleep(0.2)

    @grpc_errors
    def GetObject(self, request, context):
        return object_info(catalog.read_record(self.store, catalog.validate_object_id(request.object_id)))

    @grpc_errors
    def ListObjects(self, request, context):
        size = request.page_size or 50
        if size > 500:
            raise DataError("page_size must be at most 500")
        if request.page_token:
            catalog.validate_object_id(request.page_token, "page_token")
        records, corrupt, token = catalog.list_records(self.store, size, request.page_token)
        return pb.ListObjectsResponse(
            objects=[object_info(r) for r in records], next_page_token=token, corrupt_object_ids=corrupt
        )

    @grpc_errors
    def DeleteObject(self, request, context):
        object_id = catalog.validate_object_id(request.object_id)
        if not self.store.exists(catalog.manifest_key(object_id)):  # a corrupt record can be deleted too
            raise KeyNotFound(f"object {object_id!r} not found")
        catalog.delete_object(self.store, object_id)
        return pb.DeleteObjectResponse()


def add_to_server(service: MapperService, server: grpc.Server) -> None:
    pb_grpc.add_MapperServicer_to_server(service, server)
