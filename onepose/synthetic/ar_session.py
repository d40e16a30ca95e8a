"""Synthetic AR sessions: an orbit video with the device poses a phone's VIO (ARKit, ARCore) would report.

For tests and benchmarks of a world-anchored tracker. A session is a rendered hand-held orbit video
(`render_video`, no cut) plus, per frame, what an AR framework hands the app: a camera-to-world device pose
in a gravity-aligned world frame that drifts and sometimes relocalizes, and a gravity direction. The object
is anchored in that world frame and, now and then, picked up and put down elsewhere.

Conventions
-----------
World frame: metres, gravity aligned, **+z up** (the synthetic objects stand on their own z-up frame).
At t = 0 the object stands upright (object z = world z), turned by a random yaw about z, its origin (its
box centre) 0.5-0.9 m from the world origin horizontally and 0-0.3 m below it, as a device that starts the
session standing above a table would place it. Camera poses are OpenCV axes (x right, y down, z forward).

  T_cam_obj(t)           object-to-camera, the rendered ground truth (scan.json of the session)
  T_world_obj(t)         the object in the world: constant except during moves
  T_world_cam_true(t)  = T_world_obj(t) @ inv(T_cam_obj(t))                       (exact, by construction)
  T_world_cam(t)       = D(t) @ T_world_cam_true(t) @ E(t)                          (what the device reports)

D(t) is the drift of the VIO world frame, a rigid transform applied on the world side: J(t) @ W(t), where
W is a random walk (translation: a 3D Gaussian step per frame whose RMS *3D* displacement after 60 s is
`drift_cm_per_min` cm, i.e. it grows with sqrt(time); yaw about world z through the world origin: RMS
`drift_deg_per_min` deg after 60 s) and J the product of the relocalization jumps already passed: from
the jump's frame on, the world frame is translated by `translation` metres in a random 3D direction and
turned by `yaw_deg` about world z, and stays so (J is on the left: the jump is expressed in the true world
frame). Drift rotates the world about its origin, so a camera r metres from the origin is displaced by
about r * yaw in addition to the translation drift. E(t) is white noise on the reported pose, drawn
afresh each frame (not accumulated) in the camera frame: a translation of `noise_mm` RMS (3D) and a
rotation of `noise_deg` RMS (angle). D is yaw-only, so the reported world stays gravity aligned up to E.

Gravity: the true down direction (world -z) in the TRUE camera's OpenCV frame, tilted by a random rotation
about an axis perpendicular to it so that the RMS angle to the truth is `gravity_noise_deg`; unit norm.
Timestamps: frame / fps, seconds.

Moves: the object is picked up at `start` (share of the session) and put down `translation` metres away
(world frame) turned by `yaw_deg` about its vertical axis, over `duration_s`; position lerps and yaw turns
about world z (the geodesic between the end rotations for |yaw| <= 180 deg) with smoothstep timing,
sampled at the middle of each frame interval. Frames [first, after) are flagged `moving`: each of them
holds the object strictly between its poses before and after the move; every frame before holds the pose
before, every frame from `after` on the pose after.

What a move is and is not: the renderer draws the room in the object's frame, so the images of a move
look the same as if nothing had happened (the camera keeps orbiting the object, the room comes along).
Only the world poses tell it: T_world_obj changes, and the true camera path in the world moves with the
object (T_world_cam_true = T_world_obj @ inv(T_cam_obj)) while the images keep being consistent with
T_cam_obj. What a world-anchored tracker must notice is that the object is no longer where it was
anchored: predicting T_cam_obj from the device pose and the old anchor, inv(T_world_cam) @ T_world_obj(old),
goes wrong during and after a move, while image evidence keeps agreeing with the true T_cam_obj. (The
drift and the jumps, in contrast, break the prediction from the anchor without the object moving.)

Files: `render_ar_session` writes out_root/scan (the mapping scan, as `render_video_case` makes for orbit
videos) and out_root/session (a scan folder: images, masks, scan.json with the true T_cam_obj and K,
video.json of the renderer, and ar_session.json):

  ar_session.json  {"format": "onepose-ar-session", "version": 1, "world": "gravity aligned, +z up",
                    "fps": float, "config": ARSessionConfig as a dict,
                    "events": {"moves": [{"frames": [first, after], "translation": [3], "yaw_deg": f}],
                               "jumps": [{"frame": j, "translation": [3], "yaw_deg": f}]},
                    "frames": [{"timestamp": s, "device_pose": 4x4 reported T_world_cam,
                                "device_pose_true": 4x4, "gravity": [3], "T_world_obj": 4x4,
                                "drift": 4x4 D, "moving": bool}]}
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from onepose.core.sequence import DataError, PosedSequence, check_pose
from onepose.readers import read_scan
from onepose.synthetic.cameras import camera_matrix, orbit_poses
from onepose.synthetic.meshes import make_object
from onepose.synthetic.render import render_sequence
from onepose.synthetic.video import VideoConfig, render_video

SESSION_FORMAT = "onepose-ar-session"
SESSION_VERSION = 1
SESSION_FILE = "ar_session.json"


def ar_video_config(frames: int = 300, **changes) -> VideoConfig:
    """The video of an AR session: a hand-held orbit without a cut, 300 frames (10 s at 30 fps) by default.

    The occluder is kept (default 25-33 % of the session): carrying the object through an occlusion on the
    device pose alone is what a world anchor is for."""
    return VideoConfig(frames=frames, **{"motion": "orbit", "cut_at": None, **changes})


@dataclass(frozen=True)
class ObjectMove:
    """The object is picked up at `start` (share of the session) and put down over `duration_s`,
    `translation` metres away in the world, turned by `yaw_deg` about its vertical axis."""

    start: float
    duration_s: float = 1.0
    translation: tuple[float, float, float] = (0.15, 0.0, 0.0)
    yaw_deg: float = 40.0


@dataclass(frozen=True)
class ARSessionConfig:
    video: VideoConfig = field(default_factory=ar_video_config)
    drift_cm_per_min: float = 3.0  # RMS 3D translation of the world frame's random walk after 60 s
    drift_deg_per_min: float = 0.5  # RMS yaw (about world up) of the random walk after 60 s
    noise_mm: float = 1.0  # per-frame white noise of the reported pose: RMS 3D translation
    noise_deg: float = 0.05  # and RMS rotation angle
    # relocalization jumps: (share of the session, translation metres, yaw degrees), kept from then on
    jumps: tuple[tuple[float, float, float], ...] = ((0.55, 0.04, 2.0),)
    gravity_noise_deg: float = 0.5  # RMS angle of the reported gravity to the true one
    moves: tuple[ObjectMove, ...] = (ObjectMove(start=0.75),)
    seed: int = 0  # of the AR simulation (placement, drift, noise), combined with the render seed

    def __post_init__(self) -> None:
        if self.video.motion != "orbit":
            raise ValueError(f"an AR session is an orbit video, got motion {self.video.motion!r}")
        if self.video.cut_at is not None:
            raise ValueError("an AR session has no edit: its video needs cut_at=None (see ar_video_config)")
        for name in ("drift_cm_per_min", "drift_deg_per_min", "noise_mm", "noise_deg", "gravity_noise_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value!r}")


def _config_from_dict(d: dict) -> ARSessionConfig:
    video = dict(d["video"])
    for key in ("image_size", "occlusion"):
        if video.get(key) is not None:
            video[key] = tuple(video[key])
    return ARSessionConfig(
        video=VideoConfig(**video),
        drift_cm_per_min=float(d["drift_cm_per_min"]),
        drift_deg_per_min=float(d["drift_deg_per_min"]),
        noise_mm=float(d["noise_mm"]),
        noise_deg=float(d["noise_deg"]),
        jumps=tuple(tuple(float(x) for x in j) for j in d["jumps"]),
        gravity_noise_deg=float(d["gravity_noise_deg"]),
        moves=tuple(
            ObjectMove(
                start=float(m["start"]),
                duration_s=float(m["duration_s"]),
                translation=tuple(float(x) for x in m["translation"]),
                yaw_deg=float(m["yaw_deg"]),
            )
            for m in d["moves"]
        ),
        seed=int(d["seed"]),
    )


def _rz(yaw_rad: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.zeros((*np.shape(yaw_rad), 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def _inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return _rigid(Rt, -(Rt @ T[..., :3, 3:])[..., 0])


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def move_frames(n: int, fps: float, moves: tuple[ObjectMove, ...]) -> list[tuple[int, int]]:
    """(first, after) frames of each move, in order; ValueError if one does not fit or two overlap."""
    spans = []
    for m in sorted(moves, key=lambda m: m.start):
        first = round(m.start * n)
        after = first + max(1, round(m.duration_s * fps))
        if not (1 <= first and after <= n):
            raise ValueError(
                f"move at {m.start} lasting {m.duration_s} s (frames {first}-{after}) does not fit in a "
                f"session of {n} frames at {fps} fps"
            )
        if spans and first < spans[-1][1]:
            raise ValueError(f"moves overlap: frames {spans[-1]} and {(first, after)}")
        spans.append((first, after))
    return spans


def session_poses(
    T_cam_obj: np.ndarray, fps: float, config: ARSessionConfig, rng: np.random.Generator
) -> dict:
    """The AR session's poses for the rendered object-to-camera poses T_cam_obj (n, 4, 4); pure math.

    Returns timestamps (n,), T_world_obj (n, 4, 4), T_world_cam_true (n, 4, 4), drift D (n, 4, 4),
    T_world_cam (n, 4, 4) reported, gravity (n, 3), moving (n,) bool, move_frames [(first, after)],
    jump_frames [j], jumps [(frame, translation (3,), yaw_deg)] (see the module docstring)."""
    T_cam_obj = np.asarray(T_cam_obj, float)
    n = len(T_cam_obj)
    if T_cam_obj.shape != (n, 4, 4) or n == 0:
        raise ValueError(f"T_cam_obj must be (n, 4, 4), got {T_cam_obj.shape}")
    r_place, r_walk, r_jump, r_noise, r_gravity = rng.spawn(5)

    # the object in the world: upright, random yaw, 0.5-0.9 m away and somewhat below the origin
    bearing = r_place.uniform(0, 2 * np.pi)
    start = np.array(
        [
            *(r_place.uniform(0.5, 0.9) * np.array([np.cos(bearing), np.sin(bearing)])),
            -r_place.uniform(0, 0.3),
        ]
    )
    yaw = np.full(n, r_place.uniform(0, 2 * np.pi))
    position = np.tile(start, (n, 1))
    spans = move_frames(n, fps, config.moves)
    moving = np.zeros(n, bool)
    frame = np.arange(n)
    for (first, after), m in zip(spans, sorted(config.moves, key=lambda m: m.start), strict=True):
        u = _smoothstep((frame - first + 0.5) / (after - first))  # 0 before, 1 from `after` on
        yaw = yaw + u * np.radians(m.yaw_deg)
        position = position + u[:, None] * np.asarray(m.translation, float)
        moving[first:after] = True
    T_world_obj = _rigid(_rz(yaw), position)
    T_world_cam_true = T_world_obj @ _inverse(T_cam_obj)

    # drift of the world frame: random walks, RMS drift_* after 60 s (60 * fps steps)
    steps_per_min = 60.0 * fps
    walk_t = np.cumsum(
        r_walk.normal(0, config.drift_cm_per_min / 100 / np.sqrt(3 * steps_per_min), (n, 3)), axis=0
    )
    walk_yaw = np.cumsum(r_walk.normal(0, np.radians(config.drift_deg_per_min) / np.sqrt(steps_per_min), n))
    walk_t -= walk_t[0]  # no drift at the start
    walk_yaw -= walk_yaw[0]
    drift = _rigid(_rz(walk_yaw), walk_t)
    jumps, jump_frames = [], []
    J = np.tile(np.eye(4), (n, 1, 1))
    for share, metres, yaw_deg in sorted(config.jumps):
        j = round(share * n)
        if not 1 <= j < n:
            raise ValueError(f"jump at {share} (frame {j}) is outside a session of {n} frames")
        direction = r_jump.normal(size=3)
        translation = metres * direction / np.linalg.norm(direction)
        J[j:] = _rigid(_rz(np.radians(yaw_deg)), translation) @ J[j:]
        jumps.append((j, translation, float(yaw_deg)))
        jump_frames.append(j)
    drift = J @ drift

    # white noise of the reported pose, in the camera frame
    noise_R = Rotation.from_rotvec(r_noise.normal(0, np.radians(config.noise_deg) / np.sqrt(3), (n, 3)))
    noise = _rigid(noise_R.as_matrix(), r_noise.normal(0, config.noise_mm / 1000 / np.sqrt(3), (n, 3)))
    T_world_cam = drift @ T_world_cam_true @ noise

    # gravity: world down in the true camera frame, tilted about an axis perpendicular to it
    down = -T_world_cam_true[:, 2, :3]  # R_world_cam^T @ (0, 0, -1)
    side = np.cross(down, np.where(np.abs(down[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    other = np.cross(down, side)
    tilt = r_gravity.normal(0, np.radians(config.gravity_noise_deg) / np.sqrt(2), (n, 2))
    gravity = Rotation.from_rotvec(tilt[:, :1] * side + tilt[:, 1:] * other).apply(down)
    gravity /= np.linalg.norm(gravity, axis=1, keepdims=True)

    return {
        "timestamps": frame / fps,
        "T_world_obj": T_world_obj,
        "T_world_cam_true": T_world_cam_true,
        "drift": drift,
        "T_world_cam": T_world_cam,
        "gravity": gravity,
        "moving": moving,
        "move_frames": spans,
        "jump_frames": jump_frames,
        "jumps": jumps,
    }


def write_ar_session(session_dir: Path | str, poses: dict, fps: float, config: ARSessionConfig) -> Path:
    """Write ar_session.json (atomically) for `session_poses` output."""
    moves = sorted(config.moves, key=lambda m: m.start)
    doc = {
        "format": SESSION_FORMAT,
        "version": SESSION_VERSION,
        "world": "gravity aligned, +z up; device poses camera-to-world, OpenCV camera axes",
        "fps": fps,
        "config": asdict(config),
        "events": {
            "moves": [
                {"frames": list(span), "translation": list(m.translation), "yaw_deg": m.yaw_deg}
                for span, m in zip(poses["move_frames"], moves, strict=True)
            ],
            "jumps": [
                {"frame": j, "translation": t.tolist(), "yaw_deg": yaw} for j, t, yaw in poses["jumps"]
            ],
        },
        "frames": [
            {
                "timestamp": float(poses["timestamps"][i]),
                "device_pose": poses["T_world_cam"][i].tolist(),
                "device_pose_true": poses["T_world_cam_true"][i].tolist(),
                "gravity": poses["gravity"][i].tolist(),
                "T_world_obj": poses["T_world_obj"][i].tolist(),
                "drift": poses["drift"][i].tolist(),
                "moving": bool(poses["moving"][i]),
            }
            for i in range(len(poses["timestamps"]))
        ],
    }
    path = Path(session_dir) / SESSION_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)
    return path


def render_ar_session(
    out_root: Path | str,
    kind: str,
    seed: int = 0,
    config: ARSessionConfig = ARSessionConfig(),
    n_scan: int = 60,
    with_scan: bool = True,
) -> tuple[Path, Path]:
    """A mapping scan (out_root/scan) and an AR session (out_root/session) of one object of `kind`.

    The scan and the video are rendered as `render_video_case` renders an orbit case with the same seed
    (same object, scan and video); the AR simulation draws from (seed, config.seed). with_scan=False: the
    session only (its object mapped already from `render_video_case`'s scan)."""
    out_root = Path(out_root)
    video = replace(config.video, cut_at=None)
    obj = make_object(kind, seed)
    reach = max(0.3, 1.9 * obj.diameter)
    K = camera_matrix(video.image_size, video.fov_deg)
    scan = orbit_poses(n_scan, reach, (20, 50), rings=2, roll_deg=3, look_jitter=0.01, seed=seed)
    if with_scan:
        render_sequence(out_root / "scan", obj, scan, K, video.image_size, seed=2 * seed)
    seq = render_video(out_root / "session", obj, video, seed=2 * seed + 1)
    poses = session_poses(seq.T_cam_obj, video.fps, config, np.random.default_rng([seed, config.seed]))
    write_ar_session(out_root / "session", poses, video.fps, config)
    return out_root / "scan", out_root / "session"


@dataclass
class ARSession:
    """A read AR session: the rendered sequence (true T_cam_obj) and the device's view of it."""

    sequence: PosedSequence
    timestamps: np.ndarray  # (n,) seconds
    T_world_cam: np.ndarray  # (n, 4, 4) reported device poses, camera-to-world
    T_world_cam_true: np.ndarray  # (n, 4, 4)
    gravity: np.ndarray  # (n, 3) unit, down in the true camera's OpenCV frame, noisy
    T_world_obj: np.ndarray  # (n, 4, 4) true object poses in the world
    moving: np.ndarray  # (n,) bool: inside a move
    move_frames: list[tuple[int, int]]  # (first frame of each move, first frame after it)
    jump_frames: list[int]
    drift: np.ndarray  # (n, 4, 4) D: reported = D @ true @ white noise
    fps: float
    config: ARSessionConfig

    def __len__(self) -> int:
        return len(self.timestamps)


def read_ar_session(session_dir: Path | str) -> ARSession:
    """Read a session folder written by `render_ar_session`; DataError (a ValueError) naming the file when
    ar_session.json is missing, malformed or does not match the scan."""
    session_dir = Path(session_dir)
    sequence = read_scan(session_dir)
    path = session_dir / SESSION_FILE
    if not path.is_file():
        raise DataError(f"{path}: AR session file is missing")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != SESSION_FORMAT:
        raise DataError(f"{path}: not an {SESSION_FORMAT} file")
    if doc.get("version") != SESSION_VERSION:
        raise DataError(f"{path}: unsupported version {doc.get('version')!r}, expected {SESSION_VERSION}")
    try:
        frames = doc["frames"]
        fps = float(doc["fps"])
        config = _config_from_dict(doc["config"])
        move_spans = [tuple(int(x) for x in m["frames"]) for m in doc["events"]["moves"]]
        jump_frames = [int(j["frame"]) for j in doc["events"]["jumps"]]
        if not isinstance(frames, list):
            raise TypeError("'frames' is not a list")
        values = {
            key: [f[key] for f in frames]
            for key in ("timestamp", "device_pose", "device_pose_true", "gravity", "T_world_obj", "drift")
        }
        moving = [f["moving"] for f in frames]
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise DataError(f"{path}: missing or malformed field ({type(e).__name__}: {e})") from e
    n = len(sequence)
    if len(frames) != n:
        raise DataError(f"{path}: {len(frames)} frames but the scan has {n}")
    if not (np.isfinite(fps) and fps > 0):
        raise DataError(f"{path}: fps must be positive, got {fps}")
    shapes = {"timestamp": (n,), "gravity": (n, 3)} | {
        key: (n, 4, 4) for key in ("device_pose", "device_pose_true", "T_world_obj", "drift")
    }
    arrays = {}
    for key, shape in shapes.items():
        try:
            arrays[key] = np.asarray(values[key], float)
        except (TypeError, ValueError) as e:  # ragged or not numbers
            raise DataError(f"{path}: '{key}' must have shape {shape} over the frames ({e})") from e
        if arrays[key].shape != shape:
            raise DataError(
                f"{path}: '{key}' must have shape {shape} over the frames, got {arrays[key].shape}"
            )
        if not np.all(np.isfinite(arrays[key])):
            raise DataError(f"{path}: '{key}' contains NaN or infinity")
    for key in ("device_pose", "device_pose_true", "T_world_obj", "drift"):
        for i in range(n):
            check_pose(arrays[key][i], f"{path} frame {i} '{key}'")
    if not all(isinstance(m, bool) for m in moving):
        raise DataError(f"{path}: 'moving' must be true or false in every frame")
    if not np.allclose(np.linalg.norm(arrays["gravity"], axis=1), 1.0, atol=1e-6):
        raise DataError(f"{path}: 'gravity' must be unit vectors")
    if any(len(s) != 2 or not 0 <= s[0] < s[1] <= n for s in move_spans) or any(
        not 0 <= j < n for j in jump_frames
    ):
        raise DataError(f"{path}: event frames outside the session of {n} frames")
    return ARSession(
        sequence=sequence,
        timestamps=arrays["timestamp"],
        T_world_cam=arrays["device_pose"],
        T_world_cam_true=arrays["device_pose_true"],
        gravity=arrays["gravity"],
        T_world_obj=arrays["T_world_obj"],
        moving=np.asarray(moving, bool),
        move_frames=move_spans,
        jump_frames=jump_frames,
        drift=arrays["drift"],
        fps=fps,
        config=config,
    )
