"""BOP benchmark scenes (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

    ROOT/
      models/models_info.json        per object id: diameter, min_x/y/z, size_x/y/z (mm), symmetries_*
      models/obj_XXXXXX.ply          model, millimetres
      SPLIT/SCENE/                   SCENE = scene id as 6 digits
        rgb/XXXXXX.png               XXXXXX = image id as 6 digits
        scene_camera.json            per image id: cam_K (row-major 3x3)
        scene_gt.json                per image id: [{obj_id, cam_R_m2c (row-major), cam_t_m2c (mm)}]
        scene_gt_info.json           per image id, parallel to scene_gt: bbox_obj, bbox_visib (x, y, w, h),
                                     visib_fract

A static scene seen by a moving camera gives each object a posed sequence: model-to-camera is
exactly the object-to-camera pose that PosedSequence stores.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from onepose.core.sequence import (
    Box3D,
    DataError,
    PosedSequence,
    check_intrinsics,
    check_pose,
)

MM = 0.001
IMAGE_SUFFIXES = (".png", ".jpg")


def read_bop_scene(
    root: Path | str, scene_id: int, object_id: int, frames: slice | None = None, split: str = "test"
) -> PosedSequence:
    """Posed sequence of one object in one scene, in metres.

    `frames` selects POSITIONS in the scene's images sorted by image id (the keys of
    scene_camera.json), not image ids, so that slice(0, 200, 4) means "every 4th image" whatever
    the ids are. Of the selected images only those where the object is annotated AND visible
    (visib_fract > 0) are kept: fully occluded or out-of-view instances have no usable 2D box
    (BOP writes bbox_obj = -1 for them) and no image evidence to localise from.
    """
    root = Path(root)
    scene_dir = root / split / f"{scene_id:06d}"
    info_path = root / "models" / "models_info.json"
    models_info = read_json(info_path)
    if str(object_id) not in models_info:
        raise DataError(f"{info_path}: unknown object id {object_id} (known: {', '.join(models_info)})")
    model = models_info[str(object_id)]
    try:
        lo = np.array([model["min_x"], model["min_y"], model["min_z"]], float) * MM
        size = np.array([model["size_x"], model["size_y"], model["size_z"]], float) * MM
        diameter = float(model["diameter"]) * MM
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{info_path}: object {object_id} has a missing or malformed field {e}") from e
    mesh_path = root / "models" / f"obj_{object_id:06d}.ply"
    if not mesh_path.is_file():
        raise DataError(f"{mesh_path}: model file is missing")

    cam_path, gt_path, gt_info_path = (scene_dir / f"scene_{f}.json" for f in ("camera", "gt", "gt_info"))
    cameras, gt, gt_info = read_json(cam_path), read_json(gt_path), read_json(gt_info_path)
    image_ids = sorted(_int_key(k, cam_path) for k in cameras)
    if frames is not None:
        image_ids = image_ids[frames]

    paths, Ks, poses, ids, bbox_obj, bbox_visib, visib = [], [], [], [], [], [], []
    for image_id in image_ids:
        key = str(image_id)
        if key not in gt or key not in gt_info:
            missing = gt_path if key not in gt else gt_info_path
            raise DataError(
                f"{missing}: frame-count mismatch, image {image_id} of {cam_path.name} has no entry"
            )
        annotations, infos = gt[key], gt_info[key]
        if len(annotations) != len(infos):
            raise DataError(
                f"{gt_info_path}: image {image_id} has {len(infos)} entries "
                f"but {gt_path.name} has {len(annotations)}"
            )
        matches = [
            n for n, a in enumerate(annotations) if _field(a, "obj_id", gt_path, image_id) == object_id
        ]
        if len(matches) > 1:
            raise DataError(
                f"{gt_path}: object {object_id} appears {len(matches)} times in image {image_id} "
                "(multi-instance unsupported)"
            )
        if not matches:
            continue
        annotation, info = annotations[matches[0]], infos[matches[0]]
        where = f"{gt_info_path} image {image_id}"
        fract = _field(info, "visib_fract", gt_info_path, image_id)
        if not isinstance(fract, (int, float)):
            raise DataError(f"{where}: visib_fract {fract!r} is not a number")
        if not fract > 0:
            continue
        paths.append(image_path(scene_dir, image_id))
        Ks.append(read_K(cameras[key], f"{cam_path} image {image_id}"))
        poses.append(read_pose(annotation, f"{gt_path} image {image_id}"))
        ids.append(key)
        bbox_obj.append(xywh_to_xyxy(_field(info, "bbox_obj", gt_info_path, image_id), where))
        bbox_visib.append(xywh_to_xyxy(_field(info, "bbox_visib", gt_info_path, image_id), where))
        visib.append(fract)
    if not ids:
        annotated = list_bop_objects(root, scene_id, split)
        raise DataError(
            f"{gt_path}: object {object_id} is not annotated (visible) in any selected image "
            f"({len(image_ids)} selected; objects in the scene: {annotated})"
        )
    return PosedSequence(
        name=f"{root.name}-{split}-{scene_id:06d}-obj_{object_id:06d}",
        image_paths=paths,
        K=np.stack(Ks),
        T_cam_obj=np.stack(poses),
        box=Box3D(lo, lo + size),
        frame_ids=ids,
        boxes2d=np.stack(bbox_obj),
        mesh_path=mesh_path,
        mesh_scale=MM,
        diameter=diameter,
        symmetric=bool(model.get("symmetries_discrete") or model.get("symmetries_continuous")),
        extra={"bbox_visib": np.stack(bbox_visib), "visib_fract": np.array(visib)},
    )


def list_bop_objects(root: Path | str, scene_id: int, split: str = "test") -> list[int]:
    """Object ids annotated in at least one image of the scene."""
    gt_path = Path(root) / split / f"{scene_id:06d}" / "scene_gt.json"
    gt = read_json(gt_path)
    return sorted(
        {int(_field(a, "obj_id", gt_path, k)) for k, annotations in gt.items() for a in annotations}
    )


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"{path}: file is missing")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object keyed by id, got {type(data).__name__}")
    return data


def image_path(scene_dir: Path, image_id: int) -> Path:
    for suffix in IMAGE_SUFFIXES:
        path = scene_dir / "rgb" / f"{image_id:06d}{suffix}"
        if path.is_file():
            return path
    raise DataError(f"{scene_dir / 'rgb' / f'{image_id:06d}.png'}: image file is missing")


def read_K(camera: dict, where: str) -> np.ndarray:
    try:
        K = np.asarray(camera["cam_K"], float).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{where}: missing or malformed cam_K ({e})") from e
    return check_intrinsics(K, where)


def read_pose(annotation: dict, where: str) -> np.ndarray:
    try:
        R = np.asarray(annotation["cam_R_m2c"], float).reshape(3, 3)
        t = np.asarray(annotation["cam_t_m2c"], float).reshape(3) * MM
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{where}: missing or malformed cam_R_m2c / cam_t_m2c ({e})") from e
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return check_pose(
        T, where
    )  # LM-O's rotations are off-orthonormal by up to 1e-2; check_pose re-orthonormalises


def xywh_to_xyxy(box, where: str) -> np.ndarray:
    """BOP x, y, w, h (integer pixels) to x0, y0, x1, y1 with x1 = x + w."""
    try:
        x, y, w, h = np.asarray(box, float).reshape(4)
    except (TypeError, ValueError) as e:
        raise DataError(f"{where}: malformed 2D box {box!r}") from e
    return np.array([x, y, x + w, y + h])


def _field(entry, name: str, path: Path, image_id):
    if not isinstance(entry, dict) or name not in entry:
        raise DataError(f"{path}: image {image_id} has an entry without {name!r}")
    return entry[name]


def _int_key(key: str, path: Path) -> int:
    try:
        return int(key)
    except ValueError as e:
        raise DataError(f"{path}: key {key!r} is not an integer id") from e
