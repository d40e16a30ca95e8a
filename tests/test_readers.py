import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from onepose.core.geometry import project
from onepose.core.sequence import Box3D, DataError
from onepose.evaluation.metrics import load_model_points
from onepose.readers import (
    list_bop_objects,
    parse_slice,
    read_bop_scene,
    read_onepose_sequence,
)


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def pose(deg: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot_z(deg) @ np.diag([1.0, -1.0, -1.0]), t
    return T


def write_png(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((8, 8, 3), 127, np.uint8))


# ---------------------------------------------------------------- OnePose layout

ONEPOSE_IDS = [0, 2, 10]  # 10 sorts before 2 lexically: frames must be ordered by integer


def onepose_K(i: int) -> np.ndarray:
    return np.array([[500.0 + i, 0, 256], [0, 520.0 + i, 250], [0, 0, 1]])


def make_onepose(tmp_path: Path) -> Path:
    obj = tmp_path / "0408-box"
    seq = obj / "box-1"
    obj.mkdir()
    np.savetxt(
        obj / "box3d_corners.txt",
        Box3D(np.array([-0.05, -0.04, -0.03]), np.array([0.05, 0.04, 0.03])).corners(),
    )
    for i in ONEPOSE_IDS:
        write_png(seq / "color" / f"{i}.png")
        (seq / "intrin_ba").mkdir(exist_ok=True)
        (seq / "poses_ba").mkdir(exist_ok=True)
        np.savetxt(seq / "intrin_ba" / f"{i}.txt", onepose_K(i))
        np.savetxt(seq / "poses_ba" / f"{i}.txt", pose(10 * i, [0.01 * i, 0, 0.5]))
    return seq


def test_onepose_round_trip(tmp_path):
    seq_dir = make_onepose(tmp_path)
    seq = read_onepose_sequence(seq_dir)
    assert seq.frame_ids == ["0", "2", "10"]
    assert [p.name for p in seq.image_paths] == ["0.png", "2.png", "10.png"]
    for n, i in enumerate(ONEPOSE_IDS):
        np.testing.assert_allclose(seq.K[n], onepose_K(i))
        np.testing.assert_allclose(seq.T_cam_obj[n], pose(10 * i, [0.01 * i, 0, 0.5]), atol=1e-12)
    np.testing.assert_allclose(seq.box.min, [-0.05, -0.04, -0.03])
    np.testing.assert_allclose(seq.box.max, [0.05, 0.04, 0.03])
    assert seq.name == "box-1" and seq.boxes2d is None


def test_onepose_box_path_override(tmp_path):
    seq_dir = make_onepose(tmp_path)
    other = tmp_path / "other_box.txt"
    np.savetxt(other, Box3D(-np.ones(3), np.ones(3)).corners())
    (seq_dir.parent / "box3d_corners.txt").unlink()
    np.testing.assert_allclose(read_onepose_sequence(seq_dir, box_path=other).box.max, [1, 1, 1])


def _garble(path: Path) -> None:
    path.write_text("not numbers at all\n")


ONEPOSE_ERRORS = {
    "missing box": (lambda s: (s.parent / "box3d_corners.txt").unlink(), "box3d_corners.txt", "missing"),
    "unparsable box": (lambda s: _garble(s.parent / "box3d_corners.txt"), "box3d_corners.txt", "parse"),
    "unparsable pose": (lambda s: _garble(s / "poses_ba/2.txt"), "poses_ba/2.txt", "parse"),
    "wrong-size pose": (lambda s: np.savetxt(s / "poses_ba/2.txt", np.eye(3)), "poses_ba/2.txt", "4x4"),
    "NaN pose": (
        lambda s: np.savetxt(s / "poses_ba/2.txt", np.full((4, 4), np.nan)),
        "poses_ba/2.txt",
        "NaN",
    ),
    "non-rigid pose": (
        lambda s: np.savetxt(s / "poses_ba/2.txt", np.diag([2.0, 1, 1, 1])),
        "poses_ba/2.txt",
        "non-rigid",
    ),
    "zero focal": (
        lambda s: np.savetxt(s / "intrin_ba/10.txt", np.diag([0.0, 500, 1])),
        "intrin_ba/10.txt",
        "focal",
    ),
    "missing pose": (lambda s: (s / "poses_ba/10.txt").unlink(), "poses_ba/10.txt", "mismatch"),
    "missing image": (lambda s: (s / "color/0.png").unlink(), "color/0.png", "mismatch"),
    "missing folder": (lambda s: shutil.rmtree(s / "intrin_ba"), "intrin_ba", "directory is missing"),
}


@pytest.mark.parametrize("case", ONEPOSE_ERRORS)
def test_onepose_errors_name_the_file(tmp_path, case):
    seq_dir = make_onepose(tmp_path)
    corrupt, file, problem = ONEPOSE_ERRORS[case]
    corrupt(seq_dir)
    with pytest.raises(DataError, match=problem) as error:
        read_onepose_sequence(seq_dir)
    assert file in str(error.value)


def test_onepose_extra_files_are_ignored(tmp_path):
    seq_dir = make_onepose(tmp_path)
    (seq_dir / "color" / ".DS_Store").write_text("x")
    (seq_dir / "poses_ba" / "notes.txt").write_text("x")
    assert len(read_onepose_sequence(seq_dir)) == 3


# ---------------------------------------------------------------- BOP layout

BOP_IMAGE_IDS = [0, 5, 7, 12, 20]  # non-contiguous, so positions and ids differ
BOP_K = [500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0]  # row-major: cx at index 2, cy at 5
BOP_R = rot_z(30) @ np.array(
    [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]
)  # not symmetric: a transposed read is caught
MODELS_INFO = {
    "1": {
        "diameter": 120.0,
        "min_x": -50.0,
        "min_y": -40.0,
        "min_z": -30.0,
        "size_x": 100.0,
        "size_y": 80.0,
        "size_z": 60.0,
        "symmetries_discrete": [np.eye(4).ravel().tolist()],
    },
    "2": {
        "diameter": 90.0,
        "min_x": -20.0,
        "min_y": -20.0,
        "min_z": -20.0,
        "size_x": 40.0,
        "size_y": 40.0,
        "size_z": 40.0,
    },
    "3": {
        "diameter": 90.0,
        "min_x": -20.0,
        "min_y": -20.0,
        "min_z": -20.0,
        "size_x": 40.0,
        "size_y": 40.0,
        "size_z": 40.0,
    },
}
TINY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 3\n"
    "property float x\nproperty float y\nproperty float z\nend_header\n"
    "0 0 0\n1 0 0\n0 1 0\n"
)


def annotation(obj_id: int, image_id: int) -> dict:
    return {
        "obj_id": obj_id,
        "cam_R_m2c": BOP_R.ravel().tolist(),
        "cam_t_m2c": [10.0 * image_id, -20.0, 800.0],
    }


def gt_info(image_id: int, visib: float) -> dict:
    box = [100 + image_id, 50, 40, 30] if visib > 0 else [-1, -1, -1, -1]
    return {
        "bbox_obj": box,
        "bbox_visib": [110 + image_id, 55, 20, 10] if visib > 0 else box,
        "visib_fract": visib,
    }


def make_bop(tmp_path: Path) -> Path:
    """Object 1 everywhere except image 7; object 2 in images 5 and 12, fully occluded in 12."""
    root = tmp_path / "toy"
    (root / "models").mkdir(parents=True)
    (root / "models" / "models_info.json").write_text(json.dumps(MODELS_INFO))
    for obj in MODELS_INFO:
        (root / "models" / f"obj_{int(obj):06d}.ply").write_text(TINY_PLY)
    scene = root / "test" / "000003"
    cameras, gt, info = {}, {}, {}
    for i in BOP_IMAGE_IDS:
        write_png(scene / "rgb" / f"{i:06d}.png")
        cameras[str(i)] = {"cam_K": BOP_K, "depth_scale": 1.0}
        gt[str(i)], info[str(i)] = [], []
        if i != 7:
            gt[str(i)].append(annotation(1, i))
            info[str(i)].append(gt_info(i, 0.8))
        if i in (5, 12):
            gt[str(i)].append(annotation(2, i))
            info[str(i)].append(gt_info(i, 0.5 if i == 5 else 0.0))
    for name, data in (("scene_camera", cameras), ("scene_gt", gt), ("scene_gt_info", info)):
        (scene / f"{name}.json").write_text(json.dumps(data))
    return root


def edit_json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_bop_round_trip(tmp_path):
    root = make_bop(tmp_path)
    seq = read_bop_scene(root, 3, 1)
    assert seq.frame_ids == ["0", "5", "12", "20"]
    assert [p.name for p in seq.image_paths] == ["000000.png", "000005.png", "000012.png", "000020.png"]
    np.testing.assert_allclose(seq.K[0], [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_allclose(seq.T_cam_obj[:, :3, :3], np.broadcast_to(BOP_R, (4, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(seq.T_cam_obj[2, :3, 3], [0.12, -0.02, 0.8])  # mm -> m
    np.testing.assert_allclose(seq.box.min, [-0.05, -0.04, -0.03])
    np.testing.assert_allclose(seq.box.max, [0.05, 0.04, 0.03])
    np.testing.assert_allclose(seq.boxes2d[1], [105, 50, 145, 80])  # x, y, w, h -> x0, y0, x1, y1
    np.testing.assert_allclose(seq.extra["bbox_visib"][1], [115, 55, 135, 65])
    np.testing.assert_allclose(seq.extra["visib_fract"], [0.8] * 4)
    assert seq.mesh_path == root / "models" / "obj_000001.ply" and seq.mesh_scale == 0.001
    assert seq.diameter == pytest.approx(0.12) and seq.symmetric
    assert not read_bop_scene(root, 3, 2).symmetric


def test_bop_frames_are_positions_then_filtered(tmp_path):
    root = make_bop(tmp_path)
    # positions 1..3 are images 5, 7, 12; object 1 is not annotated in 7
    assert read_bop_scene(root, 3, 1, slice(1, 4)).frame_ids == ["5", "12"]
    # positions 0, 2, 4 are images 0, 7, 20
    assert read_bop_scene(root, 3, 1, slice(0, 5, 2)).frame_ids == ["0", "20"]
    assert read_bop_scene(root, 3, 1, slice(3, None)).frame_ids == ["12", "20"]


def test_bop_drops_invisible_instances(tmp_path):
    root = make_bop(tmp_path)
    seq = read_bop_scene(root, 3, 2)  # image 12 has visib_fract 0 and bbox -1
    assert seq.frame_ids == ["5"]
    np.testing.assert_allclose(seq.T_cam_obj[0, :3, 3], [0.05, -0.02, 0.8])


def test_bop_near_orthonormal_rotation_is_made_rigid(tmp_path):
    root = make_bop(tmp_path)
    noisy = (BOP_R * 1.004).ravel().tolist()  # like LM-O's can: det about 1.012
    edit_json(root / "test/000003/scene_gt.json", lambda gt: gt["0"][0].update(cam_R_m2c=noisy))
    R = read_bop_scene(root, 3, 1).T_cam_obj[0, :3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, BOP_R, atol=1e-9)


def test_list_bop_objects(tmp_path):
    assert list_bop_objects(make_bop(tmp_path), 3) == [1, 2]


def _scale_R(gt):
    gt["5"][0]["cam_R_m2c"] = (BOP_R * 1.5).ravel().tolist()


BOP_ERRORS = {
    "unknown object": (None, 99, "models_info.json", "unknown object id 99"),
    "object not in scene": (None, 3, "scene_gt.json", "not annotated"),
    "missing image": (lambda r: (r / "test/000003/rgb/000012.png").unlink(), 1, "rgb/000012.png", "missing"),
    "missing model": (lambda r: (r / "models/obj_000001.ply").unlink(), 1, "obj_000001.ply", "missing"),
    "missing scene_gt": (lambda r: (r / "test/000003/scene_gt.json").unlink(), 1, "scene_gt.json", "missing"),
    "unparsable scene_camera": (
        lambda r: (r / "test/000003/scene_camera.json").write_text("{oops"),
        1,
        "scene_camera.json",
        "JSON",
    ),
    "zero focal": (
        lambda r: edit_json(
            r / "test/000003/scene_camera.json", lambda c: c["5"].update(cam_K=[0.0] + BOP_K[1:])
        ),
        1,
        "scene_camera.json image 5",
        "focal",
    ),
    "NaN pose": (
        lambda r: edit_json(
            r / "test/000003/scene_gt.json", lambda g: g["20"][0].update(cam_t_m2c=[float("nan")] * 3)
        ),
        1,
        "scene_gt.json image 20",
        "NaN",
    ),
    "non-rigid pose": (
        lambda r: edit_json(r / "test/000003/scene_gt.json", _scale_R),
        1,
        "scene_gt.json image 5",
        "non-rigid",
    ),
    "gt_info not parallel": (
        lambda r: edit_json(r / "test/000003/scene_gt_info.json", lambda i: i["5"].pop()),
        1,
        "scene_gt_info.json",
        "entries",
    ),
    "image without gt": (
        lambda r: edit_json(r / "test/000003/scene_gt.json", lambda g: g.pop("20")),
        1,
        "scene_gt.json",
        "mismatch",
    ),
}


@pytest.mark.parametrize("case", BOP_ERRORS)
def test_bop_errors_name_the_file(tmp_path, case):
    root = make_bop(tmp_path)
    corrupt, obj, file, problem = BOP_ERRORS[case]
    if corrupt is not None:
        corrupt(root)
    with pytest.raises(DataError, match=problem) as error:
        read_bop_scene(root, 3, obj)
    assert file in str(error.value)


def test_images_are_checked_but_not_decoded(tmp_path):
    root = make_bop(tmp_path)
    (root / "test/000003/rgb/000000.png").write_bytes(b"not a png")
    seq = read_bop_scene(root, 3, 1)
    with pytest.raises(DataError, match="000000.png"):
        seq.load_image(0)


# ---------------------------------------------------------------- parse_slice


@pytest.mark.parametrize(
    "text, expected",
    [
        ("0:200:4", slice(0, 200, 4)),
        ("::5", slice(None, None, 5)),
        ("10:", slice(10, None)),
        (" -5: ", slice(-5, None)),
    ],
)
def test_parse_slice(text, expected):
    assert parse_slice(text) == expected


@pytest.mark.parametrize("text", ["5", "a:b", "1:2:0", "1:2:3:4", "1.5:3"])
def test_parse_slice_rejects_malformed(text):
    with pytest.raises(ValueError, match="malformed slice"):
        parse_slice(text)


# ---------------------------------------------------------------- real LM-O


@pytest.mark.shared_data
def test_lmo_scene_2(lmo_root):
    seq = read_bop_scene(lmo_root, 2, 5, slice(0, 200, 4))  # can: annotated and visible in all 50
    assert len(seq) == 50 and seq.frame_ids[:3] == ["3", "36", "47"]
    assert seq.diameter == pytest.approx(0.201404) and not seq.symmetric
    assert np.all(seq.box.max - seq.box.min > 0.09) and np.all(seq.box.max - seq.box.min < 0.2)
    points = load_model_points(seq.mesh_path, seq.mesh_scale, max_points=3000)
    for K, T, (x0, y0, x1, y1) in zip(seq.K, seq.T_cam_obj, seq.boxes2d, strict=True):
        ((u, v),) = project(K, T, np.zeros((1, 3)))[0]  # the model origin is its centre
        assert x0 <= u <= x1 and y0 <= v <= y1
        # bbox_obj is the box of the whole projected model: checks row-major R and mm -> m
        uv, _ = project(K, T, points)
        np.testing.assert_allclose([*uv.min(0), *uv.max(0)], [x0, y0, x1, y1], atol=4)
    assert seq.image_paths[0].is_file()

    assert len(read_bop_scene(lmo_root, 2, 11, slice(0, 200, 4))) == 39  # glue: 11 of the 50 not annotated
    eggbox = read_bop_scene(lmo_root, 2, 10)  # 193 annotated, 3 with visib_fract 0
    assert len(eggbox) == 190 and eggbox.symmetric
    assert list_bop_objects(lmo_root, 2) == [1, 5, 6, 8, 9, 10, 11, 12]
