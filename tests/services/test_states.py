"""The state vocabularies and stage timings map completely onto their proto enums and fields."""

from __future__ import annotations

from dataclasses import fields

import pytest

from onepose.core.timings import StageTimings
from onepose.localization.localizer import LocalizeStatus
from onepose.tracking.anchor import PoseSource
from onepose.tracking.tracker import TrackState
from services.common import states
from services.common.api import pb, stage_timings_to_proto
from services.common.catalog import ObjectRecord, ObjectStatus
from services.common.jobs import JobState

MAPPINGS = [
    (ObjectStatus, states.OBJECT_STATUS, pb.ObjectStatus),
    (JobState, states.JOB_STATE, pb.JobState),
    (TrackState, states.TRACK_STATE, pb.TrackState),
    (LocalizeStatus, states.LOCALIZE_POSE_STATUS, pb.PoseStatus),
    (TrackState, states.TRACK_POSE_STATUS, pb.PoseStatus),
    (PoseSource, states.POSE_SOURCE, pb.PoseSource),
]


@pytest.mark.parametrize(("enum", "mapping", "proto"), MAPPINGS, ids=lambda v: getattr(v, "__name__", ""))
def test_every_member_maps_to_a_proto_value(enum, mapping, proto):
    assert set(mapping) == set(enum)
    assert set(mapping.values()) <= set(proto.values()) - {0}  # 0 is *_UNSPECIFIED


@pytest.mark.parametrize("proto", [pb.ObjectStatus, pb.JobState, pb.TrackState, pb.PoseStatus, pb.PoseSource])
def test_every_proto_value_is_covered(proto):
    covered = {proto.Name(value) for _, mapping, p in MAPPINGS if p is proto for value in mapping.values()}
    assert set(proto.keys()) - {proto.Name(0)} - set(states.UNMAPPED) == covered


def test_stored_values_are_unchanged():
    """Manifests and job statuses hold these strings: renaming one would orphan stored data."""
    assert list(ObjectStatus) == ["uploading", "queued", "mapping", "ready", "failed"]
    assert list(JobState) == ["queued", "running", "succeeded", "failed"]
    assert list(TrackState) == ["tracked", "estimated", "lost"]
    assert list(LocalizeStatus) == ["ok", "too_few_matches", "pnp_failed", "not_detected"]
    assert ObjectRecord(object_id="a", name="a", feature="xfeat", status="ready").status is ObjectStatus.READY


def test_every_stage_has_a_proto_field():
    stages = [f.name for f in fields(StageTimings)]
    assert {f"{s}_ms" for s in stages} == set(pb.StageTimings.DESCRIPTOR.fields_by_name)
    proto = stage_timings_to_proto(StageTimings(**{s: float(i + 1) for i, s in enumerate(stages)}))
    assert [getattr(proto, f"{s}_ms") for s in stages] == [float(i + 1) for i in range(len(stages))]
    assert stage_timings_to_proto(StageTimings(flow=2.0)).estimate_ms == 0.0
