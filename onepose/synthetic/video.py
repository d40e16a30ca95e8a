"""Synthetic ordered video sequences for tracking at 30 fps: motion blur, an occluder, a cut, a hand.

Two kinds of motion. "orbit": a hand-held camera circles the static object, rendered in a consistent room
(the background moves with the camera as in a real video). "held" and "turntable": a still camera and a
still background (one photo), and the object moves: held in a hand that turns and carries it, or turning on
a turntable. Optical flow then sees two motions inside the object's box, the object's and the background's,
and with `hand` a third: a textured hand that holds the object and moves with it without turning with it.

Frames are rendered by `synthetic.render_sequence` and post-processed here: a line blur along each frame's
image motion, a textured occluder that slides over the object, the hand. `video.json` next to `scan.json`
records the events, so an evaluation can tell occluded frames and the cut apart.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from onepose.core import geometry
from onepose.core.sequence import PosedSequence
from onepose.readers import read_scan
from onepose.synthetic.cameras import camera_matrix, look_at, orbit_poses
from onepose.synthetic.meshes import SyntheticObject, make_object
from onepose.synthetic.render import BackgroundConfig, FloorBoard, LightingConfig, load_mask, render_sequence
from onepose.synthetic.textures import make_texture

MOTIONS = ("orbit", "held", "turntable")


@dataclass(frozen=True)
class VideoConfig:
    frames: int = 200
    fps: float = 30.0
    motion: str = "orbit"  # one of MOTIONS
    deg_per_frame: float = 2.0  # mean orbiting (turning) speed; a hand speeds up and slows down around it
    tremor_deg: float = 0.3  # hand tremor of the viewing direction, per frame
    shutter: float = 0.5  # exposure as a share of the frame interval: blur length = shutter * image motion
    occlusion: tuple[float, float] | None = (0.25, 0.33)  # shares of the sequence; fully hidden in the middle
    cut_at: float | None = 0.6  # share of the sequence where the video jumps to another viewpoint
    image_size: tuple[int, int] = (640, 480)
    fov_deg: float = 60.0
    hand: float = 0.0  # area of the holding hand as a share of the object's box (still camera only)
    camera_elevation_deg: float = 30.0  # of the still camera


def still_camera_config(motion: str, frames: int = 200, **changes) -> VideoConfig:
    """The still-camera videos of the benchmark: a held object (turned, carried, a hand over a third of its
    box, no cut) or a turntable (constant turn, nothing else moves)."""
    if motion == "held":
        base = {"deg_per_frame": 2.0, "hand": 0.3, "occlusion": None, "cut_at": None}
    elif motion == "turntable":
        base = {"deg_per_frame": 1.5, "tremor_deg": 0.0, "occlusion": None, "cut_at": None}
    else:
        raise ValueError(f"unknown still-camera motion {motion!r}")
    return VideoConfig(frames=frames, motion=motion, **{**base, **changes})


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


def still_camera(reach: float, config: VideoConfig) -> np.ndarray:
    """World-to-camera pose of the still camera: looking at the origin from camera_elevation_deg."""
    el = np.radians(config.camera_elevation_deg)
    return look_at(reach * np.array([np.cos(el), 0.0, np.sin(el)]), np.zeros(3))


def object_in_front(T_cam_world: np.ndarray, tilt_deg: np.ndarray, yaw_deg: np.ndarray, position: np.ndarray):
    """(n, 4, 4) object-to-camera poses of an object tilted about world x and y, turned about its vertical
    axis and placed at `position` in the world."""
    T_world_obj = np.tile(np.eye(4), (len(yaw_deg), 1, 1))
    angles = np.column_stack([tilt_deg[:, 0], -tilt_deg[:, 1], yaw_deg])  # a positive y tilt leans back
    T_world_obj[:, :3, :3] = Rotation.from_euler("XYZ", angles, degrees=True).as_matrix()
    T_world_obj[:, :3, 3] = position
    return T_cam_world @ T_world_obj


def still_camera_poses(
    n: int, reach: float, config: VideoConfig, seed: int = 0
) -> tuple[np.ndarray, int | None]:
    """(n, 4, 4) object-to-camera poses of an object that moves in front of a still camera, and the index of
    the first frame after the cut.

    The camera looks at the world origin from `camera_elevation_deg`, `reach` away. "turntable": the object
    turns about its vertical axis at the origin at a constant speed. "held": it turns at a varying speed,
    tilts by up to 15 deg, wanders by up to 15 % of the reach and trembles, as in a hand."""
    rng = np.random.default_rng(seed)
    held = config.motion == "held"
    speed = config.deg_per_frame * (1 + 0.6 * _smooth_noise(rng, n, (90.0, 37.0)) if held else np.ones(n))
    yaw = rng.uniform(0, 360) + np.cumsum(speed)
    cut = None if config.cut_at is None else round(config.cut_at * n)
    if cut is not None:  # put down and picked up again: another side faces the camera
        yaw[cut:] += rng.uniform(100, 160)
    tilt = np.zeros((n, 2))
    position = np.zeros((n, 3))
    if held:
        tilt = np.stack(
            [15 * _smooth_noise(rng, n, (110.0, 47.0)), 10 * _smooth_noise(rng, n, (80.0, 29.0))], 1
        )
        position = 0.15 * reach * np.stack([_smooth_noise(rng, n, (130.0, 53.0)) for _ in range(3)], 1)
        step = np.tan(np.radians(config.tremor_deg)) * reach
        tremor = np.zeros((n, 3))
        for i in range(1, n):
            tremor[i] = 0.8 * tremor[i - 1] + rng.normal(0, 1, 3) * step / np.sqrt(3)
        position += tremor
    return object_in_front(still_camera(reach, config), tilt, yaw, position), cut


def hand_mask(box: np.ndarray, share: float, image_size: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: an ellipse of `share` times the box's area over the lower right of the box and beyond it,
    where a hand holds the object."""
    w, h = image_size
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    scale = np.sqrt(share / np.pi)
    mask = np.zeros((h, w), np.uint8)
    centre = (round(x0 + 0.8 * bw), round(y0 + 0.85 * bh))
    axes = (max(1, round(scale * bw)), max(1, round(scale * bh)))
    cv2.ellipse(mask, centre, axes, 30.0, 0, 360, 255, -1)
    return mask > 0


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


def still_scan_poses(n: int, reach: float, config: VideoConfig) -> np.ndarray:
    """(n, 4, 4) poses of a scan by the still camera of a still-camera video: the object turned through two
    full turns in front of it, tilted 12 deg towards and away from the camera."""
    ring = np.arange(n) % 2
    yaw = 360 * (np.arange(n) // 2) / ((n + 1) // 2) + 90 * ring
    tilt = np.column_stack([np.zeros(n), np.where(ring, 12.0, -12.0)])
    return object_in_front(still_camera(reach, config), tilt, yaw, np.zeros((n, 3)))


def render_video(
    out_dir: Path | str,
    obj: SyntheticObject,
    config: VideoConfig = VideoConfig(),
    seed: int = 0,
    background_seed: int | None = None,
    floor_board: FloorBoard | None = None,
) -> PosedSequence:
    """Render an ordered video of `obj` into a scan folder (+ video.json with its events).
    background_seed: the still camera's background photo (shared with its scan), else from `seed`.
    floor_board: a marker board on the room's floor (orbit videos)."""
    out_dir = Path(out_dir)
    n = config.frames
    K = camera_matrix(config.image_size, config.fov_deg)
    reach = max(0.3, 1.9 * obj.diameter)
    if config.motion not in MOTIONS:
        raise ValueError(f"unknown video motion {config.motion!r}; expected one of {MOTIONS}")
    still = config.motion != "orbit"
    poses, cut = (still_camera_poses if still else handheld_poses)(n, reach, config, seed)
    if still and floor_board is not None:
        raise ValueError("a floor board needs the room of an orbit video")
    background = (
        BackgroundConfig(kind="still", still_seed=background_seed)
        if still
        else BackgroundConfig(floor_board=floor_board)
    )
    lighting = LightingConfig(follow_camera=still)  # room lights: the turning object's shading changes
    seq = render_sequence(out_dir, obj, poses, K, config.image_size, background, lighting, seed=seed)
    rng = np.random.default_rng(seed + 7919)
    w, h = config.image_size
    occluder = make_texture(rng, h, w, photo_prob=1.0, text=False)
    # skin-toned, with the texture's corners, so that optical flow finds points on it
    skin = 0.75 * make_texture(rng, h, w, photo_prob=1.0, text=False) + 0.25 * np.array([224.0, 172.0, 140.0])
    occ = (0, 0) if config.occlusion is None else tuple(round(f * n) for f in config.occlusion)
    centre = np.stack([geometry.project(K, T, np.zeros((1, 3)))[0][0] for T in poses])
    # the image motion of the object's side that faces the camera: a turning object's centre stands still
    front = [0.35 * obj.diameter * -T[:3, :3].T @ T[:3, 3] / np.linalg.norm(T[:3, 3]) for T in poses]
    front_motion = np.zeros((n, 2))
    for i in range(n):
        steps = [j for j in (i - 1, i + 1) if 0 <= j < n and (cut is None or (j < cut) == (i < cut))]
        uv = {j: geometry.project(K, poses[j], front[i][None])[0][0] for j in [i, *steps]}
        if steps:
            front_motion[i] = np.mean([(uv[i] - uv[j]) * (1 if j < i else -1) for j in steps], 0)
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
        if still and config.hand > 0:  # the hand (and its texture) moves with the object's centre
            shift = centre[i] - centre[0]
            moved = cv2.warpAffine(
                skin, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (w, h), borderMode=cv2.BORDER_REFLECT
            )
            mask = hand_mask(
                geometry.box_from_projection(K, poses[i], obj.box.corners()), config.hand, (w, h)
            )
            image[mask] = moved[mask].astype(np.uint8)
        if still:  # only what moves is blurred: the object (by its front's motion) and the hand
            motion = front_motion[i]
            moving = load_mask(seq, i).astype(np.uint8)
            if config.hand > 0:
                moving |= mask.astype(np.uint8)
            reach_px = int(np.ceil(np.linalg.norm(config.shutter * motion))) | 1
            alpha = cv2.GaussianBlur(
                cv2.dilate(moving * 255, np.ones((reach_px, reach_px), np.uint8)), (0, 0), 1.0
            )
            alpha = alpha[..., None].astype(np.float32) / 255
            blurred = motion_blur(image, config.shutter * motion)
            image = (alpha * blurred + (1 - alpha) * image).round().astype(np.uint8)
        else:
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
    """A mapping scan (out_root/scan) and a video (out_root/video) of one object.

    Orbit videos: the scan circles the object in another room (two rings, as in render_demo). Still-camera
    videos: the scan is taken by the same still camera in front of the same background, the object turned
    in front of it (as a user scans an object on a desk): the background stands still in every scan image."""
    out_root = Path(out_root)
    obj = make_object(kind, seed)
    reach = max(0.3, 1.9 * obj.diameter)
    K = camera_matrix(config.image_size, config.fov_deg)
    if config.motion == "orbit":
        scan = orbit_poses(n_scan, reach, (20, 50), rings=2, roll_deg=3, look_jitter=0.01, seed=seed)
        render_sequence(out_root / "scan", obj, scan, K, config.image_size, seed=2 * seed)
        render_video(out_root / "video", obj, config, seed=2 * seed + 1)
    else:
        background = BackgroundConfig(kind="still", still_seed=seed)
        scan = still_scan_poses(n_scan, reach, config)
        lighting = LightingConfig(follow_camera=True)
        render_sequence(
            out_root / "scan", obj, scan, K, config.image_size, background, lighting, seed=2 * seed
        )
        render_video(out_root / "video", obj, config, seed=2 * seed + 1, background_seed=seed)
    return out_root / "scan", out_root / "video"
