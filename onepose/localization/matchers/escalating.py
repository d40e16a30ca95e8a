"""A cheap matcher first, a stronger one only for the frames where its pose is weak.

The pooled matcher (`gats+avg-nn`) is the most accurate per frame at about twice Avg + NN's time; most
frames of an object seen well need no more than Avg + NN. The localizer solves with the first matcher, and
when that pose keeps fewer than `below_inliers` inliers it matches and solves the same keypoints again with
the fallback and keeps that pose (`Localizer.solve`).
"""

from __future__ import annotations

from dataclasses import dataclass

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.localization.matchers.base import Correspondences, Matcher2D3D


@dataclass(frozen=True)
class EscalatingMatcher:
    first: Matcher2D3D
    fallback: Matcher2D3D
    # estimates with fewer inliers were 3-8 deg off at the median on the synthetic videos, 0.6-1 deg from 30
    # up (TrackerConfig.min_triangulation_inliers)
    below_inliers: int = 30

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        return self.first(query, bundle)
