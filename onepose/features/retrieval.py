"""Image retrieval from local features: VLAD over a small per-object codebook."""

from __future__ import annotations

import numpy as np
from scipy.cluster.vq import kmeans2


def vlad_codebook(
    descriptors: np.ndarray, num_clusters: int = 32, max_samples: int = 20000, seed: int = 0
) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if len(descriptors) > max_samples:
        descriptors = descriptors[rng.choice(len(descriptors), max_samples, replace=False)]
    k = max(1, min(num_clusters, len(descriptors)))
    centroids, _ = kmeans2(descriptors.astype(np.float64), k, minit="++", seed=seed)
    return centroids.astype(np.float32)


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """Intra-normalised, power-normalised VLAD vector, L2-normalised (cosine similarity = dot product)."""
    out = np.zeros_like(codebook)
    if len(descriptors):
        d = descriptors.astype(np.float32)
        assign = np.argmax(d @ codebook.T, axis=1)
        np.add.at(out, assign, d - codebook[assign])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    v = out.reshape(-1)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return (v / max(np.linalg.norm(v), 1e-12)).astype(np.float32)


def retrieve(query_global: np.ndarray, database_global: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k most similar database images, best first."""
    sim = database_global @ query_global
    return np.argsort(-sim)[:k]
