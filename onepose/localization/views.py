"""Query-time use of a bundle's augmented views: pick the view a query resembles, match against it.

A view of the bundle is the same bundle (points, tracks, images) with its track descriptors replaced by
the view's (onepose.mapping.views), so every 2D-3D matcher works on it unchanged. The view is the one
in which the query's strongest keypoints find the most confident mutual nearest neighbours among the
mean descriptors of the longest tracks. Measured on turned LM-O queries (the can, 0/90/180 deg), that
count picks the view whose pose has the most PnP inliers about 9 times in 10, where the mean best
similarity (background keypoints resemble every view alike) picks it half the time; 512 keypoints
against 800 points choose as well as all 2048 against all points, at a tenth of the cost.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import torch

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features


def mean_descriptors(track_descriptors: np.ndarray, track_offsets: np.ndarray) -> np.ndarray:
    """(P, D) L2-normalised mean of each track's descriptors (zero rows add nothing)."""
    if len(track_offsets) < 2:
        return np.zeros((0, track_descriptors.shape[1]), np.float32)
    mean = np.add.reduceat(track_descriptors.astype(np.float32), track_offsets[:-1], axis=0)
    return mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)


class BundleViews:
    """The bundle as seen in each of its views (index 0: the scan itself), built on first use, and the
    choice of view for a query."""

    def __init__(
        self,
        bundle: Bundle,
        vote_keypoints: int = 512,
        vote_points: int = 800,
        min_similarity: float = 0.875,
    ):
        self.bundle = bundle
        self.vote_keypoints = vote_keypoints
        self.min_similarity = min_similarity
        self.view_bundles: dict[int, Bundle] = {0: bundle}
        self.lock = threading.Lock()
        means = [bundle.point_descriptors] + [
            mean_descriptors(bundle.view_track_descriptors[v], bundle.track_offsets) for v in range(len(self))
        ]
        self.point_descriptors = np.stack(means).astype(np.float32)  # (V + 1, P, D)
        longest = np.argsort(-bundle.track_lengths(), kind="stable")[:vote_points]
        self.vote_descriptors = torch.from_numpy(self.point_descriptors[:, longest])  # (V + 1, Pv, D)

    def __len__(self) -> int:
        """Number of augmented views (not counting the scan itself)."""
        return len(self.bundle.view_track_descriptors)

    def select(self, query: Features) -> tuple[int, int]:
        """The view with the most confident mutual matches of the query's strongest keypoints
        (0: the scan itself), and that count."""
        if not len(self) or not len(query) or not self.vote_descriptors.shape[1]:
            return 0, 0
        strongest = np.argsort(-query.scores, kind="stable")[: self.vote_keypoints]
        q = torch.from_numpy(query.descriptors[strongest]).float()
        similarity = torch.matmul(q[None], self.vote_descriptors.transpose(1, 2))  # (V + 1, Q, Pv)
        # numpy's argmax along the contiguous axis and torch's amax across the other are several times
        # faster than torch's argmax on this CPU: mutual = a keypoint's best score is its point's maximum
        sim = similarity.numpy()
        best_point = sim.argmax(2)
        best = np.take_along_axis(sim, best_point[..., None], 2)[..., 0]
        mutual = best >= np.take_along_axis(torch.amax(similarity, 1).numpy(), best_point, 1)
        confident = (mutual & (best > self.min_similarity)).sum(1)
        view = int(confident.argmax())
        return view, int(confident[view])

    def view(self, v: int) -> Bundle:
        """The bundle with view v's descriptors; the same object on every call (matchers cache per bundle)."""
        with self.lock:
            if v not in self.view_bundles:
                track = self.bundle.view_track_descriptors[v - 1].astype(np.float32)
                self.view_bundles[v] = replace(
                    self.bundle,
                    track_descriptors=track,
                    point_descriptors=self.point_descriptors[v],
                )
            return self.view_bundles[v]
