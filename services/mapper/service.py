"""Mapper gRPC service: scan upload, mapping jobs, object catalog. A thin adapter over the library."""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Iterator

import grpc
import numpy as np

from onepose.core.sequence import DataError
from onepose.features.extractors import EXTRACTORS
from onepose.readers.scan import scan_manifest

from ..common import catalog
from ..common.api import (
    box3d_from_proto,
    frame_box,
    frame_image,
    frame_intrinsics,
    pb,
    pb_grpc,
    pose_to_matrix,
)
from ..common.config import ServiceConfig
from ..common.errors import AlreadyExists, LimitExceeded, grpc_errors
from ..common.jobs import JobQueue, JobState
from ..common.server import QUEUE_DEPTH
from ..common.states import JOB_STATE, OBJECT_STATUS
from ..common.storage import KeyNotFound, ObjectStore

log = logging.getLogger("onepose.mapper")

MAP_JOB = "services.mapper.jobs:map_object"
JOB_ID = re.compile(r"map-(?P<object_id>.+)-v(?P<version>\d+)-[0-9a-f]{8}")
MIN_SCAN_FRAMES = 3


def object_info(record: catalog.ObjectRecord) -> pb.ObjectInfo:
    s = record.stats
    return pb.ObjectInfo(
        object_id=record.object_id,
        version=record.version,
        status=OBJECT_STATUS[record.status],
        name=record.name,
        feature=record.feature,
        error=record.error,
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

    def ready(self) -> bool:
        self.store.ping()
        return True

    def _header(self, request: pb.UploadScanRequest) -> tuple[pb.ScanHeader, str]:
        if request.WhichOneof("item") != "header":
            raise DataError("the first UploadScan message must be a header")
        header = request.header
        catalog.validate_object_id(header.object_id)
        feature = header.feature or "xfeat"
        if feature not in EXTRACTORS:
            raise DataError(f"unknown feature {feature!r}; choose one of {sorted(EXTRACTORS)}")
        if not header.HasField("box"):
            raise DataError("scan header: 3D box is missing")
        return header, feature

    def _store_frames(
        self, requests: Iterator[pb.UploadScanRequest], object_id: str, version: int, header: pb.ScanHeader
    ) -> int:
        """Validate and store every frame, then scan.json; returns the frame count."""
        prefix = catalog.scan_prefix(object_id, version)
        names, Ks, poses, boxes = [], [], [], []
        total = 0
        for request in requests:
            n = len(names)
            if request.WhichOneof("item") != "frame":
                raise DataError(f"message {n + 1}: expected a frame after the header")
            frame = request.frame
            where = f"frame {n} ({frame.frame_id or 'no id'})"
            if n + 1 > self.config.max_scan_frames:
                raise LimitExceeded(f"scan exceeds the limit of {self.config.max_scan_frames} frames")
            total += len(frame.image)
            if total > self.config.max_scan_bytes:
                raise LimitExceeded(f"scan exceeds the limit of {self.config.max_scan_bytes} bytes")
            frame_image(frame, where, self.config.max_frame_side)  # decodes: rejects corrupt images now
            K = frame_intrinsics(frame, where)
            if not frame.HasField("camera_pose"):
                raise DataError(f"{where}: scan frames need camera_pose")
            T = pose_to_matrix(frame.camera_pose, where)
            box = frame_box(frame, where)
            name = f"images/{n:06d}.{image_extension(frame.image)}"
            self.store.put(prefix + name, frame.image)
            names.append(name)
            Ks.append(K)
            poses.append(T)
            boxes.append(np.full(4, np.nan) if box is None else box)
        if len(names) < MIN_SCAN_FRAMES:
            raise DataError(f"scan has {len(names)} frames; at least {MIN_SCAN_FRAMES} are needed")
        box3d = box3d_from_proto(header.box, "scan header")
        manifest = scan_manifest(
            header.name or object_id, box3d, names, np.stack(Ks), np.stack(poses), np.stack(boxes)
        )
        self.store.put(prefix + "scan.json", json.dumps(manifest).encode())
        return len(names)

    def _submit(self, record: catalog.ObjectRecord, version: int, scan_version: int) -> str:
        job_id = f"map-{record.object_id}-v{version}-{uuid.uuid4().hex[:8]}"  # parsed back by JOB_ID
        record.pending_version, record.status, record.error, record.job_id = (
            version,
            catalog.ObjectStatus.QUEUED,
            "",
            job_id,
        )
        catalog.write_record(self.store, record)
        self.queue.submit(
            MAP_JOB,
            {
                "store_url": self.config.store,
                "object_id": record.object_id,
                "version": version,
                "scan_version": scan_version,
                "feature": record.feature,
                "pair_matcher": self.config.mapping_pair_matcher,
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

    @grpc_errors
    def UploadScan(self, request_iterator, context):
        header, feature = self._header(next(request_iterator, pb.UploadScanRequest()))
        object_id = header.object_id
        try:
            record = catalog.read_record(self.store, object_id)
            if not header.replace:
                raise AlreadyExists(f"object {object_id!r} exists; set replace to upload a new version")
            record.feature = feature
        except KeyNotFound:
            record = catalog.ObjectRecord(object_id=object_id, name=header.name or object_id, feature=feature)
        box = box3d_from_proto(header.box, "scan header")
        record.box_min, record.box_max = box.min.tolist(), box.max.tolist()
        version = record.next_version()
        try:
            frames = self._store_frames(request_iterator, object_id, version, header)
        except BaseException:
            # a rejected or cancelled upload leaves nothing behind; earlier versions are untouched
            self.store.delete_prefix(catalog.scan_prefix(object_id, version))
            raise
        log.info(
            "stored scan", extra={"fields": {"object_id": object_id, "version": version, "frames": frames}}
        )
        job_id = self._submit(record, version, version)
        return pb.UploadScanResponse(object=object_info(record), job_id=job_id)

    @grpc_errors
    def RemapObject(self, request, context):
        record = catalog.read_record(self.store, catalog.validate_object_id(request.object_id))
        scan_version = max([record.version, *record.versions])
        if scan_version == 0:
            raise DataError(f"object {record.object_id!r} has no mapped version to remap from yet")
        if request.feature:
            if request.feature not in EXTRACTORS:
                raise DataError(f"unknown feature {request.feature!r}; choose one of {sorted(EXTRACTORS)}")
            record.feature = request.feature
        job_id = self._submit(record, record.next_version(), scan_version)
        return pb.UploadScanResponse(object=object_info(record), job_id=job_id)

    @grpc_errors
    def WatchJob(self, request, context):
        last = None
        while context.is_active():
            status = self.queue.status(request.job_id)
            progress = pb.JobProgress(
                job_id=status.job_id,
                state=JOB_STATE[status.state],
                stage=status.stage,
                fraction=status.fraction,
                message=status.error or status.message,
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
            catalog.validate_object_id(request.page_token)
        records, token = catalog.list_records(self.store, size, request.page_token)
        return pb.ListObjectsResponse(objects=[object_info(r) for r in records], next_page_token=token)

    @grpc_errors
    def DeleteObject(self, request, context):
        object_id = catalog.validate_object_id(request.object_id)
        catalog.read_record(self.store, object_id)  # NOT_FOUND for unknown objects
        catalog.delete_object(self.store, object_id)
        return pb.DeleteObjectResponse()


def add_to_server(service: MapperService, server: grpc.Server) -> None:
    pb_grpc.add_MapperServicer_to_server(service, server)
