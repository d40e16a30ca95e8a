"""Synthetic ordered video sequences for tracking: hand-held motion at 30 fps, motion blur,
an occluder, a cut.

The frames are rendered by `synthetic.render_sequence` (a consistent room, so the background moves with
the camera as in a real video) and post-processed here: a line blur along each frame's image motion,
and a textured occluder that slides over the object. `video.json` next to `scan.json` records the
events, so an evaluation can tell occluded frames and the cut apart.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from onepose.core import geometry
from onepose.core.sequence import PosedSequence
from onepose.readers import read_scan
from onepose.synthetic.cameras import camera_matrix, look_at, orbit_poses
from onepose.synthetic.meshes import SyntheticObject, make_object
from onepose.synthetic.render import render_sequence
from onepose.synthetic.textures import make_texture


@dataclass(frozen=True)
class VideoConfig:
    frames: int = 200
    fps: float = 30.0
    deg_per_frame: float = 2.0  # mean orbiting speed; the hand speeds up and slows down around it
    tremor_deg: float = 0.3  # hand tremor of the viewing direction, per frame
    shutter: float = 0.5  # exposure as a share of the frame interval: blur length = shutter * image motion
    occlusion: tuple[float, float] | None = (0.25, 0.33)  # shares of the sequence; fully hidden in the middle
    cut_at: float | None = 0.6  # share of the sequence where the video jumps to another viewpoint
    image_size: tuple[int, int] = (640, 480)
    fov_deg: float = 60.0


def _smooth_noise(rng: np.random.Generator, n: int, periods: tuple[float, ...]) -> np.ndarray:
    """Sum of sinusoids with random phases, in [-1, 1]: slow, smooth variation like a hand's."""
    t = np.arange(n)
    out = sum(np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi)) for p in periods)
    return out / len(periods)


def handheld_poses(n: int, reach: float, config: VideoConfig, seed: int = 0) -> tuple[np.ndarray, int | None]:
    """(n, 4, 4) object-to-camera poses of a hand circling the object,
    and the index of the first frame after the cut."""
    rng = np.random.default_rng(seed)
    speed = config.deg_per_frame * (1 + 0.6 * _smooth_noise(rng, n, (90.0, 37.0)))
    azimuth = rng.uniform(0, 360) + np.cumsum(speed)
    elevation = 35 + 12 * _smooth_noise(rng, n, (150.0, 61.0))
    radius = reach * (1 + 0.12 * _smooth_noise(rng, n, (120.0, 45.0)))
    roll = 10 * _smooth_noise(rng, n, (100.0, 33.0))
    cut = None if config.cut_at is None else round(config.cut_at * n)
    if cut is not None:  # an edit: the rest of the video is seen from elsewhere
        azimuth[cut:] += rng.uniform(100, 160)
        elevation[cut:] += rng.choice([-1, 1]) * 10
    # tremor: a random walk of the look-at point, pulled back to the object
    target = np.zeros((n, 3))
    step = np.tan(np.radians(config.tremor_deg)) * radius
    for i in range(1, n):
        target[i] = 0.8 * target[i - 1] + rng.normal(0, 1, 3) * step[i] / np.sqrt(3)
    az, el = np.radians(azimuth), np.radians(np.clip(elevation, 5, 80))
    eyes = radius[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return np.stack([look_at(eyes[i], target[i], roll[i]) for i in range(n)]), cut


def motion_blur(image: np.ndarray, motion_px: np.ndarray) -> np.ndarray:
    """Line blur along the image motion (dx, dy) during the exposure."""
    length = float(np.linalg.norm(motion_px))
    if length < 1.0:
        return image
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    d = motion_px / 2
    cv2.line(
        kernel, (round(c - d[0]), round(c - d[1])), (round(c + d[0]), round(c + d[1])), 1.0, 1, cv2.LINE_AA
    )
    return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def occlusion_cover(i: int, start: int, stop: int) -> float:
    """How far the occluder has slid over the object at frame i: 0 clear, 1 fully hidden."""
    if not start <= i < stop:
        return 0.0
    ramp = max(1, (stop - start) // 4)
    return float(min(1.0, (i - start + 1) / ramp, (stop - i) / ramp))


def render_video(
    out_dir: Path | str, obj: SyntheticObject, config: VideoConfig = VideoConfig(), seed: int = 0
) -> PosedSequence:
    """Render an ordered hand-held video of `obj` into a scan folder (+ video.json with its events)."""
    out_dir = Path(out_dir)
    n = config.frames
    K = camera_matrix(config.image_size, config.fov_deg)
    poses, cut = handheld_poses(n, max(0.3, 1.9 * obj.diameter), config, seed)
    seq = render_sequence(out_dir, obj, poses, K, config.image_size, seed=seed)
    rng = np.random.default_rng(seed + 7919)
    w, h = config.image_size
    occluder = make_texture(rng, h, w, photo_prob=1.0, text=False)
    occ = (0, 0) if config.occlusion is None else tuple(round(f * n) for f in config.occlusion)
    centre = np.stack([geometry.project(K, T, np.zeros((1, 3)))[0][0] for T in poses])
    blur_px, cover = [], []
    for i in range(n):
        image = cv2.cvtColor(cv2.imread(str(seq.image_paths[i])), cv2.COLOR_BGR2RGB)
        # image motion over the exposure, centred on the frame; none across the cut
        neighbours = [j for j in (i - 1, i + 1) if 0 <= j < n and (cut is None or (j < cut) == (i < cut))]
        motion = (
            np.mean([(centre[i] - centre[j]) * (1 if j < i else -1) for j in neighbours], 0)
            if neighbours
            else np.zeros(2)
        )
        image = motion_blur(image, config.shutter * motion)
        share = occlusion_cover(i, *occ)
        if share > 0:  # a rectangle 1.4x the object's box slides in from the left
            x0, y0, x1, y1 = geometry.box_from_projection(K, poses[i], obj.box.corners())
            bw, bh = 1.4 * (x1 - x0), 1.4 * (y1 - y0)
            right = x0 - 0.2 * (x1 - x0) + share * bw
            r0, r1 = int(max(0, y0 - 0.2 * (y1 - y0))), int(min(h, y0 - 0.2 * (y1 - y0) + bh))
            c0, c1 = int(max(0, right - bw)), int(min(w, right))
            if r1 > r0 and c1 > c0:
                image[r0:r1, c0:c1] = occluder[r0:r1, c0:c1]
        cv2.imwrite(str(seq.image_paths[i]), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        blur_px.append(float(np.linalg.norm(config.shutter * motion)))
        cover.append(share)
    events = {
        "config": asdict(config),
        "cut": cut,
        "occlusion": list(occ),
        "occluded_share": cover,
        "blur_px": blur_px,
    }
    (out_dir / "video.json").write_text(json.dumps(events, indent=1))
    return read_scan(out_dir)


def read_video_events(seq_dir: Path | str) -> dict | None:
    path = Path(seq_dir) / "video.json"
    return json.loads(path.read_text()) if path.is_file() else None


def render_video_case(
    out_root: Path | str, kind: str, seed: int = 0, config: VideoConfig = VideoConfig(), n_scan: int = 60
) -> tuple[Path, Path]:
    """A mapping scan (out_root/scan, two rings as in render_demo) and a video (out_root/video)
    of one object."""
    out_root = Path(out_root)
    obj = make_object(kind, seed)
    reach = max(0.3, 1.9 * obj.diameter)
    scan = orbit_poses(n_scan, reach, (20, 50), rings=2, roll_deg=3, look_jitter=0.01, seed=seed)
    render_sequence(
        out_root / "scan",
        obj,
        scan,
        camera_matrix(config.image_size, config.fov_deg),
        config.image_size,
        seed=2 * seed,
    )
    render_video(out_root / "video", obj, config, seed=2 * seed + 1)
    return out_root / "scan", out_root / "video"
