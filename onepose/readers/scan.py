"""The project's own scan layout: what the mapping API accepts and the renderer writes.

    SCAN_DIR/
      scan.json         {"format": "onepose-scan", "version": 1, "name": str,
                         "box": {"min": [x, y, z], "max": [x, y, z]},      # object frame, metres
                         "mesh": "relative/path.obj" | null, "mesh_scale": float,
                         "diameter": float | null, "symmetric": bool,
                         "frames": [{"id": str, "image": "images/000000.png",
                                     "K": 3x3, "T_cam_obj": 4x4,              # object-to-camera, metres
                                     "box2d": [x0, y0, x1, y1] | null}]}
      images/*.png|jpg  the frames, any size, RGB

Poses follow OpenCV: x right, y down, z forward; K uses pixel centres at integer coordinates.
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

SCAN_FORMAT = "onepose-scan"
SCAN_VERSION = 1
MANIFEST = "scan.json"


def read_scan(scan_dir: Path | str) -> PosedSequence:
    scan_dir = Path(scan_dir)
    manifest = scan_dir / MANIFEST
    if not manifest.is_file():
        raise DataError(f"{manifest}: scan manifest is missing")
    try:
        meta = json.loads(manifest.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{manifest}: not valid JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != SCAN_FORMAT:
        raise DataError(f"{manifest}: not an {SCAN_FORMAT} manifest")
    if meta.get("version") != SCAN_VERSION:
        raise DataError(
            f"{manifest}: unsupported scan version {meta.get('version')!r}, expected {SCAN_VERSION}"
        )
    try:
        frames = meta["frames"]
        box = Box3D(np.asarray(meta["box"]["min"], float), np.asarray(meta["box"]["max"], float))
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{manifest}: missing or malformed field {e}") from e
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{manifest}: 'frames' must be a non-empty list")

    paths, Ks, poses, ids, boxes = [], [], [], [], []
    for n, frame in enumerate(frames):
        where = f"{manifest} frame {n}"
        try:
            image = scan_dir / frame["image"]
            K = check_intrinsics(np.asarray(frame["K"], float), where)
            T = check_pose(np.asarray(frame["T_cam_obj"], float), where)
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, DataError):
                raise
            raise DataError(f"{where}: missing or malformed field {e}") from e
        if not image.resolve().is_relative_to(scan_dir.resolve()):
            raise DataError(f"{where}: image path {frame['image']!r} escapes the scan directory")
        if not image.is_file():
            raise DataError(f"{image}: image file is missing")
        box2d = frame.get("box2d")
        paths.append(image)
        Ks.append(K)
        poses.append(T)
        ids.append(str(frame.get("id", n)))
        boxes.append(np.full(4, np.nan) if box2d is None else np.asarray(box2d, float))
    mesh = meta.get("mesh")
    return PosedSequence(
        name=str(meta.get("name", scan_dir.name)),
        image_paths=paths,
        K=np.stack(Ks),
        T_cam_obj=np.stack(poses),
        box=box,
        frame_ids=ids,
        boxes2d=None if all(np.isnan(b).all() for b in boxes) else np.stack(boxes),
        mesh_path=None if mesh is None else scan_dir / mesh,
        mesh_scale=float(meta.get("mesh_scale", 1.0)),
        diameter=meta.get("diameter"),
        symmetric=bool(meta.get("symmetric", False)),
    )


def scan_manifest(
    name: str,
    box: Box3D,
    image_names: list[str],
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    boxes2d: np.ndarray | None = None,
    mesh: str | None = None,
    mesh_scale: float = 1.0,
    diameter: float | None = None,
    symmetric: bool = False,
) -> dict:
    """The scan.json content for images stored under the scan directory (names relative to it)."""
    frames = []
    for i, image in enumerate(image_names):
        box2d = None if boxes2d is None or np.isnan(boxes2d[i]).any() else boxes2d[i].tolist()
        frames.append(
            {
                "id": Path(image).stem,
                "image": image,
                "K": K[i].tolist(),
                "T_cam_obj": T_cam_obj[i].tolist(),
                "box2d": box2d,
            }
        )
    return {
        "format": SCAN_FORMAT,
        "version": SCAN_VERSION,
        "name": name,
        "box": {"min": box.min.tolist(), "max": box.max.tolist()},
        "mesh": mesh,
        "mesh_scale": mesh_scale,
        "diameter": diameter,
        "symmetric": symmetric,
        "frames": frames,
    }


def write_scan_manifest(scan_dir: Path, *args, **kwargs) -> Path:
    """Write scan.json (atomically) for images already stored under scan_dir; arguments as scan_manifest."""
    path = Path(scan_dir) / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(scan_manifest(*args, **kwargs), indent=1))
    tmp.replace(path)
    return path
