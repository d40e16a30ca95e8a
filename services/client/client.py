"""Typed Python client of the mapper and localizer services."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import grpc
import numpy as np
from tqdm import tqdm

from onepose.core.scan import ScaleSource, ScanInput, ScanKind
from onepose.core.sequence import Box3D, DataError, PosedSequence, read_image
from onepose.readers import read_onepose_sequence, read_scan

from ..common.api import box3d_to_proto, matrix_to_pose, pb, pb_grpc

MiB = 1024 * 1024
TERMINAL = (pb.JOB_STATE_SUCCEEDED, pb.JOB_STATE_FAILED)


def encode_image(image: np.ndarray, quality: int = 90) -> bytes:
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise DataError("image could not be encoded as JPEG")
    return data.tobytes()


def make_frame(
    image: np.ndarray | bytes,
    K: np.ndarray | None,
    frame_id: str,
    size: tuple[int, int] | None = None,
    box: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    timestamp: float | None = None,
    device_pose: np.ndarray | None = None,
    gravity: np.ndarray | None = None,
) -> pb.Frame:
    """A Frame message; `image` is an RGB array (JPEG-encoded here)
    or already-encoded JPEG/PNG bytes with `size`. AR sessions add `device_pose` (4x4 camera-to-world,
    OpenCV camera axes, metres) and `gravity` (unit, down, in the camera frame); services/client/ar.py
    converts ARKit's and ARCore's. K None: no intrinsics (unposed scans that have them estimated)."""
    if isinstance(image, np.ndarray):
        size = (image.shape[1], image.shape[0])
        image = encode_image(image)
    if size is None:
        raise ValueError("size (width, height) is needed with encoded image bytes")
    frame = pb.Frame(
        image=image,
        width=size[0],
        height=size[1],
        frame_id=frame_id,
        timestamp=time.time() if timestamp is None else timestamp,
    )
    if K is not None:
        frame.intrinsics.CopyFrom(pb.Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]))
    if box is not None and not np.isnan(box).any():
        frame.box.CopyFrom(pb.Box2D(x0=box[0], y0=box[1], x1=box[2], y1=box[3]))
    if pose is not None:
        frame.camera_pose.CopyFrom(matrix_to_pose(pose))
    if device_pose is not None:
        frame.device_pose.CopyFrom(matrix_to_pose(np.asarray(device_pose, float)))
    if gravity is not None:
        frame.gravity[:] = np.asarray(gravity, float).tolist()
    return frame


def file_image(path: Path) -> tuple[np.ndarray | bytes, tuple[int, int] | None]:
    """An image file's own bytes and size when it is JPEG or PNG (sent as they are), else its pixels."""
    data = Path(path).read_bytes()
    if data.startswith(b"\x89PNG") or data.startswith(b"\xff\xd8"):
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DataError(f"{path}: image cannot be decoded")
        return data, (image.shape[1], image.shape[0])
    return read_image(path), None


def sequence_frames(seq: PosedSequence, with_pose: bool, with_box: bool = True) -> Iterator[pb.Frame]:
    """Frames of a sequence, sending the image files' own bytes when they are JPEG or PNG."""
    for i, path in enumerate(seq.image_paths):
        image_or_bytes, size = file_image(path)
        box = seq.boxes2d[i] if with_box and seq.boxes2d is not None else None
        yield make_frame(
            image_or_bytes, seq.K[i], seq.frame_ids[i], size, box, seq.T_cam_obj[i] if with_pose else None
        )


def scan_input_frames(scan: ScanInput) -> Iterator[pb.Frame]:
    """Frames of a scan without a box: intrinsics when known, world-to-camera poses when posed, gravity when
    known."""
    for i, path in enumerate(scan.image_paths):
        image_or_bytes, size = file_image(path)
        yield make_frame(
            image_or_bytes,
            None if scan.K is None else scan.K[i],
            scan.frame_ids[i],
            size,
            pose=None if scan.T_cam_world is None else scan.T_cam_world[i],
            gravity=None if scan.gravity is None or np.isnan(scan.gravity[i]).any() else scan.gravity[i],
        )


def scale_source_to_proto(scale: ScaleSource) -> pb.ScaleSource:
    if scale.kind == "board":
        b = scale.board
        board = pb.MarkerBoard(
            squares_x=b.squares_x,
            squares_y=b.squares_y,
            square_length_m=b.square_length_m,
            marker_length_m=b.marker_length_m,
            dictionary=b.dictionary,
        )
        return pb.ScaleSource(kind=pb.SCALE_SOURCE_MARKER_BOARD, board=board)
    if scale.kind == "dimension":
        dimension = {
            "length": pb.BOX_DIMENSION_LENGTH,
            "width": pb.BOX_DIMENSION_WIDTH,
            "height": pb.BOX_DIMENSION_HEIGHT,
        }
        return pb.ScaleSource(
            kind=pb.SCALE_SOURCE_KNOWN_DIMENSION,
            dimension=dimension[scale.dimension_axis],
            dimension_m=scale.dimension_m,
        )
    return pb.ScaleSource(kind=pb.SCALE_SOURCE_NONE)


SCAN_KIND_PB = {ScanKind.POSED_NO_BOX: pb.SCAN_KIND_POSED_NO_BOX, ScanKind.UNPOSED: pb.SCAN_KIND_UNPOSED}


def read_sequence_dir(path: Path | str) -> PosedSequence:
    """A scan-layout (scan.json) or OnePose-layout (color/, intrin_ba/, poses_ba/) directory."""
    path = Path(path)
    if (path / "scan.json").is_file():
        return read_scan(path)
    if (path / "color").is_dir():
        return read_onepose_sequence(path)
    raise DataError(f"{path}: neither a scan (scan.json) nor a OnePose sequence (color/)")


class OnePoseClient:
    def __init__(
        self,
        mapper: str | None = "127.0.0.1:50051",
        localizer: str | None = "127.0.0.1:50052",
        token: str | None = None,
        max_message_bytes: int = 8 * MiB,
    ):
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ]
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.localizer_address, self.channel_options = localizer, options
        self._channels = []
        if mapper:
            channel = grpc.insecure_channel(mapper, options=options)
            self._channels.append(channel)
            self.mapper = pb_grpc.MapperStub(channel)
        if localizer:
            # round_robin spreads streams over every address a (headless) DNS name resolves to
            channel = grpc.insecure_channel(
                localizer, options=[*options, ("grpc.lb_policy_name", "round_robin")]
            )
            self._channels.append(channel)
            self.localizer = pb_grpc.LocalizerStub(channel)

    def close(self) -> None:
        for channel in self._channels:
            channel.close()

    def __enter__(self) -> OnePoseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- mapping ------------------------------------------------------------------------------

    def register_scan(
        self,
        seq: PosedSequence,
        object_id: str,
        name: str | None = None,
        feature: str = "xfeat",
        replace: bool = False,
        progress: bool = True,
        box: Box3D | None = None,
    ) -> pb.UploadScanResponse:
        header = pb.ScanHeader(
            object_id=object_id,
            name=name or seq.name,
            box=box3d_to_proto(box or seq.box),
            feature=feature,
            replace=replace,
            expect_end=True,  # a stream cut short by a crash or cancel is then never taken for a whole scan
        )

        def requests() -> Iterator[pb.UploadScanRequest]:
            yield pb.UploadScanRequest(header=header)
            sent = 0
            for frame in tqdm(
                sequence_frames(seq, with_pose=True),
                total=len(seq),
                desc=f"upload {object_id}",
                unit="frame",
                disable=not progress,
            ):
                yield pb.UploadScanRequest(frame=frame)
                sent += 1
            yield pb.UploadScanRequest(end=pb.ScanEnd(frame_count=sent))

        return self.mapper.UploadScan(requests(), metadata=self.metadata)

    def register_scan_input(
        self,
        scan: ScanInput,
        object_id: str,
        feature: str = "xfeat",
        replace: bool = False,
        progress: bool = True,
    ) -> pb.UploadScanResponse:
        """Upload a scan without a box (posed, no box) or without poses (unposed): the mapper registers it."""
        if scan.kind not in SCAN_KIND_PB:
            raise ValueError("a posed scan with a box goes through register_scan")
        header = pb.ScanHeader(
            object_id=object_id,
            name=scan.name,
            feature=feature,
            replace=replace,
            expect_end=True,
            kind=SCAN_KIND_PB[scan.kind],
        )
        if scan.kind == ScanKind.UNPOSED:
            header.scale.CopyFrom(scale_source_to_proto(scan.scale))

        def requests() -> Iterator[pb.UploadScanRequest]:
            yield pb.UploadScanRequest(header=header)
            sent = 0
            frames = scan_input_frames(scan)
            for frame in tqdm(
                frames, total=len(scan.image_paths), desc=f"upload {object_id}", disable=not progress
            ):
                yield pb.UploadScanRequest(frame=frame)
                sent += 1
            yield pb.UploadScanRequest(end=pb.ScanEnd(frame_count=sent))

        return self.mapper.UploadScan(requests(), metadata=self.metadata)

    def watch_job(self, job_id: str, timeout: float | None = None) -> Iterator[pb.JobProgress]:
        return self.mapper.WatchJob(
            pb.WatchJobRequest(job_id=job_id), metadata=self.metadata, timeout=timeout
        )

    def wait_for_job(
        self, job_id: str, progress: bool = True, timeout: float | None = 3600
    ) -> pb.JobProgress:
        last = None
        with tqdm(total=100, desc=f"map {job_id}", unit="%", disable=not progress) as bar:
            for last in self.watch_job(job_id, timeout):
                bar.n = round(100 * last.fraction)
                bar.set_postfix_str(last.stage)
                bar.refresh()
        if last is None or last.state not in TERMINAL:
            raise RuntimeError(f"job {job_id} ended without a final state")
        return last

    def get_object(self, object_id: str) -> pb.ObjectInfo:
        return self.mapper.GetObject(pb.GetObjectRequest(object_id=object_id), metadata=self.metadata)

    def list_objects(self, page_size: int = 100) -> Iterator[pb.ObjectInfo]:
        token = ""
        while True:
            page = self.mapper.ListObjects(
                pb.ListObjectsRequest(page_size=page_size, page_token=token), metadata=self.metadata
            )
            yield from page.objects
            token = page.next_page_token
            if not token:
                return

    def delete_object(self, object_id: str) -> None:
        self.mapper.DeleteObject(pb.DeleteObjectRequest(object_id=object_id), metadata=self.metadata)

    def remap_object(
        self, object_id: str, feature: str = "", box: Box3D | None = None
    ) -> pb.UploadScanResponse:
        """A new version from the stored scan; `box` corrects the object's box (in its object frame)."""
        request = pb.RemapObjectRequest(object_id=object_id, feature=feature)
        if box is not None:
            request.box.CopyFrom(box3d_to_proto(box))
        return self.mapper.RemapObject(request, metadata=self.metadata)

    # --- localization -------------------------------------------------------------------------

    def localize(
        self,
        object_id: str,
        frame: pb.Frame,
        matcher: str = "",  # empty: the replica's default (ONEPOSE_DEFAULT_MATCHER)
        box_source: int = pb.BOX_SOURCE_UNSPECIFIED,
        timeout: float = 30,
    ) -> pb.LocalizeResponse:
        request = pb.LocalizeRequest(
            object_id=object_id,
            frame=frame,
            options=pb.LocalizeOptions(matcher=matcher, box_source=box_source),
        )
        return self.localizer.Localize(request, metadata=self.metadata, timeout=timeout)

    def stream_poses(
        self,
        object_ids: list[str],
        frames: Iterable[pb.Frame],
        matcher: str = "",  # empty: the replica's default (ONEPOSE_DEFAULT_MATCHER)
        box_source: int = pb.BOX_SOURCE_UNSPECIFIED,
        anchoring: int = pb.ANCHORING_MODE_UNSPECIFIED,
        verify_interval_s: float = 0.0,
        disable_tracking: bool = False,
        lockstep: bool = False,
    ) -> Iterator[pb.StreamPosesResponse]:
        """Responses as they come: one per processed frame, plus SKIPPED ones for frames the server
        dropped (it was busy, and no track could follow them)."""

        def requests() -> Iterator[pb.StreamPosesRequest]:
            yield pb.StreamPosesRequest(
                config=pb.StreamConfig(
                    object_ids=object_ids,
                    options=pb.LocalizeOptions(matcher=matcher, box_source=box_source),
                    anchoring=anchoring,
                    verify_interval_s=verify_interval_s,
                    disable_tracking=disable_tracking,
                    lockstep=lockstep,
                )
            )
            for frame in frames:
                yield pb.StreamPosesRequest(frame=frame)

        return self.localizer.StreamPoses(requests(), metadata=self.metadata)

    def stream_poses_lockstep(
        self,
        object_ids: list[str],
        frames: Iterable[pb.Frame],
        matcher: str = "",  # empty: the replica's default (ONEPOSE_DEFAULT_MATCHER)
        box_source: int = pb.BOX_SOURCE_UNSPECIFIED,
        **stream_options,
    ) -> Iterator[tuple[pb.StreamPosesResponse, float]]:
        """(response, round trip ms) for every frame: the next frame is taken from `frames` and sent once the
        previous answer arrived and the caller has seen it, so none is dropped (a recorded video processed
        offline; a live camera uses `stream_poses`), and a frame may depend on the last answer (an AR client
        sending the image only when asked). The stream says so (`lockstep`, unless told otherwise: frames
        released at a camera's pace are live): the server searches for a lost object on its frame."""
        stream_options.setdefault("lockstep", True)
        turn, ended = threading.Semaphore(1), threading.Event()
        sent: dict[str, float] = {}

        def paced() -> Iterator[pb.Frame]:
            remaining = iter(frames)
            while True:
                turn.acquire()
                frame = None if ended.is_set() else next(remaining, None)
                if frame is None:
                    return
                sent[frame.frame_id] = time.perf_counter()
                yield frame

        try:
            for response in self.stream_poses(object_ids, paced(), matcher, box_source, **stream_options):
                yield response, (time.perf_counter() - sent[response.frame_id]) * 1000
                turn.release()
        finally:  # an error or an early stop: wake the request thread, which would otherwise wait forever
            ended.set()
            turn.release()


def ar_session_frames(session_dir: Path | str) -> Iterator[pb.Frame]:
    """Frames of a recorded (or synthetic) AR session folder, with its device poses, gravity and timestamps
    (`onepose.synthetic.ar_session` layout)."""
    from onepose.synthetic.ar_session import read_ar_session

    session = read_ar_session(session_dir)
    for frame, T_world_cam, gravity, t in zip(
        sequence_frames(session.sequence, with_pose=False, with_box=False),
        session.T_world_cam,
        session.gravity,
        session.timestamps,
        strict=True,
    ):
        frame.device_pose.CopyFrom(matrix_to_pose(T_world_cam))
        frame.gravity[:] = gravity.tolist()
        frame.timestamp = float(t)
        yield frame


def at_their_timestamps(frames: Iterable[pb.Frame]) -> Iterator[pb.Frame]:
    """Frames released at the pace of their timestamps, as the camera took them: a recorded AR session
    replayed faster than real time would let the server's background checks fall behind in stream time."""
    start, first = time.perf_counter(), None
    for frame in frames:
        first = frame.timestamp if first is None else first
        time.sleep(max(0.0, start + frame.timestamp - first - time.perf_counter()))
        yield frame


def pose_source_name(result: pb.PoseResult) -> str:
    """estimated | tracked | anchored | predicted, or lost when the result has no pose."""
    if result.status != pb.POSE_STATUS_OK:
        return "lost"
    return pb.PoseSource.Name(result.source).removeprefix("POSE_SOURCE_").lower()


def pose_matrix(pose: pb.Pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(pose.rotation).reshape(3, 3)
    T[:3, 3] = pose.translation
    return T
