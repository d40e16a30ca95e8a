"""The learned GATs matcher (and its no-aggregation ablation) with the weights shipped in onepose/weights."""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import torch

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.localization.matchers.base import Correspondences, PerBundleCache
from onepose.models.gats import (
    WEIGHTS_DIR,
    GATs,
    dual_softmax_matches,
    load_model,
    sample_leaves,
)


@lru_cache(maxsize=8)
def shipped_model(path: Path) -> GATs:
    return load_model(path)


class GATsMatcher:
    """Learned 2D-3D matching; the bundle's leaves (sampled track descriptors)
    are gathered once per bundle."""

    def __init__(self, weights: Path | str, match_threshold: float | None = None):
        self.model = shipped_model(Path(weights))
        self.threshold = self.model.config.match_threshold if match_threshold is None else match_threshold
        self.inputs = PerBundleCache(self.map_inputs)

    @torch.no_grad()
    def map_inputs(self, bundle: Bundle) -> tuple:
        leaves, mask = sample_leaves(
            bundle.track_offsets, bundle.track_descriptors, self.model.config.num_leaves
        )
        inputs = (
            torch.from_numpy(bundle.point_descriptors)[None],
            torch.from_numpy(leaves)[None],
            torch.from_numpy(mask)[None],
        )
        return inputs, self.model.encode_map(*inputs)

    @torch.no_grad()
    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        if len(query) == 0 or len(bundle.points3d) == 0:
            return Correspondences.empty()
        inputs, encoded_map = self.inputs(bundle)
        similarity = self.model.similarity(
            torch.from_numpy(query.descriptors).float()[None], *inputs, encoded_map=encoded_map
        )
        matches, scores = dual_softmax_matches(similarity[0], self.threshold)
        return Correspondences(matches[:, 0], matches[:, 1], scores)


def shipped_gats(variant: str) -> Callable[[str], GATsMatcher]:
    """Factory of a matcher with weights shipped in onepose/weights (trained on XFeat descriptors only)."""

    def factory(feature_name: str) -> GATsMatcher:
        if feature_name != "xfeat":
            raise ValueError(
                f"the shipped {variant} weights are trained on xfeat descriptors, not {feature_name}"
            )
        return GATsMatcher(WEIGHTS_DIR / f"{variant}_xfeat.safetensors")

    return factory
