"""The SfM bundle of one object, stored as safetensors (no pickle) with a checksummed JSON header."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load, save

from onepose.core.sequence import Box3D

BUNDLE_FORMAT = "onepose-bundle"
BUNDLE_VERSION = 2  # 2: view-augmented track descriptors (onepose.mapping.views)


class BundleError(ValueError):
    """A bundle that is corrupt, truncated, of another format or of an unsupported version."""


@dataclass
class Bundle:
    """3D points with their feature tracks, plus the mapping images' features.

    Tracks and per-image keypoints are stored flat with offsets: track of point p is
    track_*[track_offsets[p]:track_offsets[p + 1]], keypoints of image i likewise with image_offsets.
    """

    points3d: np.ndarray  # (P, 3) float32, object frame, metres
    point_descriptors: np.ndarray  # (P, D) float32, L2-normalised mean of the track's descriptors
    track_offsets: np.ndarray  # (P + 1,) int64
    track_images: np.ndarray  # (T,) int32, mapping-image index
    track_keypoints: np.ndarray  # (T,) int32, keypoint index within that image
    track_descriptors: np.ndarray  # (T, D) float32
    # (V, T, D) float16: the track observations described again in each augmented view (turned, smaller)
    # listed in meta["views"]; zero where a view turns the observation out of the crop. V may be 0.
    view_track_descriptors: np.ndarray
    image_offsets: np.ndarray  # (I + 1,) int64
    keypoints: np.ndarray  # (Kp, 2) float32, crop pixels
    descriptors: np.ndarray  # (Kp, D) float16
    keypoint_point3d: np.ndarray  # (Kp,) int32, index into points3d or -1
    image_K: np.ndarray  # (I, 3, 3) intrinsics of the mapping crops
    image_T_cam_obj: np.ndarray  # (I, 4, 4)
    image_global: np.ndarray  # (I, G) float32 retrieval descriptors (VLAD)
    vlad_codebook: np.ndarray  # (C, D) float32
    box_min: np.ndarray  # (3,)
    box_max: np.ndarray  # (3,)
    # name, feature config, crop size, frame ids, mapping stats; read it through the properties below,
    # which are the keys other layers rely on (the on-disk JSON stays as written by the mapping)
    meta: dict = field(default_factory=dict)

    @property
    def box(self) -> Box3D:
        return Box3D(self.box_min.astype(np.float64), self.box_max.astype(np.float64))

    @property
    def feature_settings(self) -> dict[str, Any]:
        """The mapping's `onepose.features.extractors.FeatureConfig` fields:
        queries must be described alike."""
        return self.meta["features"]

    @property
    def feature_name(self) -> str:
        return self.feature_settings["name"]

    @property
    def crop_size(self) -> int:
        """Side of the square mapping crops, pixels: the frame of the stored keypoints."""
        return int(self.meta["crop_size"])

    @property
    def mapping_stats(self) -> dict[str, Any]:
        """JSON-ready counts of the mapping (images, pairs, points, mean track length...)."""
        return self.meta["stats"]

    @property
    def views(self) -> list[dict[str, float]]:
        """The augmented views, in the order of view_track_descriptors: {"roll_deg", "scale"} each."""
        return self.meta.get("views", [])

    @property
    def num_images(self) -> int:
        return len(self.image_offsets) - 1

    def image_slice(self, i: int) -> slice:
        return slice(int(self.image_offsets[i]), int(self.image_offsets[i + 1]))

    def track_lengths(self) -> np.ndarray:
        return np.diff(self.track_offsets)

    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in fields(self) if f.name != "meta")


def _arrays(bundle: Bundle) -> dict[str, np.ndarray]:
    return {f.name: np.ascontiguousarray(getattr(bundle, f.name)) for f in fields(bundle) if f.name != "meta"}


def _checksum(arrays: dict[str, np.ndarray], meta_json: str) -> str:
    h = hashlib.sha256(meta_json.encode())
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(str(arrays[name].dtype).encode() + str(arrays[name].shape).encode())
        h.update(arrays[name].tobytes())
    return h.hexdigest()


def bundle_to_bytes(bundle: Bundle) -> bytes:
    arrays = _arrays(bundle)
    meta_json = json.dumps(bundle.meta, sort_keys=True)
    header = {
        "format": BUNDLE_FORMAT,
        "version": str(BUNDLE_VERSION),
        "meta": meta_json,
        "sha256": _checksum(arrays, meta_json),
    }
    return save(arrays, metadata=header)


def bundle_from_bytes(data: bytes, source: str = "bundle") -> Bundle:
    try:
        arrays = load(data)
        header = _read_header(data)
    except (SafetensorError, ValueError, UnicodeDecodeError) as e:
        raise BundleError(f"{source}: not a readable bundle (corrupt or truncated: {e})") from e
    if header.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{source}: not an {BUNDLE_FORMAT} file")
    if header.get("version") != str(BUNDLE_VERSION):
        raise BundleError(
            f"{source}: unsupported bundle version {header.get('version')!r}, "
            f"this build reads {BUNDLE_VERSION}; map the object again (RemapObject, or onepose map)"
        )
    expected = {f.name for f in fields(Bundle)} - {"meta"}
    if set(arrays) != expected:
        raise BundleError(
            f"{source}: bundle arrays do not match version {BUNDLE_VERSION}: "
            f"missing {sorted(expected - set(arrays))}"
        )
    if _checksum(arrays, header.get("meta", "")) != header.get("sha256"):
        raise BundleError(f"{source}: checksum mismatch, the bundle is corrupt")
    return Bundle(**arrays, meta=json.loads(header["meta"]))


def _read_header(data: bytes) -> dict:
    """safetensors' __metadata__: 8-byte little-endian header length, then JSON."""
    n = int.from_bytes(data[:8], "little")
    if n <= 0 or 8 + n > len(data):
        raise ValueError("header length out of range")
    return json.loads(data[8 : 8 + n]).get("__metadata__", {}) or {}


def save_bundle(bundle: Bundle, path: Path | str) -> Path:
    """Write atomically: a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(bundle_to_bytes(bundle))
    tmp.replace(path)
    return path


def load_bundle(path: Path | str) -> Bundle:
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: bundle file is missing")
    return bundle_from_bytes(path.read_bytes(), str(path))
