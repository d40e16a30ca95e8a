"""Scans without a box or without poses through the mapping API: registration, its report, a corrected box,
and the answers to bad uploads."""

from __future__ import annotations

import json
import re

import grpc
import numpy as np
import pytest

from onepose.core.geometry import object_crop_box
from onepose.core.scan import ScaleSource, ScanInput, ScanKind
from onepose.core.sequence import Box3D
from onepose.evaluation.registration import found_box_iou
from onepose.readers.scan import REGISTERED, read_scan
from services.client.client import make_frame, scale_source_to_proto, scan_input_frames
from services.common import catalog
from services.common.api import box3d_to_proto, matrix_to_pose, pb
from tests.helpers.registration_case import BOARD, render_registration_scan
from tests.helpers.services import TOKEN, Services, base_config


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    return render_registration_scan(tmp_path_factory.mktemp("orbit"))[0]


@pytest.fixture
def services(tmp_path):
    s = Services(base_config("file://" + str(tmp_path / "store")))
    yield s
    s.stop()


def unposed(seq, scale: ScaleSource | None = None) -> ScanInput:
    scale = scale or ScaleSource()
    return ScanInput(ScanKind.UNPOSED, seq.name, seq.image_paths, seq.frame_ids, seq.K, None, scale=scale)


def stages(client, job_id: str) -> tuple[list[str], pb.JobProgress]:
    seen, last = [], None
    for last in client.watch_job(job_id, timeout=600):
        if last.stage and (not seen or seen[-1] != last.stage):
            seen.append(last.stage)
    return seen, last


def test_unposed_scan_registers_maps_localizes_and_takes_a_corrected_box(services, orbit, tmp_path):
    client = services.client
    upload = client.register_scan_input(unposed(orbit, ScaleSource("board", BOARD)), "cup", progress=False)
    seen, final = stages(client, upload.job_id)
    assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
    order = [seen.index(stage) for stage in ("sfm", "box", "scale", "features")]
    assert order == sorted(order)
    info = client.get_object("cup")
    r = info.registration
    assert r.kind == pb.SCAN_KIND_UNPOSED and r.frames == len(orbit) and r.registered_frames >= 0.9 * r.frames
    assert r.scale_source == pb.SCALE_SOURCE_MARKER_BOARD and r.metric and 0 < r.scale_spread < 0.02
    assert info.stats.points > 200 and info.stats.frames == len(orbit)
    # the registered scan lies beside the upload, in the object frame the box refers to
    store = services.mapper_service.store
    registered_dir = tmp_path / "registered"
    for key in store.list(catalog.scan_prefix("cup", 1)):
        path = registered_dir / key[len(catalog.scan_prefix("cup", 1)) :]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(store.get(key))
    found = read_scan(registered_dir, REGISTERED)
    box = Box3D(np.array(info.box.min), np.array(info.box.max))
    assert np.allclose(found.box.min, box.min) and found_box_iou(found, orbit) > 0.7
    # a frame localizes in the registered frame, where its registered pose is the truth
    frame = make_frame(found.load_image(0), found.K[0], "q0")
    crop = object_crop_box(found.K[0], found.T_cam_obj[0], found.box)
    frame.box.CopyFrom(pb.Box2D(x0=crop[0], y0=crop[1], x1=crop[2], y1=crop[3]))
    result = client.localize("cup", frame, box_source=pb.BOX_SOURCE_FRAME).result
    assert result.status == pb.POSE_STATUS_OK
    t = np.array(result.pose.translation)
    assert np.linalg.norm(t - found.T_cam_obj[0][:3, 3]) < 0.02

    smaller = Box3D(0.8 * box.min, 0.8 * box.max)  # the user's correction
    remap = client.remap_object("cup", box=smaller)
    seen, final = stages(client, remap.job_id)
    assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
    assert "sfm" not in seen  # the registration is reused: the corrected box means the same object frame
    info2 = client.get_object("cup")
    assert info2.version == 2 and np.allclose(info2.box.max, smaller.max)
    assert info2.registration == info.registration


def test_posed_scan_without_a_box_has_it_found(services, orbit):
    client = services.client
    scan = ScanInput(
        ScanKind.POSED_NO_BOX, orbit.name, orbit.image_paths, orbit.frame_ids, orbit.K, orbit.T_cam_obj
    )
    upload = client.register_scan_input(scan, "mug", progress=False)
    final = client.wait_for_job(upload.job_id, progress=False, timeout=600)
    assert final.state == pb.JOB_STATE_SUCCEEDED, final.message
    info = client.get_object("mug")
    assert info.registration.kind == pb.SCAN_KIND_POSED_NO_BOX
    assert info.registration.scale_source == pb.SCALE_SOURCE_METRIC_POSES and info.registration.metric
    size = np.subtract(info.box.max, info.box.min)
    true_size = orbit.box.max - orbit.box.min
    assert np.all(np.abs(np.sort(size[:2]) - np.sort(true_size[:2])) < 0.02)


def test_promised_board_not_found_fails_the_job_naming_it(services, orbit):
    client = services.client
    other = ScaleSource("board", type(BOARD)(6, 9, 0.03, 0.022, "DICT_5X5_100"))  # not the one in view
    upload = client.register_scan_input(unposed(orbit, other), "cup", progress=False)
    final = client.wait_for_job(upload.job_id, progress=False, timeout=600)
    assert final.state == pb.JOB_STATE_FAILED
    assert "marker board: found in 0 registered frames" in final.message and "DICT_5X5_100" in final.message
    info = client.get_object("cup")
    assert info.status == pb.OBJECT_STATUS_FAILED and "marker board" in info.error


def upload_requests(header: pb.ScanHeader, frames: list[pb.Frame]):
    yield pb.UploadScanRequest(header=header)
    for frame in frames:
        yield pb.UploadScanRequest(frame=frame)
    yield pb.UploadScanRequest(end=pb.ScanEnd(frame_count=len(frames)))


def header(**fields) -> pb.ScanHeader:
    return pb.ScanHeader(object_id="bad", expect_end=True, **fields)


def no_intrinsics(frame: pb.Frame) -> pb.Frame:
    frame.ClearField("intrinsics")
    return frame


def with_pose(frame: pb.Frame) -> pb.Frame:
    frame.camera_pose.CopyFrom(matrix_to_pose(np.eye(4)))
    return frame


BOARD_SCALE = pb.ScaleSource(kind=pb.SCALE_SOURCE_MARKER_BOARD)
BAD_UPLOADS = {
    "too few frames": (
        header(kind=pb.SCAN_KIND_UNPOSED),
        lambda f: f[:5],
        "unposed scan has 5 frames; at least 8",
    ),
    "box with an unposed scan": (
        header(kind=pb.SCAN_KIND_UNPOSED, box=box3d_to_proto(Box3D(-np.ones(3), np.ones(3)))),
        lambda f: f,
        "has its box found; send no box",
    ),
    "pose in an unposed frame": (
        header(kind=pb.SCAN_KIND_UNPOSED),
        lambda f: [f[0], with_pose(f[1]), *f[2:]],
        "frame 1 ('000004'): unposed scans carry no camera_pose",
    ),
    "intrinsics on some frames only": (
        header(kind=pb.SCAN_KIND_UNPOSED),
        lambda f: [f[0], no_intrinsics(f[1]), *f[2:]],
        "intrinsics are missing while frame 0 has them",
    ),
    "posed no box without poses": (
        header(kind=pb.SCAN_KIND_POSED_NO_BOX),
        lambda f: f,
        "posed_no_box scan frames need camera_pose",
    ),
    "scale for a posed scan": (
        header(kind=pb.SCAN_KIND_POSED_NO_BOX, scale=scale_source_to_proto(ScaleSource("board", BOARD))),
        lambda f: f,
        "a scale source is for unposed scans",
    ),
    "board without its layout": (
        header(kind=pb.SCAN_KIND_UNPOSED, scale=BOARD_SCALE),
        lambda f: f,
        "needs the board's layout",
    ),
    "known dimension without its axis": (
        header(
            kind=pb.SCAN_KIND_UNPOSED,
            scale=pb.ScaleSource(kind=pb.SCALE_SOURCE_KNOWN_DIMENSION, dimension_m=0.1),
        ),
        lambda f: f,
        "needs scale.dimension",
    ),
    "negative dimension": (
        header(
            kind=pb.SCAN_KIND_UNPOSED,
            scale=pb.ScaleSource(
                kind=pb.SCALE_SOURCE_KNOWN_DIMENSION, dimension=pb.BOX_DIMENSION_HEIGHT, dimension_m=-1
            ),
        ),
        lambda f: f,
        "must be positive",
    ),
    "bad board": (
        header(
            kind=pb.SCAN_KIND_UNPOSED,
            scale=pb.ScaleSource(
                kind=pb.SCALE_SOURCE_MARKER_BOARD,
                board=pb.MarkerBoard(squares_x=5, squares_y=7, square_length_m=0.02, marker_length_m=0.03),
            ),
        ),
        lambda f: f,
        "the marker must be smaller than its square",
    ),
}


@pytest.mark.parametrize("case", BAD_UPLOADS)
def test_bad_registration_uploads_are_invalid_argument_and_store_nothing(services, orbit, case):
    head, change, text = BAD_UPLOADS[case]
    frames = change(list(scan_input_frames(unposed(orbit))))
    with pytest.raises(grpc.RpcError) as e:
        services.client.mapper.UploadScan(upload_requests(head, frames), metadata=services.client.metadata)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
    assert text in e.value.details(), e.value.details()
    assert services.mapper_service.store.list("objects/") == []
    assert services.client.list_objects() is not None  # still serving


def test_client_cli_uploads_a_folder_of_plain_frames(services, orbit, tmp_path, capsys):
    from services.client.__main__ import main

    frames = tmp_path / "frames"
    frames.mkdir()
    for i, path in enumerate(orbit.image_paths):
        (frames / f"{i:04d}.png").write_bytes(path.read_bytes())
    K = orbit.K[0]
    main(
        [
            "--mapper", f"127.0.0.1:{services.mapper.port}", "--token", TOKEN,
            "register", "--object-id", "cup", "--video", str(frames),
            "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}",
            "--known-dimension", "height=0.07", "--no-wait",
        ]
    )  # fmt: skip
    out = capsys.readouterr().out
    kept = int(re.search(r"kept (\d+) frames", out)[1])  # by motion: some of the orbit's steps are short
    assert 8 <= kept <= len(orbit) and f"uploaded {kept} frames as cup" in out
    manifest = services.mapper_service.store.get(catalog.scan_prefix("cup", 1) + "scan.json")
    meta = json.loads(manifest)
    assert meta["kind"] == "unposed" and meta["box"] is None and len(meta["frames"]) == kept
    assert meta["scale"] == {"source": "dimension", "board": None, "dimension": {"axis": "height", "m": 0.07}}
    assert all(f["T_cam_obj"] is None and f["K"] is not None for f in meta["frames"])
