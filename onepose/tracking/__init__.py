"""Pose tracking in streams: estimator keyframes, optical flow and an online map in between."""

from onepose.tracking.tracker import Tracker, TrackerConfig, TrackResult

__all__ = ["TrackResult", "Tracker", "TrackerConfig"]
