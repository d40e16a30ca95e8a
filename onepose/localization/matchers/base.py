"""What every 2D-3D matcher returns, and a cache for what a matcher derives once per bundle."""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from onepose.core.bundle import Bundle
from onepose.features.extractors import Features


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
