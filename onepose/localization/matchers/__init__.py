"""2D-3D matchers: query keypoints -> bundle points, one module per matcher, registered by name here.

New matchers plug in with `register_matcher(name, factory)`; a factory takes the feature name.
"""

from __future__ import annotations

from collections.abc import Callable

from onepose.localization.matchers.avg_nn import AvgNNMatcher
from onepose.localization.matchers.base import (
    Correspondences,
    Matcher2D3D,
    PerBundleCache,
)
from onepose.localization.matchers.escalating import EscalatingMatcher
from onepose.localization.matchers.gats import GATsMatcher, shipped_gats
from onepose.localization.matchers.kmeans_nn import KMeansNNMatcher, spherical_kmeans
from onepose.localization.matchers.two_d_two_d import TwoDTwoDMatcher
from onepose.localization.matchers.union import UnionMatcher

__all__ = [
    "MATCHERS",
    "AvgNNMatcher",
    "Correspondences",
    "EscalatingMatcher",
    "GATsMatcher",
    "KMeansNNMatcher",
    "Matcher2D3D",
    "MatcherFactory",
    "PerBundleCache",
    "TwoDTwoDMatcher",
    "UnionMatcher",
    "load_matcher",
    "register_matcher",
    "spherical_kmeans",
]

MatcherFactory = Callable[[str], Matcher2D3D]  # feature name -> matcher
MATCHERS: dict[str, MatcherFactory] = {
    "avg-nn": lambda feature: AvgNNMatcher(),
    "avg-nn-oneway": lambda feature: AvgNNMatcher(mutual=False, max_matches=512),  # single frames only
    "kmeans-nn": lambda feature: KMeansNNMatcher(),
    "gats": shipped_gats("gats"),
    "avg-attn": shipped_gats(
        "avg-attn"
    ),  # the ablation: same attention layers on mean descriptors, no aggregation
    # both matchers' correspondences into one PnP: the most accurate per frame, at GATs' time + Avg + NN's
    "gats+avg-nn": lambda feature: UnionMatcher([shipped_gats("gats")(feature), AvgNNMatcher()]),
    # Avg + NN, and GATs pooled with it (gats+avg-nn) for the frames where Avg + NN's pose is weak
    "avg-nn>gats+avg-nn": lambda feature: EscalatingMatcher(AvgNNMatcher(), shipped_gats("gats")(feature)),
    "2d2d-interval": lambda feature: TwoDTwoDMatcher(feature, "interval"),
    "2d2d-retrieval": lambda feature: TwoDTwoDMatcher(feature, "retrieval"),
}


def register_matcher(name: str, factory: MatcherFactory) -> None:
    MATCHERS[name] = factory


def load_matcher(name: str, feature_name: str) -> Matcher2D3D:
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; available: {sorted(MATCHERS)}")
    return MATCHERS[name](feature_name)
