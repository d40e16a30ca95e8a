"""Map-time view augmentation: every track described again as the object would look turned in the image
and smaller, so a query seen that way matches without a second feature extraction.

Each view turns the mapping crop about its centre by `roll_deg` and, for scale < 1, blurs it by a
round trip through a crop `scale` times smaller (a small object upsampled into the query crop). The
descriptors are computed at the exact turned positions of every track observation, so views share the
map's tracks and 3D points; only the descriptors differ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from onepose.features.extractors import DescribingExtractor


@dataclass(frozen=True)
class ViewAugmentation:
    roll_deg: float  # counter-clockwise as displayed (y down)
    scale: float = 1.0  # object size in the query crop's source pixels, relative to the scan


def rotation_views(step_deg: float = 45.0, scales: Sequence[float] = (1.0,)) -> tuple[ViewAugmentation, ...]:
    """Every turn of `step_deg` at every scale, except the mapping view itself (roll 0, scale 1)."""
    rolls = np.arange(0.0, 360.0, step_deg)
    return tuple(
        ViewAugmentation(float(r), float(s)) for s in scales for r in rolls if not (r == 0 and s == 1)
    )


def roll_affine(roll_deg: float, size: int) -> np.ndarray:
    """2x3 affine turning a size x size crop by roll_deg about its centre (pixel centres at integers)."""
    c = (size - 1) / 2
    return cv2.getRotationMatrix2D((c, c), roll_deg, 1.0)


def view_image(crop: np.ndarray, view: ViewAugmentation) -> tuple[np.ndarray, np.ndarray]:
    """The crop as seen in `view`, and the 2x3 affine from crop pixels to its pixels."""
    size = crop.shape[0]
    A = roll_affine(view.roll_deg, size)
    image = crop
    if view.roll_deg % 360:
        image = cv2.warpAffine(crop, A, (size, size), flags=cv2.INTER_LINEAR, borderValue=0)
    if view.scale < 1:
        small = max(8, round(size * view.scale))
        image = cv2.resize(image, (small, small), interpolation=cv2.INTER_AREA)
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    return image, A


def describe_views(
    crops: Callable[[int], np.ndarray],
    num_images: int,
    observations: tuple[np.ndarray, np.ndarray],
    views: Sequence[ViewAugmentation],
    extractor: DescribingExtractor,
) -> np.ndarray:
    """(V, T, D) float16 descriptors of the T track observations (image index, crop position) in every
    view; observations turned out of the crop are zero (they add nothing to a mean and match nothing)."""
    obs_images, obs_xy = observations
    out = np.zeros((len(views), len(obs_images), extractor.descriptor_dim), np.float16)
    for i in range(num_images):
        rows = np.flatnonzero(obs_images == i)
        if not len(rows):
            continue
        crop = crops(i)
        size = crop.shape[0]
        for v, view in enumerate(views):
            image, A = view_image(crop, view)
            xy = obs_xy[rows] @ A[:, :2].T + A[:, 2]
            inside = np.all((xy >= 0) & (xy <= size - 1), axis=1)
            if inside.any():
                out[v, rows[inside]] = extractor.describe(image, xy[inside])
    return out
