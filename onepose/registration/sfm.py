"""Camera poses of an unposed scan by structure from motion (pycolmap: features, matching, mapping).

Features are COLMAP's SIFT (the default: it reconstructs these scans more accurately and faster, see
bench/results/sfm_features) or the project's extractor (XFeat with LighterGlue) imported into COLMAP's
database and verified by it. Pairs are every image with its sequential neighbours (scans are videos) plus its
most similar images by retrieval (VLAD over the descriptors), which closes the loop of an orbit; small scans
match exhaustively. Poses come back in the reconstruction's own frame and units.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from onepose.core.sequence import DataError, read_image
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.features.matching import PairMatcher, default_pair_matcher
from onepose.features.retrieval import vlad, vlad_codebook

log = logging.getLogger("onepose.registration")


@dataclass(frozen=True)
class SfMConfig:
    max_image_side: int = 1024  # SIFT runs on images resized to this
    features: str = "sift"  # COLMAP's SIFT, or the project's extractor by name (xfeat, aliked-n16), imported
    max_features: int = 4096
    sequential_overlap: int = 8  # each image is matched with the next ones
    retrieval_neighbors: int = 8  # and with its most similar others (loop closures)
    exhaustive_below: int = 40  # scans this small match every pair
    min_registered_share: float = 0.5  # a model registering fewer of the frames fails the scan
    num_threads: int = 2
    seed: int = 0


@dataclass
class SfMResult:
    """The largest model: cameras of the registered images, the sparse points, and what was left out."""

    T_cam_world: np.ndarray  # (N, 4, 4); NaN for images the model did not register
    K: np.ndarray  # (N, 3, 3) pinhole intrinsics (given, or refined when estimated)
    registered: np.ndarray  # (N,) bool
    points: np.ndarray  # (P, 3) world points
    point_errors: np.ndarray  # (P,) mean reprojection error, pixels
    point_track_lengths: np.ndarray  # (P,)
    num_models: int  # models the mapper split the scan into (the largest is kept)
    mean_reprojection_px: float


def image_pairs(names: list[str], global_descriptors: np.ndarray, config: SfMConfig) -> list[tuple[int, int]]:
    """Sequential neighbours plus retrieval neighbours; every pair when the scan is small."""
    n = len(names)
    if n <= config.exhaustive_below:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + config.sequential_overlap))}
    similarity = global_descriptors @ global_descriptors.T
    np.fill_diagonal(similarity, -np.inf)
    for i in range(n):
        for j in np.argsort(-similarity[i])[: config.retrieval_neighbors]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _reader_options(K: np.ndarray | None) -> pycolmap.ImageReaderOptions:
    reader = pycolmap.ImageReaderOptions()
    if K is None:
        # focal from COLMAP's prior, refined by bundle adjustment; pinhole, as the rest of the pipeline takes
        reader.camera_model = "SIMPLE_PINHOLE"
    else:
        reader.camera_model = "PINHOLE"
        # COLMAP puts pixel centres at half-integers, OpenCV (and this project) at integers
        params = (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        reader.camera_params = ",".join(str(float(v)) for v in params)
    return reader


def shared_intrinsics(K: np.ndarray | None) -> np.ndarray | None:
    """The one camera of a scan: every frame's K must agree within 1 % (scans are taken by one camera)."""
    if K is None:
        return None
    median = np.median(K, axis=0)
    spread = np.abs(K - median).max(axis=0)
    if spread[0, 0] > 0.01 * median[0, 0] or spread[1, 1] > 0.01 * median[1, 1]:
        raise DataError("unposed scan: the frames' intrinsics differ; send frames of one camera and zoom")
    return median


def reconstruct(
    image_paths: list[Path],
    K: np.ndarray | None,
    config: SfMConfig = SfMConfig(),
    work_dir: Path | None = None,
) -> SfMResult:
    """Incremental SfM of images that share one camera (K (N, 3, 3) given, or None: estimated)."""
    pycolmap.logging.minloglevel = max(pycolmap.logging.minloglevel, 1)  # its per-image INFO lines: no
    image_paths = [Path(p).resolve() for p in image_paths]
    root = image_paths[0].parent
    if any(p.parent != root for p in image_paths):
        raise DataError("unposed scan: images must lie in one folder")
    names = [p.name for p in image_paths]
    camera = shared_intrinsics(K)
    with tempfile.TemporaryDirectory(dir=work_dir, prefix="sfm-") as tmp:
        database = Path(tmp) / "database.db"
        pair_list = Path(tmp) / "pairs.txt"
        if config.features == "sift":
            descriptors = _colmap_sift(database, root, names, camera, config)
            pairs = _pairs_file(pair_list, names, descriptors, config)
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = config.num_threads
            pycolmap.match_image_pairs(
                database,
                matching_options=matching,
                pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_list)),
                device=pycolmap.Device.cpu,
            )
        else:
            features = _imported_features(database, root, names, camera, config)
            pairs = _pairs_file(pair_list, names, [f.descriptors for f in features], config)
            _imported_matches(database, names, features, pairs, config)
            pycolmap.verify_matches(database, pair_list)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = config.num_threads
        options.random_seed = config.seed
        options.extract_colors = False
        known = camera is not None
        options.ba_refine_focal_length = not known
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        models = pycolmap.incremental_mapping(database, root, Path(tmp) / "models", options)
    if not models:
        raise DataError(
            "structure from motion registered no frames: too little texture or parallax, or the frames do "
            "not overlap"
        )
    model = max(models.values(), key=lambda m: m.num_reg_images())
    return _result(model, names, len(models))


def _colmap_sift(
    database: Path, root: Path, names: list[str], camera: np.ndarray | None, config: SfMConfig
) -> list[np.ndarray]:
    """COLMAP's SIFT into the database; returns each image's descriptors (for retrieval)."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = config.num_threads
    extraction.max_image_size = config.max_image_side
    extraction.sift.max_num_features = config.max_features
    pycolmap.extract_features(
        database,
        root,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=_reader_options(camera),
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        return [np.asarray(db.read_descriptors(ids[name]).data, np.float32) for name in names]
    finally:
        db.close()


def _imported_features(
    database: Path, root: Path, names: list[str], camera: np.ndarray | None, config: SfMConfig
) -> list[Features]:
    """The project's extractor (XFeat, ALIKED) on every image, its keypoints written into the database."""
    pycolmap.Database.open(database).close()  # import_images needs the file
    pycolmap.import_images(database, root, pycolmap.CameraMode.SINGLE, names, _reader_options(camera))
    extractor = load_extractor(FeatureConfig(config.features, max_keypoints=config.max_features))
    features = []
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for name in names:
            f = extractor(read_image(root / name))
            # COLMAP puts pixel centres at half-integers
            db.write_keypoints(ids[name], (f.keypoints + 0.5).astype(np.float32))
            features.append(f)
    finally:
        db.close()
    return features


def _imported_matches(
    database: Path,
    names: list[str],
    features: list[Features],
    pairs: list[tuple[int, int]],
    config: SfMConfig,
) -> None:
    matcher = PairMatcher(default_pair_matcher(config.features), config.features)
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for i, j in pairs:
            matches, _ = matcher(features[i], features[j])
            if len(matches):
                db.write_matches(ids[names[i]], ids[names[j]], matches.astype(np.uint32))
    finally:
        db.close()


def _pairs_file(path: Path, names: list[str], descriptors: list[np.ndarray], config: SfMConfig) -> list:
    """Image pairs (see image_pairs) from retrieval over the images' descriptors, written as COLMAP's list."""
    if any(len(d) == 0 for d in descriptors):
        empty = [names[i] for i, d in enumerate(descriptors) if len(d) == 0]
        log.warning("no features in %d images (%s...)", len(empty), empty[0])
    dim = next((d.shape[1] for d in descriptors if len(d)), 128)
    codebook = vlad_codebook(np.concatenate([d for d in descriptors if len(d)] or [np.zeros((1, dim))]))
    pairs = image_pairs(names, np.stack([vlad(d, codebook) for d in descriptors]), config)
    path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    return pairs


def _result(model: pycolmap.Reconstruction, names: list[str], num_models: int) -> SfMResult:
    index = {name: i for i, name in enumerate(names)}
    n = len(names)
    T = np.full((n, 4, 4), np.nan)
    K = np.zeros((n, 3, 3))
    registered = np.zeros(n, bool)
    for image in model.images.values():
        if not image.has_pose:
            continue
        i = index[image.name]
        T[i] = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
        registered[i] = True
    camera = next(iter(model.cameras.values()))
    K[:] = camera.calibration_matrix()
    K[:, :2, 2] -= 0.5  # back to pixel centres at integers
    points = model.points3D.values()
    xyz = np.array([p.xyz for p in points], np.float64).reshape(-1, 3)
    errors = np.array([p.error for p in points], np.float64)
    lengths = np.array([p.track.length() for p in points], np.int64)
    return SfMResult(
        T_cam_world=T,
        K=K,
        registered=registered,
        points=xyz,
        point_errors=errors,
        point_track_lengths=lengths,
        num_models=num_models,
        mean_reprojection_px=float(errors.mean()) if len(errors) else float("nan"),
    )
