"""The project's own scan layout: what the mapping API accepts and the renderer writes.

    SCAN_DIR/
      scan.json         {"format": "onepose-scan", "version": 1, "name": str,
                         "kind": "posed" | "posed_no_box" | "unposed",     # absent: posed
                         "box": {"min": [x, y, z], "max": [x, y, z]},      # object frame, metres; null
                                                                           # unless posed
                         "scale": {"source": "none" | "board" | "dimension",  # unposed scans only
                                   "board": {"squares_x", "squares_y", "square_length_m",
                                             "marker_length_m", "dictionary"},
                                   "dimension": {"axis": "length" | "width" | "height", "m": float}},
                         "mesh": "relative/path.obj" | null, "mesh_scale": float,
                         "diameter": float | null, "symmetric": bool,
                         "frames": [{"id": str, "image": "images/000000.png",
                                     "K": 3x3, "T_cam_obj": 4x4,              # object-to-camera, metres
                                     # posed_no_box: T_cam_obj is world-to-camera; unposed: null, and K
                                     # null on every frame when the intrinsics are to be estimated
                                     "box2d": [x0, y0, x1, y1] | null}]}
      images/*.png|jpg  the frames, any size, RGB

Poses follow OpenCV: x right, y down, z forward; K uses pixel centres at integer coordinates.
Registration (onepose.registration) turns the other kinds into a posed manifest, registered.json, beside.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from onepose.core.scan import BoardSpec, ScaleSource, ScanInput, ScanKind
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
REGISTERED = "registered.json"  # the posed scan that registration made of a scan of another kind


def _read_manifest(manifest: Path) -> dict:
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
    if not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DataError(f"{manifest}: 'frames' must be a non-empty list")
    return meta


def scan_kind(scan_dir: Path | str) -> ScanKind:
    manifest = Path(scan_dir) / MANIFEST
    kind = _read_manifest(manifest).get("kind", ScanKind.POSED.value)
    try:
        return ScanKind(kind)
    except ValueError:
        raise DataError(f"{manifest}: unknown scan kind {kind!r}") from None


def read_scan(scan_dir: Path | str, manifest_name: str = MANIFEST) -> PosedSequence:
    scan_dir = Path(scan_dir)
    manifest = scan_dir / manifest_name
    meta = _read_manifest(manifest)
    if meta.get("kind", ScanKind.POSED.value) != ScanKind.POSED.value:
        raise DataError(f"{manifest}: a {meta['kind']} scan must be registered first (onepose.registration)")
    try:
        frames = meta["frames"]
        box = Box3D(np.asarray(meta["box"]["min"], float), np.asarray(meta["box"]["max"], float))
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{manifest}: missing or malformed field {e}") from e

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
        _check_image(scan_dir, image, where, frame["image"])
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


def _check_image(scan_dir: Path, image: Path, where: str, name: str) -> None:
    if not image.resolve().is_relative_to(scan_dir.resolve()):
        raise DataError(f"{where}: image path {name!r} escapes the scan directory")
    if not image.is_file():
        raise DataError(f"{image}: image file is missing")


def read_scan_input(scan_dir: Path | str) -> ScanInput:
    """A scan of any kind, as registration takes it (posed scans included, unchanged)."""
    scan_dir = Path(scan_dir)
    manifest = scan_dir / MANIFEST
    meta = _read_manifest(manifest)
    kind = scan_kind(scan_dir)
    paths, Ks, poses, ids, boxes, gravity = [], [], [], [], [], []
    for n, frame in enumerate(meta["frames"]):
        where = f"{manifest} frame {n}"
        try:
            image = scan_dir / frame["image"]
            K = None if frame.get("K") is None else check_intrinsics(np.asarray(frame["K"], float), where)
            T = (
                None
                if frame.get("T_cam_obj") is None
                else check_pose(np.asarray(frame["T_cam_obj"], float), where)
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, DataError):
                raise
            raise DataError(f"{where}: missing or malformed field {e}") from e
        _check_image(scan_dir, image, where, frame["image"])
        paths.append(image)
        Ks.append(K)
        poses.append(T)
        ids.append(str(frame.get("id", n)))
        box2d = frame.get("box2d")
        boxes.append(np.full(4, np.nan) if box2d is None else np.asarray(box2d, float))
        g = frame.get("gravity")
        gravity.append(np.full(3, np.nan) if g is None else np.asarray(g, float).reshape(3))
    if any(K is None for K in Ks) and not all(K is None for K in Ks):
        raise DataError(f"{manifest}: intrinsics are given for some frames only; give them for all or none")
    if any(T is None for T in poses) and not all(T is None for T in poses):
        raise DataError(f"{manifest}: camera poses are given for some frames only")
    try:
        box = (
            None
            if meta.get("box") is None
            else Box3D(np.asarray(meta["box"]["min"], float), np.asarray(meta["box"]["max"], float))
        )
        scale = _read_scale(meta.get("scale"))
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, DataError):
            raise
        raise DataError(f"{manifest}: missing or malformed field {e}") from e
    return ScanInput(
        kind=kind,
        name=str(meta.get("name", scan_dir.name)),
        image_paths=paths,
        frame_ids=ids,
        K=None if Ks[0] is None else np.stack(Ks),
        T_cam_world=None if poses[0] is None else np.stack(poses),
        box=box,
        scale=scale,
        boxes2d=None if all(np.isnan(b).all() for b in boxes) else np.stack(boxes),
        gravity=None if all(np.isnan(g).all() for g in gravity) else np.stack(gravity),
    )


def _read_scale(scale: dict | None) -> ScaleSource:
    if scale is None:
        return ScaleSource()
    board = scale.get("board")
    dimension = scale.get("dimension") or {}
    return ScaleSource(
        kind=scale["source"],
        board=None if board is None else BoardSpec(**board),
        dimension_axis=dimension.get("axis", ""),
        dimension_m=float(dimension.get("m", 0.0)),
    )


def scale_to_json(scale: ScaleSource) -> dict | None:
    if scale.kind == "none":
        return None
    return {
        "source": scale.kind,
        "board": None if scale.board is None else asdict(scale.board),
        "dimension": {"axis": scale.dimension_axis, "m": scale.dimension_m}
        if scale.kind == "dimension"
        else None,
    }


def scan_manifest(
    name: str,
    box: Box3D | None,
    image_names: list[str],
    K: np.ndarray | None,
    T_cam_obj: np.ndarray | None,
    boxes2d: np.ndarray | None = None,
    mesh: str | None = None,
    mesh_scale: float = 1.0,
    diameter: float | None = None,
    symmetric: bool = False,
    kind: ScanKind = ScanKind.POSED,
    scale: ScaleSource | None = None,
    frame_ids: list[str] | None = None,
    gravity: np.ndarray | None = None,
) -> dict:
    """The scan.json content for images stored under the scan directory (names relative to it)."""
    frames = []
    for i, image in enumerate(image_names):
        box2d = None if boxes2d is None or np.isnan(boxes2d[i]).any() else boxes2d[i].tolist()
        frames.append(
            {
                "id": Path(image).stem if frame_ids is None else frame_ids[i],
                "image": image,
                "K": None if K is None else K[i].tolist(),
                "T_cam_obj": None if T_cam_obj is None else T_cam_obj[i].tolist(),
                "box2d": box2d,
            }
        )
        if gravity is not None and not np.isnan(gravity[i]).any():
            frames[-1]["gravity"] = gravity[i].tolist()
    return {
        "format": SCAN_FORMAT,
        "version": SCAN_VERSION,
        "name": name,
        "kind": kind.value,
        "scale": None if scale is None else scale_to_json(scale),
        "box": None if box is None else {"min": box.min.tolist(), "max": box.max.tolist()},
        "mesh": mesh,
        "mesh_scale": mesh_scale,
        "diameter": diameter,
        "symmetric": symmetric,
        "frames": frames,
    }


def write_scan_manifest(scan_dir: Path, *args, manifest_name: str = MANIFEST, **kwargs) -> Path:
    """Write scan.json (atomically) for images already stored under scan_dir; arguments as scan_manifest."""
    path = Path(scan_dir) / manifest_name
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(scan_manifest(*args, **kwargs), indent=1))
    tmp.replace(path)
    return path
