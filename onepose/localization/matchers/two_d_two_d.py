"""The hloc-style 2D-2D baseline: matches against a few mapping images, lifted to their 3D points."""

from __future__ import annotations

import numpy as np

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features
from onepose.features.matching import PairMatcher, default_pair_matcher
from onepose.features.retrieval import retrieve, vlad
from onepose.localization.matchers.base import Correspondences


class TwoDTwoDMatcher:
    """hloc-style baseline: 2D-2D matching against a few mapping images, lifted to their 3D points.

    references="interval" takes images at equal intervals of the mapping sequence (the paper's baseline);
    references="retrieval" takes the most similar images by VLAD of the local features (a fairer one).
    """

    def __init__(self, feature_name: str, references: str = "interval", num_references: int = 5):
        if references not in ("interval", "retrieval"):
            raise ValueError(f"unknown reference selection {references!r}")
        self.pair_matcher = PairMatcher(default_pair_matcher(feature_name), feature_name)
        self.references = references
        self.num_references = num_references

    def select_references(self, query: Features, bundle: Bundle) -> np.ndarray:
        n = bundle.num_images
        if self.references == "interval":
            return np.unique(np.linspace(0, n - 1, min(self.num_references, n)).round().astype(int))
        return retrieve(
            vlad(query.descriptors, bundle.vlad_codebook), bundle.image_global, self.num_references
        )

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        crop = bundle.crop_size
        q_ids, p_ids, scores = [], [], []
        for ref in self.select_references(query, bundle):
            s = bundle.image_slice(int(ref))
            ref_features = Features(
                bundle.keypoints[s],
                bundle.descriptors[s].astype(np.float32),
                np.ones(s.stop - s.start, np.float32),
                (crop, crop),
            )
            matches, match_scores = self.pair_matcher(query, ref_features)
            points = bundle.keypoint_point3d[s][matches[:, 1]]
            lifted = points >= 0
            q_ids.append(matches[lifted, 0])
            p_ids.append(points[lifted])
            scores.append(match_scores[lifted])
        q, p, sc = (np.concatenate(a) if a else np.zeros(0) for a in (q_ids, p_ids, scores))
        # a query keypoint matched in several references keeps its most confident 3D point
        order = np.argsort(-sc, kind="stable")
        _, first = np.unique(q[order], return_index=True)
        keep = order[first]
        return Correspondences(
            q[keep].astype(np.int64), p[keep].astype(np.int64), sc[keep].astype(np.float32)
        )
