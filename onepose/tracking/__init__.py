"""Pose tracking in streams: estimator keyframes, optical flow and an online map in between; world
anchoring with a device's own camera poses (AR sessions)."""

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
