"""One small rendered object (scan + ordered video) and its bundle, built once per test session.

Shared by the tracking and detection tests; mapped with mutual-NN pair matching to keep the suite fast.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from onepose.bundle import Bundle
from onepose.features import FeatureConfig
from onepose.mapping import MappingConfig, build_bundle
from onepose.pair_matching import PairMatcherConfig
from onepose.readers import read_scan
from onepose.sequence import PosedSequence
from onepose.video import VideoConfig, read_video_events, render_video_case

VIDEO = VideoConfig(frames=60, occlusion=(0.3, 0.45), cut_at=0.75)


@dataclass
class TrackingCase:
    root: Path
    bundle: Bundle
    video: PosedSequence
    events: dict


@lru_cache(maxsize=1)
def tracking_case() -> TrackingCase:
    root = Path(tempfile.mkdtemp(prefix="onepose-tracking-"))
    scan_dir, video_dir = render_video_case(root, "box", seed=1, config=VIDEO, n_scan=30)
    mapping = MappingConfig(features=FeatureConfig(max_keypoints=1024), pair_matcher=PairMatcherConfig("nn"))
    bundle = build_bundle(read_scan(scan_dir), mapping)
    return TrackingCase(root, bundle, read_scan(video_dir), read_video_events(video_dir))
