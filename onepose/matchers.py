"""2D-3D matchers: query keypoints -> bundle points. New matchers (e.g. GATs) plug in with `register_matcher`."""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from .bundle import Bundle
from .features import Features
from .gats import WEIGHTS_DIR, GATs, load_model, mutual_matches, sample_leaves
from .pair_matching import PairMatcher, default_pair_matcher, mutual_nn
from .retrieval import retrieve, vlad


@dataclass
class Correspondences:
    keypoint_ids: np.ndarray  # (M,) index into the query keypoints
    point_ids: np.ndarray  # (M,) index into bundle.points3d
    scores: np.ndarray  # (M,)

    def __len__(self) -> int:
        return len(self.keypoint_ids)

    @classmethod
    def empty(cls) -> Correspondences:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


class Matcher2D3D(Protocol):
    def __call__(self, query: Features, bundle: Bundle) -> Correspondences: ...


@dataclass(frozen=True)
class AvgNNMatcher:
    """Mutual nearest neighbours between query descriptors and the points' mean track descriptors."""

    min_similarity: float | None = None

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        matches, scores = mutual_nn(query.descriptors, bundle.point_descriptors, self.min_similarity)
        return Correspondences(matches[:, 0], matches[:, 1], scores)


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
        return retrieve(vlad(query.descriptors, bundle.vlad_codebook), bundle.image_global, self.num_references)

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        crop = bundle.meta["crop_size"]
        q_ids, p_ids, scores = [], [], []
        for ref in self.select_references(query, bundle):
            s = bundle.image_slice(int(ref))
            ref_features = Features(bundle.keypoints[s], bundle.descriptors[s].astype(np.float32), np.ones(s.stop - s.start, np.float32), (crop, crop))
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
        return Correspondences(q[keep].astype(np.int64), p[keep].astype(np.int64), sc[keep].astype(np.float32))


class PerBundleCache:
    """Values derived once per bundle (a matcher's view of the map), dropped when the bundle is."""

    def __init__(self, make: Callable[[Bundle], object]):
        self.make = make
        self.entries: dict[int, tuple[weakref.ref, object]] = {}
        self.lock = threading.Lock()

    def __call__(self, bundle: Bundle):
        with self.lock:
            entry = self.entries.get(id(bundle))
            if entry is None or entry[0]() is not bundle:
                self.entries = {k: v for k, v in self.entries.items() if v[0]() is not None}
                entry = (weakref.ref(bundle), self.make(bundle))
                self.entries[id(bundle)] = entry
            return entry[1]


class KMeansNNMatcher:
    """The paper's ablation: each track's descriptors clustered into up to k centres; a query keypoint matches the
    point of its nearest centre, mutual at the point level (a point's similarity is its best centre's)."""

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
        return torch.from_numpy(np.concatenate(centres).astype(np.float32)), torch.from_numpy(np.concatenate(owners))

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        centres, owners = self.centres(bundle)
        if len(query) == 0 or len(centres) == 0:
            return Correspondences.empty()
        sim = torch.from_numpy(query.descriptors).float() @ centres.T
        score, best_centre = sim.max(1)
        best_point = owners[best_centre]
        # each point's best keypoint: the best keypoint of its best centre
        centre_score, centre_query = sim.max(0)
        point_score = torch.full((len(bundle.points3d),), -2.0).scatter_reduce(0, owners, centre_score, "amax")
        top = centre_score == point_score[owners]
        point_query = torch.full((len(bundle.points3d),), -1, dtype=torch.long)
        point_query[owners[top]] = centre_query[top]
        keep = point_query[best_point] == torch.arange(len(sim))
        return Correspondences(torch.nonzero(keep).squeeze(1).numpy(), best_point[keep].numpy(), score[keep].numpy())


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


@lru_cache(maxsize=8)
def shipped_model(path: Path) -> GATs:
    return load_model(path)


class GATsMatcher:
    """Learned 2D-3D matching; the bundle's leaves (sampled track descriptors) are gathered once per bundle."""

    def __init__(self, weights: Path | str, match_threshold: float | None = None):
        self.model = shipped_model(Path(weights))
        self.threshold = self.model.config.match_threshold if match_threshold is None else match_threshold
        self.inputs = PerBundleCache(self.map_inputs)

    @torch.no_grad()
    def map_inputs(self, bundle: Bundle) -> tuple:
        leaves, mask = sample_leaves(bundle.track_offsets, bundle.track_descriptors, self.model.config.num_leaves)
        inputs = torch.from_numpy(bundle.point_descriptors)[None], torch.from_numpy(leaves)[None], torch.from_numpy(mask)[None]
        return inputs, self.model.encode_map(*inputs)

    @torch.no_grad()
    def confidence(self, query: Features, bundle: Bundle) -> torch.Tensor:
        inputs, encoded_map = self.inputs(bundle)
        return self.model(torch.from_numpy(query.descriptors).float()[None], *inputs, encoded_map=encoded_map)[0]

    def __call__(self, query: Features, bundle: Bundle) -> Correspondences:
        if len(query) == 0 or len(bundle.points3d) == 0:
            return Correspondences.empty()
        matches, scores = mutual_matches(self.confidence(query, bundle), self.threshold)
        return Correspondences(matches[:, 0], matches[:, 1], scores)


def shipped_gats(variant: str) -> MatcherFactory:
    """Factory of a matcher with weights shipped in onepose/weights (trained on XFeat descriptors only)."""

    def factory(feature_name: str) -> GATsMatcher:
        if feature_name != "xfeat":
            raise ValueError(f"the shipped {variant} weights are trained on xfeat descriptors, not {feature_name}")
        return GATsMatcher(WEIGHTS_DIR / f"{variant}_xfeat.safetensors")

    return factory


MatcherFactory = Callable[[str], Matcher2D3D]  # feature name -> matcher
MATCHERS: dict[str, MatcherFactory] = {
    "avg-nn": lambda feature: AvgNNMatcher(),
    "kmeans-nn": lambda feature: KMeansNNMatcher(),
    "gats": shipped_gats("gats"),
    "avg-attn": shipped_gats("avg-attn"),  # the ablation: same attention layers on mean descriptors, no aggregation
    "2d2d-interval": lambda feature: TwoDTwoDMatcher(feature, "interval"),
    "2d2d-retrieval": lambda feature: TwoDTwoDMatcher(feature, "retrieval"),
}


def register_matcher(name: str, factory: MatcherFactory) -> None:
    MATCHERS[name] = factory


def load_matcher(name: str, feature_name: str) -> Matcher2D3D:
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; available: {sorted(MATCHERS)}")
    return MATCHERS[name](feature_name)
