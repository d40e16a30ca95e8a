"""A cheap matcher first, and a second one pooled with it only for the frames where its pose is weak.

The pooled matcher (`gats+avg-nn`) is the most accurate per frame at about twice Avg + NN's time; most
frames of an object seen well need no more than Avg + NN. The localizer solves with the first matcher, and
when that pose keeps fewer than `below_inliers` inliers it solves again with the first matcher's
correspondences pooled with the extra matcher's on the same keypoints, and keeps that pose
(`Localizer.solve`).
"""

from __future__ import annotations

from dataclasses import dataclass

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.localization.matchers.base import Correspondences, Matcher2D3D
from onepose.localization.matchers.union import pooled


@dataclass(frozen=True)
class EscalatingMatcher:
    first: Matcher2D3D
    extra: Matcher2D3D
    # estimates with fewer inliers were 3-8 deg off at the median on the synthetic videos, 0.6-1 deg from 30
    # up (TrackerConfig.min_triangulation_inliers)
    below_inliers: int = 30

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        return self.first(query, bundle)

    def escalated(self, query: Features, bundle: Bundle, first: Correspondences) -> Correspondences:
        """The extra matcher's correspondences pooled with the first's, as UnionMatcher([extra, first])
        pools them, without matching the first again."""
        return pooled([self.extra(query, bundle), first], len(bundle.points3d))
