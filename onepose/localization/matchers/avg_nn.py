"""Avg + NN: nearest neighbours between query descriptors and the points' mean track descriptors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.features.matching import mutual_nn, nearest_neighbours
from onepose.localization.matchers.base import Correspondences


@dataclass(frozen=True)
class AvgNNMatcher:
    """Mutual nearest neighbours between query descriptors and the points' mean track descriptors; or, with
    `mutual` off, every keypoint's nearest point (one-way), the `max_matches` most similar of them.

    The mutual check drops a right match whenever another keypoint resembles its point more: on an object
    crop most keypoints lie on the background, and on LM-O one-way matches into the PnP, which samples them
    in similarity order, find more poses (bench/results/matcher_union). Not for a stream's estimator: the
    extra matches give wrong poses more inliers, and the tracker trusts inliers
    (bench/results/track_matchers)."""

    min_similarity: float | None = None
    mutual: bool = True
    max_matches: int | None = None  # one-way only: the most similar, so the PnP's cost stays bounded

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        if self.mutual:
            matches, scores = mutual_nn(query.descriptors, bundle.point_descriptors, self.min_similarity)
            return Correspondences(matches[:, 0], matches[:, 1], scores)
        if len(query) == 0 or len(bundle.point_descriptors) == 0:
            return Correspondences.empty()
        nn = nearest_neighbours(query.descriptors, bundle.point_descriptors)
        points, scores = nn.index, nn.score
        keep = np.arange(len(points))
        if self.min_similarity is not None:
            keep = keep[scores > self.min_similarity]
        if self.max_matches is not None and len(keep) > self.max_matches:
            keep = np.sort(keep[np.argsort(-scores[keep], kind="stable")[: self.max_matches]])
        return Correspondences(keep.astype(np.int64), points[keep].astype(np.int64), scores[keep])
