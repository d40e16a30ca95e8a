"""Small rendered objects (scan + ordered video) and their bundles, shared by the tracking, detection and
service tests: "orbit" (a hand-held camera circles the object; an occluder, a cut) and "held" (a still
camera, the object turned and carried by a hand that covers part of it). Rendering and mapping take minutes
on a small CPU, so each case is kept in pytest's cache folder (.pytest_cache/onepose-tracking), keyed by the
code and settings that make it; mapped with mutual-NN pair matching to stay fast.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

import onepose
from onepose.core.bundle import Bundle, load_bundle, save_bundle
from onepose.core.sequence import PosedSequence
from onepose.features.extractors import FeatureConfig
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.synthetic.video import VideoConfig, read_video_events, render_video_case, still_camera_config

VIDEOS = {
    "orbit": (VideoConfig(frames=60, occlusion=(0.3, 0.45), cut_at=0.75), "box", 1),
    "held": (still_camera_config("held", frames=60), "box", 2),
}
MAPPING = MappingConfig(features=FeatureConfig(max_keypoints=1024), pair_matcher=PairMatcherConfig("nn"))
CACHE = Path(__file__).resolve().parents[2] / ".pytest_cache" / "onepose-tracking"  # gitignored
SOURCES = ("synthetic", "mapping", "features", "core")  # packages whose code changes the cached case


@dataclass
class TrackingCase:
    root: Path
    bundle: Bundle
    video: PosedSequence
    events: dict


def case_key(motion: str) -> str:
    h = hashlib.sha256(repr((VIDEOS[motion], MAPPING)).encode())
    for package in SOURCES:
        for path in sorted((Path(onepose.__file__).parent / package).glob("*.py")):
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


@cache
def tracking_case(motion: str = "orbit") -> TrackingCase:
    video, kind, seed = VIDEOS[motion]
    root = CACHE / f"{motion}-{case_key(motion)}"
    bundle_path = root / "xfeat.safetensors"
    if not bundle_path.is_file():
        if not (root / "video" / "video.json").is_file():  # written last by render_video
            shutil.rmtree(root, ignore_errors=True)
            render_video_case(root, kind, seed=seed, config=video, n_scan=30)
        save_bundle(
            build_bundle(read_scan(root / "scan"), MAPPING), bundle_path
        )  # written last: marks the case complete
    return TrackingCase(
        root, load_bundle(bundle_path), read_scan(root / "video"), read_video_events(root / "video")
    )


def quarter_turned_frame(
    video: PosedSequence, i: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image, K, T_cam_obj, box) of frame i turned by np.rot90, which is the camera rolled by 90 deg:
    x' = y, y' = w - 1 - x."""
    image, K, T, (x0, y0, x1, y1) = video.load_image(i), video.K[i], video.T_cam_obj[i], video.boxes2d[i]
    w = image.shape[1]
    K_turned = np.array([[K[1, 1], 0, K[1, 2]], [0, K[0, 0], w - 1 - K[0, 2]], [0, 0, 1]])
    roll = np.eye(4)
    roll[:3, :3] = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    box = np.array([y0, w - 1 - x1, y1, w - 1 - x0])
    return np.ascontiguousarray(np.rot90(image)), K_turned, roll @ T, box
