"""The OnePose dataset layout (one object folder, one or more sequences).

    OBJECT_DIR/
      box3d_corners.txt      8x3 box corners, object frame, metres
      SEQ_DIR/
        color/<i>.png        512x512 crops around the projected box
        intrin_ba/<i>.txt    3x3 K of the crop
        poses_ba/<i>.txt     4x4 object-to-camera, metres

Frames are matched across the three folders by the integer index <i>.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from onepose.core.sequence import (
    Box3D,
    DataError,
    PosedSequence,
    check_intrinsics,
    check_pose,
)

FRAME_FOLDERS = {"color": ".png", "intrin_ba": ".txt", "poses_ba": ".txt"}


def read_onepose_sequence(seq_dir: Path | str, box_path: Path | str | None = None) -> PosedSequence:
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise DataError(f"{seq_dir}: sequence directory is missing")
    box_path = seq_dir.parent / "box3d_corners.txt" if box_path is None else Path(box_path)
    box = Box3D.from_corners(read_matrix(box_path, (8, 3), "3D box corners"))
    if not np.all(np.isfinite(box.min) & np.isfinite(box.max) & (box.max > box.min)):
        raise DataError(f"{box_path}: 3D box corners contain NaN or span a degenerate box")

    indexed = {folder: index_files(seq_dir / folder, suffix) for folder, suffix in FRAME_FOLDERS.items()}
    all_ids = set().union(*indexed.values())
    missing = [
        f"{folder}/{i}{FRAME_FOLDERS[folder]}"
        for folder, files in indexed.items()
        for i in sorted(all_ids - files.keys())
    ]
    if missing:
        counts = ", ".join(f"{len(files)} in {folder}/" for folder, files in indexed.items())
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise DataError(f"{seq_dir}: frame-count mismatch ({counts}); missing {shown}")
    ids = sorted(all_ids)
    if not ids:
        raise DataError(f"{seq_dir}: no frames in color/")

    Ks, poses = [], []
    for i in ids:
        K_path, pose_path = indexed["intrin_ba"][i], indexed["poses_ba"][i]
        Ks.append(check_intrinsics(read_matrix(K_path, (3, 3), "intrinsics"), str(K_path)))
        poses.append(check_pose(read_matrix(pose_path, (4, 4), "pose"), str(pose_path)))
    return PosedSequence(
        name=seq_dir.name,
        image_paths=[indexed["color"][i] for i in ids],
        K=np.stack(Ks),
        T_cam_obj=np.stack(poses),
        box=box,
        frame_ids=[str(i) for i in ids],
    )


def index_files(folder: Path, suffix: str) -> dict[int, Path]:
    """Files named <integer><suffix> in folder, by integer; other files are ignored."""
    if not folder.is_dir():
        raise DataError(f"{folder}: directory is missing")
    files: dict[int, Path] = {}
    for path in folder.iterdir():
        if path.suffix.lower() != suffix or not path.stem.isdigit():
            continue
        i = int(path.stem)
        if i in files:
            raise DataError(f"{path}: duplicate frame index {i} (also {files[i].name})")
        files[i] = path
    return files


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: {what} file is missing")
    try:
        matrix = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise DataError(f"{path}: cannot parse {what} as numbers ({e})") from e
    if matrix.size != shape[0] * shape[1]:
        raise DataError(f"{path}: {what} must have {shape[0]}x{shape[1]} values, got shape {matrix.shape}")
    return matrix.reshape(shape)
