"""K-Means + NN (the paper's ablation): each track clustered into a few centres,
matched at the point level."""

from __future__ import annotations

import numpy as np
import torch

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.localization.matchers.base import Correspondences, PerBundleCache


class KMeansNNMatcher:
    """The paper's ablation: each track's descriptors clustered into up to k centres; a query keypoint matches
    the point of its nearest centre, mutual at the point level (a point's similarity is its best centre's)."""

    def __init__(self, k: int = 3, iterations: int = 10):
        self.k, self.iterations = k, iterations
        self.centres = PerBundleCache(self.cluster)

    def cluster(self, bundle: Bundle) -> tuple[torch.Tensor, torch.Tensor]:
        centres, owners = [], []
        for p in range(len(bundle.points3d)):
            desc = bundle.track_descriptors[bundle.track_offsets[p] : bundle.track_offsets[p + 1]]
            if len(desc) > self.k:  # short tracks are their own centres
                desc = spherical_kmeans(desc, self.k, self.iterations)
            centres.append(desc)
            owners.append(np.full(len(desc), p))
        return torch.from_numpy(np.concatenate(centres).astype(np.float32)), torch.from_numpy(
            np.concatenate(owners)
        )

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        centres, owners = self.centres(bundle)
        if len(query) == 0 or len(centres) == 0:
            return Correspondences.empty()
        sim = torch.from_numpy(query.descriptors).float() @ centres.T
        score, best_centre = sim.max(1)
        best_point = owners[best_centre]
        # each point's best keypoint: the best keypoint of its best centre
        centre_score, centre_query = sim.max(0)
        point_score = torch.full((len(bundle.points3d),), -2.0).scatter_reduce(
            0, owners, centre_score, "amax"
        )
        top = centre_score == point_score[owners]
        point_query = torch.full((len(bundle.points3d),), -1, dtype=torch.long)
        point_query[owners[top]] = centre_query[top]
        keep = point_query[best_point] == torch.arange(len(sim))
        return Correspondences(
            torch.nonzero(keep).squeeze(1).numpy(), best_point[keep].numpy(), score[keep].numpy()
        )


def spherical_kmeans(desc: np.ndarray, k: int, iterations: int) -> np.ndarray:
    """k unit centres of unit descriptors, started from evenly spaced members (deterministic)."""
    centres = desc[np.linspace(0, len(desc) - 1, k).round().astype(int)].astype(np.float64)
    for _ in range(iterations):
        label = (desc @ centres.T).argmax(1)
        for c in range(k):
            if (label == c).any():
                centres[c] = desc[label == c].mean(0)
        centres /= np.maximum(np.linalg.norm(centres, axis=1, keepdims=True), 1e-12)
    return centres
