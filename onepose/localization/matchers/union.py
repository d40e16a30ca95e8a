"""Several matchers' correspondences pooled for one PnP.

The learned and the nearest-neighbour matchers find the object on different frames (on LM-O, picking the
better of GATs and Avg + NN per frame by hand would reach 5cm5deg 0.354 where each alone has 0.29), so the
PnP gets both sets and its RANSAC keeps whichever agree with one pose (bench/results/matcher_union).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.localization.matchers.base import Correspondences, Matcher2D3D


def rank_quantiles(scores: np.ndarray) -> np.ndarray:
    """1 for the best score, down to 1/n for the worst: a scale that matchers with unlike scores share."""
    order = np.argsort(-scores, kind="stable")
    quantiles = np.empty(len(scores), np.float32)
    quantiles[order] = 1 - np.arange(len(scores)) / max(len(scores), 1)
    return quantiles


class UnionMatcher:
    """Every matcher's correspondences, each scored by its rank among its own matcher's (the PnP samples in
    score order, PROSAC: the matchers' best matches come first, interleaved). A (keypoint, point) pair that
    several matchers find is kept once, with its best score. A keypoint that the matchers send to different
    points keeps both: RANSAC decides."""

    def __init__(self, matchers: Sequence[Matcher2D3D]):
        self.matchers = list(matchers)

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        return pooled([matcher(query, bundle) for matcher in self.matchers], len(bundle.points3d))


def pooled(found: Sequence[Correspondences], num_points: int) -> Correspondences:
    """Several matchers' correspondences as one set (UnionMatcher), in the order given."""
    keypoints = np.concatenate([c.keypoint_ids for c in found]).astype(np.int64)
    points = np.concatenate([c.point_ids for c in found]).astype(np.int64)
    scores = np.concatenate([rank_quantiles(c.scores) for c in found])
    pairs = keypoints * num_points + points
    by_pair_then_score = np.lexsort((-scores, pairs))
    _, first = np.unique(pairs[by_pair_then_score], return_index=True)
    keep = np.sort(by_pair_then_score[first])  # in the matchers' order
    return Correspondences(keypoints[keep], points[keep], scores[keep])
