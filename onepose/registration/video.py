"""Scan frames from a plain video (or a folder of images): frames kept by the camera's motion since the last
kept one, so that a slow start or a pause does not fill the scan with copies and a fast sweep keeps its
views."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from onepose.core.scan import ScaleSource, ScanInput, ScanKind
from onepose.core.sequence import DataError, read_image

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class FrameSelection:
    min_motion: float = 0.04  # median optical flow since the last kept frame, share of the image diagonal
    max_frames: int = 150  # more than this are thinned evenly
    flow_side: int = 320  # flow runs on frames resized to this width


def video_frames(path: Path | str) -> Iterator[np.ndarray]:
    """RGB frames of a video file, or of the images of a folder in name order."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DataError(f"{path}: no JPEG or PNG images in the folder")
        for file in files:
            yield read_image(file)
        return
    if not path.is_file():
        raise DataError(f"{path}: no such video file or image folder")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataError(f"{path}: cannot be opened as a video")
    try:
        count = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            count += 1
            yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        if count == 0:
            raise DataError(f"{path}: the video has no decodable frame")
    finally:
        capture.release()


def _small_gray(image: np.ndarray, width: int) -> np.ndarray:
    scale = width / image.shape[1]
    small = cv2.resize(image, (width, max(1, round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)


def median_motion(a: np.ndarray, b: np.ndarray) -> float:
    """Median optical-flow displacement of corners from gray image a to b, pixels; inf if none is tracked."""
    corners = cv2.goodFeaturesToTrack(a, 300, 0.01, 7)
    if corners is None:
        return float("inf")
    moved, status, _ = cv2.calcOpticalFlowPyrLK(a, b, corners, None, winSize=(21, 21), maxLevel=3)
    ok = status.reshape(-1) == 1
    if ok.sum() < 10:
        return float("inf")  # lost: whatever comes next is a new view
    return float(np.median(np.linalg.norm((moved - corners).reshape(-1, 2)[ok], axis=1)))


def select_frames(
    frames: Iterator[np.ndarray], config: FrameSelection = FrameSelection()
) -> list[tuple[int, np.ndarray]]:
    """(index, frame) of the frames kept: the first, then each that moved min_motion from the last kept."""
    kept: list[tuple[int, np.ndarray]] = []
    last = None
    for i, frame in enumerate(frames):
        gray = _small_gray(frame, config.flow_side)
        if last is None or median_motion(last, gray) >= config.min_motion * np.hypot(*gray.shape):
            kept.append((i, frame))
            last = gray
    if len(kept) > config.max_frames:
        kept = [kept[int(j)] for j in np.linspace(0, len(kept) - 1, config.max_frames).round()]
    return kept


def video_scan(
    video: Path | str, frames_dir: Path | str, name: str, K: np.ndarray | None, scale: ScaleSource
) -> ScanInput:
    """An unposed scan of the frames a video (or image folder) keeps by motion, written under frames_dir;
    K (3, 3): its camera's intrinsics, None: estimated."""
    paths = write_frames(select_frames(video_frames(video)), frames_dir)
    Ks = None if K is None else np.tile(K, (len(paths), 1, 1))
    return ScanInput(ScanKind.UNPOSED, name, paths, [p.stem for p in paths], Ks, None, scale=scale)


def write_frames(kept: list[tuple[int, np.ndarray]], out_dir: Path | str) -> list[Path]:
    """The kept frames as out_dir/NNNNNN.png (named by their index in the video)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, frame in kept:
        path = out_dir / f"{i:06d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths
