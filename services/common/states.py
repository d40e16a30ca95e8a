"""Every state vocabulary of the library and the services, mapped to its proto enum in one place.

Apart from api.py because the library's enums come with the pipeline's imports (torch, pycolmap), which
the client does not need. tests/services/test_states.py checks both directions are complete.
"""

from __future__ import annotations

from onepose.localization.localizer import LocalizeStatus
from onepose.tracking.anchor import PoseSource
from onepose.tracking.tracker import TrackState

from .api import pb
from .catalog import ObjectStatus
from .jobs import JobState

OBJECT_STATUS: dict[ObjectStatus, int] = {
    ObjectStatus.UPLOADING: pb.OBJECT_STATUS_UPLOADING,
    ObjectStatus.QUEUED: pb.OBJECT_STATUS_QUEUED,
    ObjectStatus.MAPPING: pb.OBJECT_STATUS_MAPPING,
    ObjectStatus.READY: pb.OBJECT_STATUS_READY,
    ObjectStatus.FAILED: pb.OBJECT_STATUS_FAILED,
}
JOB_STATE: dict[JobState, int] = {
    JobState.QUEUED: pb.JOB_STATE_QUEUED,
    JobState.RUNNING: pb.JOB_STATE_RUNNING,
    JobState.SUCCEEDED: pb.JOB_STATE_SUCCEEDED,
    JobState.FAILED: pb.JOB_STATE_FAILED,
}
TRACK_STATE: dict[TrackState, int] = {
    TrackState.TRACKED: pb.TRACK_STATE_TRACKED,
    TrackState.ESTIMATED: pb.TRACK_STATE_ESTIMATED,
    TrackState.LOST: pb.TRACK_STATE_LOST,
}
POSE_SOURCE: dict[PoseSource, int] = {
    PoseSource.ESTIMATED: pb.POSE_SOURCE_ESTIMATED,
    PoseSource.TRACKED: pb.POSE_SOURCE_TRACKED,
    PoseSource.ANCHORED: pb.POSE_SOURCE_ANCHORED,
    PoseSource.PREDICTED: pb.POSE_SOURCE_PREDICTED,
}
# PoseResult.status of one object; PoseResult.detail carries the library's value itself
LOCALIZE_POSE_STATUS: dict[LocalizeStatus, int] = {
    LocalizeStatus.OK: pb.POSE_STATUS_OK,
    LocalizeStatus.TOO_FEW_MATCHES: pb.POSE_STATUS_NOT_FOUND,
    LocalizeStatus.PNP_FAILED: pb.POSE_STATUS_NOT_FOUND,
    LocalizeStatus.NOT_DETECTED: pb.POSE_STATUS_NOT_FOUND,
}
TRACK_POSE_STATUS: dict[TrackState, int] = {
    TrackState.TRACKED: pb.POSE_STATUS_OK,
    TrackState.ESTIMATED: pb.POSE_STATUS_OK,
    TrackState.LOST: pb.POSE_STATUS_NOT_FOUND,
}
# proto values no library or service state maps to (by name: numbers repeat across enums), with why
UNMAPPED = {
    "POSE_STATUS_SKIPPED": "a whole frame dropped by the stream's mailbox, not an object's outcome",
}
