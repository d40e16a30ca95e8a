"""Avg + NN: mutual nearest neighbours between query descriptors and the points' mean track descriptors."""

from __future__ import annotations

from dataclasses import dataclass

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.features.matching import mutual_nn
from onepose.localization.matchers.base import Correspondences


@dataclass(frozen=True)
class AvgNNMatcher:
    """Mutual nearest neighbours between query descriptors and the points' mean track descriptors."""

    min_similarity: float | None = None

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        matches, scores = mutual_nn(query.descriptors, bundle.point_descriptors, self.min_similarity)
        return Correspondences(matches[:, 0], matches[:, 1], scores)
