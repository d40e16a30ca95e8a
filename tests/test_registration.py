"""Registration of scans without a box or poses: box fit, scale, frame selection, manifests, and the whole
chain on a rendered orbit (structure from motion included)."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from onepose.core.geometry import camera_center, inverse
from onepose.core.scan import BoardSpec, ScaleSource, ScanInput, ScanKind, parse_scale
from onepose.core.sequence import Box3D, DataError
from onepose.evaluation.registration import box_iou, camera_errors, found_box_iou
from onepose.readers.scan import read_scan, read_scan_input, write_scan_manifest
from onepose.registration.box import find_box, points_in_boxes
from onepose.registration.register import RegistrationConfig, looking_at_the_object, register_scan, world_up
from onepose.registration.scale import board_scale, detect_board, dimension_scale, umeyama
from onepose.registration.sfm import SfMConfig, reconstruct
from onepose.registration.video import select_frames
from onepose.synthetic.cameras import camera_matrix, look_at
from tests.helpers.registration_case import BOARD, render_registration_scan, tight_box


def ring_cameras(target: np.ndarray, radius: float, height: float, n: int = 12) -> np.ndarray:
    """(n, 4, 4) world-to-camera poses on a ring, looking at target (world z up)."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = target + np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, height)], 1)
    return np.stack([look_at(eye, target) for eye in eyes])


def box_surface(size, yaw_deg: float, centre, n: int, rng) -> np.ndarray:
    """Points on the 5 visible faces of a box standing on z = 0 (no bottom face)."""
    half = np.asarray(size) / 2
    pts = rng.uniform(-half, half, (n, 3))
    face = rng.integers(0, 5, n)  # +-x, +-y, +z
    axis = np.array([0, 0, 1, 1, 2])[face]
    sign = np.array([1, -1, 1, -1, 1])[face]
    pts[np.arange(n), axis] = sign * half[axis]
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return pts @ R.T + np.array([centre[0], centre[1], half[2]])


def similarity(points: np.ndarray, cameras: np.ndarray, s: float, R: np.ndarray, t: np.ndarray):
    """Points and world-to-camera poses expressed in the world x' = s R x + t (units of 1/s metres...)."""
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = R, t / s
    moved = []
    for T in cameras:
        T2 = T @ inverse(S)
        T2[:3, 3] *= s
        moved.append(T2)
    return s * points @ R.T + t, np.stack(moved)


def random_rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("top_points", [1000, 6000])  # a flat top richer in points than the floor
def test_box_fit_on_a_known_point_cloud(top_points):
    rng = np.random.default_rng(0)
    size, yaw, centre = np.array([0.2, 0.12, 0.08]), 30.0, (0.05, -0.02)
    floor = np.column_stack([rng.uniform(-0.5, 0.5, (4000, 2)), np.zeros(4000)])
    floor = floor[np.abs(floor[:, :2] - centre).max(1) > 0.13]  # not under the box
    obj = box_surface(size, yaw, centre, 3000, rng)
    top = box_surface(size * [1, 1, 1], yaw, centre, top_points * 5, rng)
    top = top[np.isclose(top[:, 2], size[2])][:top_points]
    points = np.concatenate([floor, obj, top]) + rng.normal(0, 0.0005, (len(floor) + len(obj) + len(top), 3))
    cameras = ring_cameras(np.array([*centre, 0.04]), 0.45, 0.3)
    # the registration's world: any rotation, translation and units
    s, R, t = 3.7, random_rotation(rng), rng.normal(size=3)
    points, cameras = similarity(points, cameras, s, R, t)
    found = find_box(points, cameras)
    measured = (found.tight.max - found.tight.min) / s
    np.testing.assert_allclose(measured, size, rtol=0.04)
    np.testing.assert_allclose(found.T_world_obj[:3, 2], R @ [0, 0, 1], atol=0.01)  # z: the floor's normal
    x_true = R @ [np.cos(np.radians(yaw)), np.sin(np.radians(yaw)), 0]
    assert abs(found.T_world_obj[:3, 0] @ x_true) > 0.999  # x along the longer side
    # the found box (padded) contains every object point, the tight one is the object
    in_obj = (points[len(floor) :] - found.T_world_obj[:3, 3]) @ found.T_world_obj[:3, :3]
    assert found.box.contains(in_obj).mean() > 0.99
    truth = Box3D(-size / 2, size / 2)
    T = np.eye(4)  # true object frame -> found object frame
    T_world_true = np.eye(4)
    c, sn = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    T_world_true[:3, :3] = s * R @ np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    T_world_true[:3, 3] = s * R @ [*centre, size[2] / 2] + t
    T = np.linalg.inv(found.T_world_obj) @ T_world_true
    assert box_iou(truth, T, found.tight) > 0.85


def test_box_fit_without_an_object_names_the_problem():
    rng = np.random.default_rng(1)
    floor = np.column_stack([rng.uniform(-0.5, 0.5, (3000, 2)), rng.normal(0, 0.0005, 3000)])
    with pytest.raises(DataError, match="too little texture"):
        find_box(floor, ring_cameras(np.zeros(3), 0.45, 0.3))


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(20, 3))
    R = random_rotation(rng)
    s, R2, t = umeyama(a, 2.5 * a @ R.T + [1, 2, 3])
    assert s == pytest.approx(2.5) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])


def board_views(cameras: np.ndarray, K: np.ndarray, size=(640, 480)) -> list[np.ndarray]:
    """RGB views of BOARD lying face up on z = 0, its first corner at the origin, on a grey floor."""
    board = BOARD.board()
    texels_per_m = 2000
    w, h = BOARD.squares_x * BOARD.square_length_m, BOARD.squares_y * BOARD.square_length_m
    image = board.generateImage((round(w * texels_per_m), round(h * texels_per_m)))
    # texture pixel (u, v) -> floor point (u, -v) / texels_per_m: the board's own y runs down its rows and its
    # z into it, so a board lying face up has y and z opposite the world's
    A = np.diag([1 / texels_per_m, -1 / texels_per_m, 1.0])
    views = []
    for T in cameras:
        H = K @ T[:3][:, [0, 1, 3]] @ A
        view = cv2.warpPerspective(image, H, size, borderValue=128)
        views.append(np.repeat(view[..., None], 3, -1))
    return views


def test_board_scale_recovers_the_units_of_a_reconstruction():
    K = camera_matrix((640, 480), 60)
    centre = np.array([0.075, -0.105, 0.0])
    cameras = ring_cameras(centre, 0.3, 0.4, n=8)
    views = board_views(cameras, K)
    assert all(len(detect_board(v, BOARD)[0]) >= 6 for v in views)
    units = 2.5  # metres per unit of the made-up reconstruction
    rng = np.random.default_rng(3)
    _, sfm_cameras = similarity(
        np.zeros((1, 3)), cameras, 1 / units, random_rotation(rng), rng.normal(size=3)
    )
    estimate = board_scale(lambda i: views[i], np.stack([K] * 8), sfm_cameras, list(range(8)), BOARD)
    assert estimate.metres_per_unit == pytest.approx(units, rel=0.005)
    assert estimate.frames == 8 and estimate.spread < 0.01


def test_no_board_where_one_was_promised_names_the_board():
    K = camera_matrix((640, 480), 60)
    cameras = ring_cameras(np.zeros(3), 0.3, 0.4, n=4)
    grey = [np.full((480, 640, 3), 128, np.uint8)] * 4
    with pytest.raises(DataError, match="marker board: found in 0 registered frames.*5x7 DICT_4X4_50"):
        board_scale(lambda i: grey[i], np.stack([K] * 4), cameras, list(range(4)), BOARD)


def test_dimension_scale_and_scale_sources():
    box = Box3D(np.array([-2.0, -1.0, -0.5]), np.array([2.0, 1.0, 0.5]))
    assert dimension_scale(box, "length", 0.2).metres_per_unit == pytest.approx(0.05)
    assert dimension_scale(box, "width", 0.2).metres_per_unit == pytest.approx(0.1)
    assert dimension_scale(box, "height", 0.2).metres_per_unit == pytest.approx(0.2)
    assert parse_scale("5x7:0.03:0.022") == ScaleSource("board", BoardSpec(5, 7, 0.03, 0.022))
    assert parse_scale(dimension="height=0.12") == ScaleSource("dimension", None, "height", 0.12)
    assert parse_scale() == ScaleSource()
    for bad, text in [
        (dict(board="5x7:0.03"), "expected SXxSY"),
        (dict(board="5x7:0.02:0.03"), "marker must be smaller"),
        (dict(board="5x7:0.03:0.02:DICT_NOPE"), "unknown ArUco dictionary"),
        (dict(dimension="depth=0.1"), "is not one of"),
        (dict(dimension="height=-1"), "must be positive"),
        (dict(board="5x7:0.03:0.022", dimension="height=0.1"), "not both"),
    ]:
        with pytest.raises(DataError, match=text):
            parse_scale(**bad)


def test_frames_turned_away_from_the_object_are_dropped():
    cameras = ring_cameras(np.zeros(3), 0.4, 0.3)
    turned = cameras.copy()
    turned[3, :3] = np.diag([-1.0, 1.0, -1.0]) @ turned[3, :3]  # looks away, as a mis-registered frame
    kept = looking_at_the_object(turned, np.arange(12), RegistrationConfig())
    assert list(kept) == [i for i in range(12) if i != 3]


def test_unposed_manifest_round_trip_and_checks(tmp_path):
    (tmp_path / "images").mkdir()
    names = []
    for i in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
        names.append(f"images/{i}.png")
    scale = ScaleSource("board", BOARD)
    write_scan_manifest(tmp_path, "cup", None, names, None, None, kind=ScanKind.UNPOSED, scale=scale)
    scan = read_scan_input(tmp_path)
    assert scan.kind == ScanKind.UNPOSED and scan.K is None and scan.T_cam_world is None
    assert scan.scale == scale and scan.box is None and len(scan.image_paths) == 3
    with pytest.raises(DataError, match="must be registered first"):
        read_scan(tmp_path)
    meta = json.loads((tmp_path / "scan.json").read_text())
    meta["frames"][1]["K"] = np.eye(3).tolist()
    (tmp_path / "scan.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="intrinsics are given for some frames only"):
        read_scan_input(tmp_path)
    with pytest.raises(DataError, match="camera poses are given"):
        ScanInput(ScanKind.UNPOSED, "x", scan.image_paths, scan.frame_ids, None, np.stack([np.eye(4)] * 3))
    with pytest.raises(DataError, match="scale source is for unposed"):
        ScanInput(
            ScanKind.POSED_NO_BOX,
            "x",
            scan.image_paths,
            scan.frame_ids,
            np.stack([np.eye(3)] * 3),
            np.stack([np.eye(4)] * 3),
            scale=scale,
        )


def test_frames_are_selected_by_motion():
    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (600, 900, 3), dtype=np.uint8), (0, 0), 2)
    shifts = [0, 0, 0, 0, 5, 10, 15, 40, 80, 80, 80, 120]  # a pause, a slow start, a sweep, a pause
    frames = [texture[50:530, 20 + x : 660 + x].copy() for x in shifts]
    kept = [i for i, _ in select_frames(iter(frames))]
    # a kept frame moved at least 4 % of the diagonal (32 px of 800) from the last kept one
    assert kept == [0, 7, 8, 11]


@pytest.fixture(scope="module")
def registration_scan(tmp_path_factory):
    return render_registration_scan(tmp_path_factory.mktemp("orbit"))


def test_unposed_scan_registers_with_the_board_scale(registration_scan):
    true, mesh_box = registration_scan
    scan = ScanInput(
        ScanKind.UNPOSED,
        true.name,
        true.image_paths,
        true.frame_ids,
        true.K,
        None,
        scale=ScaleSource("board", BOARD),
    )
    registration = register_scan(scan)
    report, found = registration.report, registration.sequence
    assert report["registered_frames"] >= 0.9 * len(true) and report["units"] == "metres"
    errors = camera_errors(found, true)
    assert errors["ate_share"] < 0.01 and errors["rotation_deg"] < 1.0
    assert errors["scale_error"] < 0.02 and report["scale_spread"] < 0.02
    assert found_box_iou(found, true) > 0.7
    assert found_box_iou(found, true, tight_box(report["object_size"]), mesh_box) > 0.7
    # the object frame: origin at the box's centre, z up (the floor's normal)
    assert np.allclose(found.box.min, -found.box.max)
    up_in_cameras = found.T_cam_obj[:, :3, 2]
    assert np.all(
        np.einsum(
            "ij,ij->i",
            up_in_cameras,
            true.T_cam_obj[[true.frame_ids.index(f) for f in found.frame_ids], :3, 2],
        )
        > 0.99
    )


def test_posed_scan_without_a_box_gets_one(registration_scan):
    true, mesh_box = registration_scan
    scan = ScanInput(
        ScanKind.POSED_NO_BOX, true.name, true.image_paths, true.frame_ids, true.K, true.T_cam_obj
    )
    registration = register_scan(scan)
    found = registration.sequence
    assert registration.report["scale_source"] == "metric" and registration.report["pose_residual"] < 0.01
    rows = [true.frame_ids.index(f) for f in found.frame_ids]
    # the given poses are kept: the cameras move rigidly with the new object frame
    centres = np.stack([camera_center(T) for T in found.T_cam_obj])
    truth = np.stack([camera_center(T) for T in true.T_cam_obj[rows]])
    assert np.allclose(
        np.linalg.norm(centres - centres[0], axis=1), np.linalg.norm(truth - truth[0], axis=1), atol=1e-9
    )
    assert found_box_iou(found, true) > 0.7


def test_frames_without_parallax_fail_with_a_clear_error(registration_scan, tmp_path):
    true, _ = registration_scan
    still = [tmp_path / f"{i}.png" for i in range(10)]  # one view, ten times
    for path in still:
        path.write_bytes(true.image_paths[0].read_bytes())
    scan = ScanInput(ScanKind.UNPOSED, "still", still, [str(i) for i in range(10)], true.K[:10], None)
    with pytest.raises(DataError, match="structure from motion registered"):
        register_scan(scan)


def test_2d_boxes_pick_one_object_among_several():
    rng = np.random.default_rng(5)
    floor = np.column_stack([rng.uniform(-0.6, 0.6, (4000, 2)), np.zeros(4000)])
    a_size, b_size = np.array([0.16, 0.1, 0.12]), np.array([0.1, 0.1, 0.06])
    a = box_surface(a_size, 10.0, (-0.12, 0.0), 2500, rng)
    b = box_surface(b_size, -25.0, (0.12, 0.05), 2500, rng)
    floor = floor[
        (np.abs(floor[:, :2] - [-0.12, 0.0]).max(1) > 0.11)
        & (np.abs(floor[:, :2] - [0.12, 0.05]).max(1) > 0.09)
    ]
    points = np.concatenate([floor, a, b])
    cameras = ring_cameras(np.array([0.0, 0.02, 0.03]), 0.5, 0.35)
    K = camera_matrix((640, 480), 60)
    boxes = []
    for T in cameras:  # a detector's boxes around object a
        cam = a @ T[:3, :3].T + T[:3, 3]
        uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        boxes.append([*uv.min(0), *uv.max(0)])
    boxes = np.array(boxes)
    boxes[::4] = np.nan  # frames without a box
    cue = points_in_boxes(points, np.stack([K] * len(cameras)), cameras, boxes)
    assert cue[len(floor) : len(floor) + len(a)].mean() > 0.95
    found = find_box(points, cameras, cue=cue)
    np.testing.assert_allclose(found.tight.max - found.tight.min, a_size, rtol=0.05)
    np.testing.assert_allclose(found.T_world_obj[:2, 3], [-0.12, 0.0], atol=0.005)


def test_xfeat_features_imported_into_colmap_reconstruct_the_orbit(registration_scan):
    true, _ = registration_scan
    config = SfMConfig(features="xfeat", exhaustive_below=0, sequential_overlap=3, retrieval_neighbors=2)
    sfm = reconstruct(true.image_paths, true.K, config)
    assert sfm.registered.mean() >= 0.9
    found = true.subset(np.flatnonzero(sfm.registered))
    found = replace(found, T_cam_obj=sfm.T_cam_world[sfm.registered])
    assert camera_errors(found, true)["ate_share"] < 0.01
    np.testing.assert_allclose(sfm.K[0], true.K[0], atol=1e-9)  # given intrinsics stay as given


def test_a_frame_seeing_one_line_of_board_corners_leaves_the_spread_finite(monkeypatch):
    """PnP on collinear corners returns NaN (OpenCV's IPPE says ok): such a frame gives no per-frame scale."""
    import onepose.registration.scale as scale

    K = camera_matrix((640, 480), 60)
    cameras = ring_cameras(np.array([0.075, -0.105, 0.0]), 0.3, 0.4, n=6)
    views = board_views(cameras, K)
    real = scale.detect_board

    def one_column_in_frame_0(image, spec, detector=None):
        ids, pixels = real(image, spec, detector)
        if image is views[0]:
            column = ids % (spec.squares_x - 1) == 0
            ids, pixels = ids[column], pixels[column]
        return ids, pixels

    monkeypatch.setattr(scale, "detect_board", one_column_in_frame_0)
    assert len(one_column_in_frame_0(views[0], BOARD)[0]) >= 6
    estimate = board_scale(lambda i: views[i], np.stack([K] * 6), cameras, list(range(6)), BOARD)
    assert np.isfinite(estimate.spread) and estimate.spread < 0.01
    assert estimate.metres_per_unit == pytest.approx(1.0, rel=0.005)


def write_mp4(paths, path, fps: float = 30.0) -> None:
    first = cv2.imread(str(paths[0]))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, first.shape[1::-1])
    for p in paths:
        writer.write(cv2.imread(str(p)))
    writer.release()


def test_cli_maps_a_plain_video_with_a_board_scale(registration_scan, tmp_path, capsys):
    from onepose.cli import main

    true, _ = registration_scan
    video = tmp_path / "orbit.mp4"
    write_mp4(true.image_paths, video)
    K = true.K[0]
    bundle = tmp_path / "object.safetensors"
    main(
        [
            "map", "--format", "video", "--video", str(video), "--intrinsics",
            f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--board", "5x7:0.03:0.022", "--out", str(bundle),
        ]
    )  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert bundle.is_file() and report["points"] > 200
    registration = report["registration"]
    assert (
        registration["units"] == "metres"
        and registration["registered_frames"] >= 0.9 * registration["frames"]
    )
    registered = read_scan(tmp_path / "object", "registered.json")
    assert len(registered) == registration["registered_frames"]
    size = np.array(registration["object_size"])
    assert np.all(
        np.abs(np.sort(size) - np.sort(true.box.max - true.box.min)) < 0.02
    )  # metres, from the board


def test_gravity_keeps_a_textured_wall_from_being_the_support():
    rng = np.random.default_rng(6)
    size, centre = np.array([0.15, 0.1, 0.1]), (0.0, 0.0)
    floor = np.column_stack([rng.uniform(-0.3, 0.3, (2000, 2)), np.zeros(2000)])
    floor = floor[np.abs(floor[:, :2]).max(1) > 0.09]
    wall = np.column_stack([np.full(6000, 0.33), rng.uniform(-0.3, 0.3, 6000), rng.uniform(0, 0.4, 6000)])
    obj = box_surface(size, 0.0, centre, 3000, rng)
    points = np.concatenate([floor, wall, obj]) + rng.normal(0, 0.0005, (len(floor) + 6000 + 3000, 3))
    cameras = ring_cameras(np.array([0.0, 0.0, 0.05]), 0.3, 0.3)
    gravity = cameras[:, :3, :3] @ np.array([0.0, 0.0, -1.0])  # down, in each camera
    s, R, t = 2.0, random_rotation(rng), rng.normal(size=3)
    points, cameras = similarity(points, cameras, s, R, t)
    up = world_up(cameras, gravity)
    np.testing.assert_allclose(up, R @ [0, 0, 1], atol=1e-9)
    assert abs(find_box(points, cameras).plane_normal @ (R @ [1, 0, 0])) > 0.9  # the wall, without gravity
    found = find_box(points, cameras, up=up)
    np.testing.assert_allclose(found.plane_normal, up, atol=0.01)
    np.testing.assert_allclose((found.tight.max - found.tight.min) / s, size, rtol=0.05)
