"""Training data for the GATs matcher: synthetic objects mapped with the core pipeline, plus query views that
are not in the map, with ground-truth 2D-3D assignments from the known poses and a visibility check.

One object is one `.npz` (no pickle): its bundle's points and track descriptors, and its queries' keypoints,
descriptors and assignments (index into the points, -1 for a keypoint with no visible point within the
radius).
"""

from __future__ import annotations

import shutil
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from onepose.core import geometry
from onepose.core.geometry import object_crop_box
from onepose.features.extractors import load_extractor
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.synthetic.cameras import camera_matrix, orbit_poses
from onepose.synthetic.meshes import PROCEDURAL_KINDS, make_object
from onepose.synthetic.render import (
    BackgroundConfig,
    SensorConfig,
    render_depth,
    render_sequence,
)
from onepose.synthetic.textures import make_texture

# disjoint seed ranges: training, validation (model selection), held-out test objects
SPLIT_SEEDS = {"train": 100_000, "val": 200_000, "test": 300_000}


@dataclass(frozen=True)
class TrainingDataConfig:
    n_scan: int = 30
    n_query: int = 12  # queries are cheap next to mapping: more samples per mapped object
    image_size: tuple[int, int] = (640, 480)
    # NN-matched mapping: measured better than LighterGlue-built maps on LM-O avg-nn, and 2x faster. No
    # turned views: the samples keep the scan's tracks only, and views change neither points nor tracks
    mapping: MappingConfig = field(
        default_factory=lambda: MappingConfig(pair_matcher=PairMatcherConfig("nn"), views=())
    )
    query_distance: tuple[float, float] = (
        0.75,
        1.6,
    )  # relative to the scan's: scale change between scan and query
    query_roll_deg: float = 25.0
    query_blur_sigma: tuple[float, float] = (0.0, 1.5)
    box_scale: tuple[float, float] = (
        0.95,
        1.3,
    )  # query crops from a jittered box, as a detector or tracker gives
    box_shift: float = 0.08  # fraction of the box side
    match_radius_px: float = 3.0  # crop pixels
    depth_tolerance: float = 0.015  # relative to depth: a point farther behind the rendered surface is hidden
    # real-sized queries: each query's distance makes the object's diameter span a log-uniform number of
    # pixels in this range (LM-O's objects: 30-100 px), instead of query_distance times the scan's
    query_object_px: tuple[float, float] | None = None
    jpeg_quality: tuple[int, int] | None = None  # queries JPEG-compressed at a quality in this range
    # a query's object partly hidden by a textured polygon covering this share of its box; the points
    # behind it get no ground truth
    occluder_prob: float = 0.0
    occluder_cover: tuple[float, float] = (0.1, 0.4)


def visible_points(
    points3d: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, depth: np.ndarray, tolerance: float
) -> np.ndarray:
    """Boolean (P,): the point projects inside `depth` (a rendered depth map) onto the surface it lies on."""
    uv, z = geometry.project(K, T_cam_obj, points3d)
    h, w = depth.shape
    with np.errstate(invalid="ignore"):
        inside = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
    px = np.clip(np.round(uv[inside]).astype(int), 0, [w - 1, h - 1])
    surface = depth[px[:, 1], px[:, 0]]
    visible = np.zeros(len(points3d), bool)
    visible[inside] = (surface > 0) & (np.abs(z[inside] - surface) < tolerance * z[inside])
    return visible


def assign_ground_truth(
    keypoints: np.ndarray, projections: np.ndarray, visible: np.ndarray, radius: float
) -> np.ndarray:
    """(N,) point index per keypoint, or -1: mutual nearest keypoint/visible-projection pairs within
    `radius`."""
    assignment = np.full(len(keypoints), -1, np.int64)
    candidates = np.flatnonzero(visible)
    if len(candidates) == 0 or len(keypoints) == 0:
        return assignment
    dist_kp, nearest_point = cKDTree(projections[candidates]).query(keypoints)
    _, nearest_kp = cKDTree(keypoints).query(projections[candidates])
    mutual = (nearest_kp[nearest_point] == np.arange(len(keypoints))) & (dist_kp < radius)
    assignment[mutual] = candidates[nearest_point[mutual]]
    return assignment


def jittered_box(box: np.ndarray, rng: np.random.Generator, config: TrainingDataConfig) -> np.ndarray:
    centre, side = (box[:2] + box[2:]) / 2, box[2] - box[0]
    side = side * rng.uniform(*config.box_scale)
    centre = centre + rng.uniform(-1, 1, 2) * config.box_shift * side
    return np.concatenate([centre - side / 2, centre + side / 2])


def at_object_sizes(poses: np.ndarray, focal_px: float, diameter: float, sizes_px: np.ndarray) -> np.ndarray:
    """`poses` (looking at the object) moved along their line of sight so that the object's diameter spans
    sizes_px pixels at focal length focal_px."""
    poses = poses.copy()
    distance = np.linalg.norm(poses[:, :3, 3], axis=1)
    poses[:, :3, 3] *= (focal_px * diameter / np.asarray(sizes_px) / distance)[:, None]
    return poses


def occlude(
    image: np.ndarray, depth: np.ndarray, box: np.ndarray, cover: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A textured polygon of about `cover` times the area of `box` pasted over the image inside it; the
    depth is zeroed under it, so the object's points there count as hidden."""
    h, w = depth.shape
    x0, y0, x1, y1 = box
    n = int(rng.integers(5, 9))  # corners around the centre, evenly spread with jitter: a blob, not a sliver
    polygon_area = n / 2 * np.sin(2 * np.pi / n)  # of a regular n-gon of unit radius
    radius = np.sqrt(cover * max(x1 - x0, 1) * max(y1 - y0, 1) / polygon_area)
    centre = rng.uniform([x0, y0], [x1, y1])
    angles = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) * 2 * np.pi / n + rng.uniform(0, 2 * np.pi)
    radii = radius * rng.uniform(0.8, 1.2, n)
    corners = centre + radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], 1)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(corners).astype(np.int32)], 1)
    hidden = mask.astype(bool)
    image, depth = image.copy(), depth.copy()
    image[hidden] = make_texture(rng, h, w, photo_prob=0.5, text=False)[hidden]
    depth[hidden] = 0.0
    return image, depth


def jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
    """An RGB image as a client's JPEG of that quality would arrive."""
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def object_seed(split: str, index: int) -> int:
    return SPLIT_SEEDS[split] + index


def render_object_scans(seed: int, work_dir: Path, config: TrainingDataConfig, kind: str | None = None):
    """Scan and query sequences of one random object, in different scenes; returns (object, scan, query)."""
    rng = np.random.default_rng(seed)
    kind = kind or PROCEDURAL_KINDS[rng.integers(len(PROCEDURAL_KINDS))]
    obj = make_object(kind, seed)
    K = camera_matrix(config.image_size, rng.uniform(50, 70))
    reach = max(0.3, rng.uniform(1.6, 2.2) * obj.diameter)
    lo = rng.uniform(5, 30)
    scan_poses = orbit_poses(
        config.n_scan, reach, (lo, lo + rng.uniform(20, 40)), rings=2, roll_deg=3, look_jitter=0.01, seed=seed
    )
    query_poses = orbit_poses(
        config.n_query,
        (config.query_distance[0] * reach, config.query_distance[1] * reach),
        (lo - 5, lo + 45),
        rings=1,
        waves=rng.uniform(1, 3),
        azimuth_offset_deg=rng.uniform(0, 360),
        elevation_jitter_deg=5,
        roll_deg=config.query_roll_deg,
        look_jitter=0.03 * obj.diameter,
        seed=seed + 1,
    )
    backgrounds = [BackgroundConfig(kind=k) for k in rng.choice(["room", "image"], 2)]
    if config.query_object_px is not None:  # its own generator: without the option, nothing else changes
        sizes = np.exp(
            np.random.default_rng([seed, 11]).uniform(*np.log(config.query_object_px), config.n_query)
        )
        query_poses = at_object_sizes(query_poses, K[0, 0], obj.diameter, sizes)
        backgrounds[1] = BackgroundConfig(kind="image")  # a far camera would stand outside the room's walls
    scan = render_sequence(
        work_dir / "scan", obj, scan_poses, K, config.image_size, backgrounds[0], seed=2 * seed
    )
    sensor = SensorConfig(blur_sigma=config.query_blur_sigma, noise_std=rng.uniform(1, 4))
    query = render_sequence(
        work_dir / "query",
        obj,
        query_poses,
        K,
        config.image_size,
        backgrounds[1],
        sensor=sensor,
        seed=2 * seed + 1,
    )
    return obj, scan, query


def make_training_object(
    seed: int, work_dir: Path, config: TrainingDataConfig = TrainingDataConfig(), kind: str | None = None
) -> dict[str, np.ndarray]:
    """Arrays of one training object (see the module docstring)."""
    obj, scan, query = render_object_scans(seed, work_dir, config, kind)
    bundle = build_bundle(scan, config.mapping)
    depths = render_depth(obj, query.T_cam_obj, query.K, config.image_size)
    extractor = load_extractor(config.mapping.features)
    rng = np.random.default_rng([seed, 7])
    degrade = np.random.default_rng([seed, 8])  # its own generator: without the options, nothing changes
    size = (config.mapping.crop_size, config.mapping.crop_size)
    corners = query.box.corners()
    keypoints, descriptors, assignments, Ks, offsets = [], [], [], [], [0]
    for i in range(len(query)):
        box = jittered_box(object_crop_box(query.K[i], query.T_cam_obj[i], query.box), rng, config)
        image, depth = query.load_image(i), depths[i]
        if config.occluder_prob and degrade.random() < config.occluder_prob:
            tight = geometry.box_from_projection(query.K[i], query.T_cam_obj[i], corners)
            image, depth = occlude(image, depth, tight, degrade.uniform(*config.occluder_cover), degrade)
        if config.jpeg_quality is not None:
            image = jpeg_round_trip(
                image, int(degrade.integers(config.jpeg_quality[0], config.jpeg_quality[1] + 1))
            )
        crop, K_crop, _ = geometry.crop(image, query.K[i], box, size)
        features = extractor(crop)
        visible = visible_points(
            bundle.points3d, query.K[i], query.T_cam_obj[i], depth, config.depth_tolerance
        )
        projections, _ = geometry.project(K_crop, query.T_cam_obj[i], bundle.points3d)
        assignments.append(
            assign_ground_truth(features.keypoints, projections, visible, config.match_radius_px)
        )
        keypoints.append(features.keypoints)
        descriptors.append(features.descriptors)
        Ks.append(K_crop)
        offsets.append(offsets[-1] + len(features))
    return {
        "points3d": bundle.points3d,
        "point_descriptors": bundle.point_descriptors,
        "track_offsets": bundle.track_offsets,
        "track_descriptors": bundle.track_descriptors.astype(np.float16),
        "query_offsets": np.array(offsets, np.int64),
        "query_keypoints": np.concatenate(keypoints).astype(np.float32),
        "query_descriptors": np.concatenate(descriptors).astype(np.float16),
        "query_assignment": np.concatenate(assignments).astype(np.int32),
        "query_K": np.stack(Ks),
        "query_T_cam_obj": query.T_cam_obj,
        "seed": np.array(seed),
        "kind": np.array(zlib.crc32(obj.name.encode())),
    }


def generate(
    out_dir: Path | str,
    split: str,
    count: int,
    config: TrainingDataConfig = TrainingDataConfig(),
    shard: tuple[int, int] = (0, 1),
    keep_images: bool = False,
) -> list[Path]:
    """Write out_dir/split/NNNNNN.npz for objects [0, count) of the split (this shard's share); resumable."""
    out = Path(out_dir) / split
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for index in tqdm(range(shard[0], count, shard[1]), desc=f"{split} objects", unit="obj"):
        path = out / f"{index:06d}.npz"
        if not path.exists():
            work = out / f"{index:06d}.render"
            arrays = make_training_object(object_seed(split, index), work, config)
            if arrays["points3d"].shape[0] == 0:
                continue  # a textureless view set can triangulate nothing: not a sample
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez(tmp, **arrays)
            tmp.replace(path)
            if not keep_images:
                shutil.rmtree(work, ignore_errors=True)
        written.append(path)
    return written


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description="Render and map synthetic objects: GATs training data")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", choices=sorted(SPLIT_SEEDS), default="train")
    p.add_argument("--count", type=int, required=True)
    p.add_argument(
        "--shard", default="0/1", help="i/n: objects i, i+n, ... (run shards in parallel processes)"
    )
    p.add_argument("--n-query", type=int, default=TrainingDataConfig.n_query, help="query views per object")
    p.add_argument("--keep-images", action="store_true", help="keep the rendered scan/query folders")
    p.add_argument(
        "--query-object-px", type=float, nargs=2, metavar=("LO", "HI"), help="real-sized queries (px)"
    )
    p.add_argument("--jpeg-quality", type=int, nargs=2, metavar=("LO", "HI"))
    p.add_argument("--occluder-prob", type=float, default=0.0)
    args = p.parse_args()
    i, n = (int(v) for v in args.shard.split("/"))
    config = TrainingDataConfig(
        n_query=args.n_query,
        query_object_px=tuple(args.query_object_px) if args.query_object_px else None,
        jpeg_quality=tuple(args.jpeg_quality) if args.jpeg_quality else None,
        occluder_prob=args.occluder_prob,
    )
    generate(args.out, args.split, args.count, config, (i, n), args.keep_images)


if __name__ == "__main__":
    main()
