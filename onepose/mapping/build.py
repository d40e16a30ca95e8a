"""Offline mapping: posed scan -> object crops -> features -> pairs -> verified matches -> bundle."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.geometry import object_crop_box
from onepose.core.sequence import Box3D, PosedSequence
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.features.matching import (
    PairMatcher,
    PairMatcherConfig,
    default_pair_matcher,
)
from onepose.features.retrieval import vlad, vlad_codebook
from onepose.mapping.pairs import pairs_from_poses
from onepose.mapping.triangulation import (
    TriangulationConfig,
    build_tracks,
    epipolar_distance,
    fundamental_from_poses,
    triangulate_tracks,
)
from onepose.mapping.views import ViewAugmentation, describe_views, rotation_views


@dataclass(frozen=True)
class MappingConfig:
    features: FeatureConfig = FeatureConfig()
    pair_matcher: PairMatcherConfig | None = None  # None: mapping_pair_matcher(feature)
    crop_size: int = 512
    num_neighbors: int = 10
    min_rotation_deg: float = 10.0
    max_rotation_deg: float = 75.0
    # Epipolar threshold: crop pixels (keypoint noise) plus original pixels (pose noise), which scale with
    # the crop's upsampling: LM-O objects of 30-100 px become 512 px crops.
    epipolar_crop_px: float = 4.0
    epipolar_image_px: float = 1.5
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    max_points: int = 2500
    merge_distance_m: float = 0.001
    retrieval_clusters: int = 32
    # every track also described turned in the image (and smaller): queries seen that way match with one
    # extraction. None: the feature's default (DEFAULT_VIEWS where the extractor can describe given
    # positions, none otherwise); () maps without views.
    views: tuple[ViewAugmentation, ...] | None = None


Progress = Callable[[str, float], None]  # (stage, fraction of the whole mapping in [0, 1])
# share of the total time each stage takes, to turn per-stage progress into one fraction
_STAGES = {
    "features": (0.0, 0.25),
    "matching": (0.25, 0.75),
    "triangulation": (0.75, 0.85),
    "views": (0.85, 1.0),
}


def _report(progress: Progress | None, stage: str, done: int, total: int) -> None:
    if progress is not None:
        lo, hi = _STAGES[stage]
        progress(stage, lo + (hi - lo) * done / max(total, 1))


DEFAULT_VIEWS = rotation_views(45.0)


def mapping_pair_matcher(feature_name: str) -> PairMatcherConfig:
    """Mutual nearest neighbours for XFeat: on LM-O it maps better than LighterGlue (5cm5deg 0.265 vs 0.230,
    bench/results/lmo-nn-mapping vs lmo) at half the time, since the known epipolar geometry already
    rejects what LighterGlue's context would; the feature's own pairing otherwise."""
    return PairMatcherConfig("nn") if feature_name == "xfeat" else default_pair_matcher(feature_name)


def mapping_views(config: MappingConfig) -> tuple[ViewAugmentation, ...]:
    if config.views is not None:
        return config.views
    return DEFAULT_VIEWS if hasattr(load_extractor(config.features), "describe") else ()


@dataclass
class MappingImage:
    crop_K: np.ndarray
    T_cam_obj: np.ndarray
    scale: float  # crop pixels per original pixel
    features: Features


def mapping_crop(seq: PosedSequence, i: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(crop, its K, crop-from-image affine) of mapping image i: the square around the projected box."""
    box2d = object_crop_box(seq.K[i], seq.T_cam_obj[i], seq.box)
    return geometry.crop(seq.load_image(i), seq.K[i], box2d, (size, size))


def extract_mapping_images(
    seq: PosedSequence, config: MappingConfig, progress: Progress | None = None
) -> list[MappingImage]:
    extractor = load_extractor(config.features)
    # e.g. the ONNX export, before the first crop: else it runs beside the first crops, which run on torch
    extractor.prepare(config.crop_size, config.crop_size)
    images = []
    for i in tqdm(range(len(seq)), desc="features", unit="img", leave=False):
        _report(progress, "features", i, len(seq))
        crop, K_crop, A = mapping_crop(seq, i, config.crop_size)
        images.append(MappingImage(K_crop, seq.T_cam_obj[i], float(A[0, 0]), extractor(crop)))
    return images


def describe_track_views(
    seq: PosedSequence,
    observations: tuple[np.ndarray, np.ndarray],
    config: MappingConfig,
    progress: Progress | None = None,
) -> np.ndarray:
    """(V, T, D) descriptors of the track observations in config.views (see onepose.mapping.views)."""
    extractor = load_extractor(config.features)
    views = mapping_views(config)
    if not views:
        return np.zeros((0, len(observations[0]), extractor.descriptor_dim), np.float16)
    if not hasattr(extractor, "describe"):
        raise ValueError(
            f"view augmentation needs an extractor that describes given positions; {config.features.name} "
            "does not: map it with views=()"
        )

    def crop(i: int) -> np.ndarray:
        _report(progress, "views", i, len(seq))
        return mapping_crop(seq, i, config.crop_size)[0]

    return describe_views(crop, len(seq), observations, views, extractor)


def match_pairs(
    images: list[MappingImage],
    pairs: list[tuple[int, int]],
    config: MappingConfig,
    progress: Progress | None = None,
) -> dict[tuple[int, int], np.ndarray]:
    """Matches of each pair that agree with the known epipolar geometry."""
    matcher = PairMatcher(
        config.pair_matcher or mapping_pair_matcher(config.features.name), config.features.name
    )
    verified = {}
    for n, (i, j) in enumerate(tqdm(pairs, desc="matching", unit="pair", leave=False)):
        _report(progress, "matching", n, len(pairs))
        a, b = images[i], images[j]
        matches, _ = matcher(a.features, b.features)
        if len(matches) == 0:
            continue
        F = fundamental_from_poses(a.crop_K, a.T_cam_obj, b.crop_K, b.T_cam_obj)
        dist = epipolar_distance(F, a.features.keypoints[matches[:, 0]], b.features.keypoints[matches[:, 1]])
        threshold = config.epipolar_crop_px + config.epipolar_image_px * max(a.scale, b.scale)
        keep = matches[dist < threshold]
        if len(keep):
            verified[(i, j)] = keep
    return verified


def select_points(
    xyz: np.ndarray, tracks: list[np.ndarray], errors: np.ndarray, box: Box3D, config: MappingConfig
) -> np.ndarray:
    """Indices of points inside the box, merged within merge_distance_m, capped by track length."""
    inside = np.flatnonzero(box.contains(xyz))
    lengths = np.array([len(tracks[p]) for p in inside])
    order = inside[np.lexsort((errors[inside], -lengths))]  # long, accurate tracks first
    keep: list[int] = []
    if len(order):
        tree = cKDTree(xyz[order])
        taken = np.zeros(len(order), bool)
        for n in range(len(order)):
            if taken[n]:
                continue
            near = tree.query_ball_point(xyz[order[n]], config.merge_distance_m)
            taken[near] = True  # near-duplicates fold into the longer track
            keep.append(int(order[n]))
    keep_arr = np.array(keep, np.int64)
    if len(keep_arr) > config.max_points:
        lengths = np.array([len(tracks[p]) for p in keep_arr])
        # the smallest track-length threshold that leaves at most max_points; ties broken by error order
        threshold = next(
            (t for t in range(2, lengths.max() + 1) if (lengths >= t).sum() <= config.max_points),
            lengths.max(),
        )
        keep_arr = keep_arr[lengths >= threshold][: config.max_points]
    return keep_arr


def build_bundle(
    seq: PosedSequence, config: MappingConfig = MappingConfig(), progress: Progress | None = None
) -> Bundle:
    images = extract_mapping_images(seq, config, progress)
    pairs = pairs_from_poses(
        seq.T_cam_obj, config.num_neighbors, config.min_rotation_deg, config.max_rotation_deg
    )
    verified = match_pairs(images, pairs, config, progress)
    _report(progress, "triangulation", 0, 1)
    keypoints = [im.features.keypoints for im in images]
    tracks = build_tracks([len(k) for k in keypoints], verified)
    K = np.stack([im.crop_K for im in images])
    T = np.stack([im.T_cam_obj for im in images])
    sizes = [(config.crop_size, config.crop_size)] * len(images)
    tri = triangulate_tracks(tracks, keypoints, K, T, sizes, config.triangulation)
    selected = select_points(tri.xyz, tri.tracks, tri.reprojection_error, seq.box, config)
    point_tracks = [tri.tracks[p] for p in selected]

    image_offsets = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])]).astype(np.int64)
    all_desc = np.concatenate([im.features.descriptors for im in images]).astype(np.float32)
    keypoint_point3d = np.full(len(all_desc), -1, np.int32)
    track_images, track_keypoints = [], []
    for p, track in enumerate(point_tracks):
        keypoint_point3d[image_offsets[track[:, 0]] + track[:, 1]] = p
        track_images.append(track[:, 0])
        track_keypoints.append(track[:, 1])
    track_images = np.concatenate(track_images).astype(np.int32) if point_tracks else np.zeros(0, np.int32)
    track_keypoints = (
        np.concatenate(track_keypoints).astype(np.int32) if point_tracks else np.zeros(0, np.int32)
    )
    track_offsets = np.concatenate([[0], np.cumsum([len(t) for t in point_tracks])]).astype(np.int64)
    track_desc = (
        all_desc[image_offsets[track_images] + track_keypoints]
        if len(track_images)
        else np.zeros((0, all_desc.shape[1]), np.float32)
    )
    mean_desc = (
        np.add.reduceat(track_desc, track_offsets[:-1], axis=0)
        if point_tracks
        else np.zeros((0, all_desc.shape[1]), np.float32)
    )
    mean_desc /= np.maximum(np.linalg.norm(mean_desc, axis=1, keepdims=True), 1e-12)
    all_keypoints = np.concatenate(keypoints).astype(np.float32)
    view_desc = describe_track_views(
        seq, (track_images, all_keypoints[image_offsets[track_images] + track_keypoints]), config, progress
    )

    codebook = vlad_codebook(all_desc, config.retrieval_clusters)
    image_global = np.stack([vlad(im.features.descriptors, codebook) for im in images])
    lengths = np.diff(track_offsets)
    stats = {
        "images": len(images),
        "pairs": len(pairs),
        "verified_pairs": len(verified),
        "verified_matches": int(sum(len(m) for m in verified.values())),
        "tracks": len(tracks),
        "triangulated": len(tri.xyz),
        "points": len(selected),
        "mean_track_length": float(lengths.mean()) if len(lengths) else 0.0,
        "mean_reprojection_px": float(tri.reprojection_error[selected].mean()) if len(selected) else None,
    }
    meta = {
        "name": seq.name,
        "features": asdict(config.features),
        "crop_size": config.crop_size,
        "views": [asdict(v) for v in mapping_views(config)],
        "frame_ids": list(seq.frame_ids),
        "diameter": seq.diameter,
        # "object units" for scans registered without a metric scale (onepose.registration)
        "units": seq.extra.get("units", "metres"),
        "stats": stats,
    }
    return Bundle(
        points3d=tri.xyz[selected].astype(np.float32).reshape(-1, 3),
        point_descriptors=mean_desc.astype(np.float32),
        track_offsets=track_offsets,
        track_images=track_images,
        track_keypoints=track_keypoints,
        track_descriptors=track_desc.astype(np.float32),
        view_track_descriptors=view_desc,
        image_offsets=image_offsets,
        keypoints=all_keypoints,
        descriptors=all_desc.astype(np.float16),
        keypoint_point3d=keypoint_point3d,
        image_K=K,
        image_T_cam_obj=T,
        image_global=image_global,
        vlad_codebook=codebook,
        box_min=seq.box.min.astype(np.float64),
        box_max=seq.box.max.astype(np.float64),
        meta=meta,
    )
