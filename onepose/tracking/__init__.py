"""Pose tracking in streams: keyframes, optical flow, an online map; world anchoring in AR sessions."""

from onepose.tracking.anchor import AnchorConfig, AnchoredTracker, AnchorResult, DeviceFrame, PoseSource
from onepose.tracking.tracker import Tracker, TrackerConfig, TrackResult

__all__ = [
    "AnchorConfig",
    "AnchorResult",
    "AnchoredTracker",
    "DeviceFrame",
    "PoseSource",
    "TrackResult",
    "Tracker",
    "TrackerConfig",
]
