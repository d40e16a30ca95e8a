"""The results.json schema: every committed results file of `onepose eval` loads and round-trips."""

import json
from pathlib import Path

import pytest

from onepose.evaluation.results import RESULTS_VERSION, EvalResults, TrackResults

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"
# results.json files the bench scripts write themselves (machine, rows, ...), not `onepose eval` output
BENCH_OWN = {
    "detection",
    "pnp",
    "crop_size",
    "loadtest",
    "loadtest_ar",
    "loadtest_ar_images",
    "loadtest_ar_check_lanes",
    "loadtest_ar_claims",
    "loadtest_ar_ramp",
    "loadtest_ar_mixed",
    "loadtest_ar_locate",
    "loadtest_video",
    "loadtest_video_latest_only",
    "loadtest_video_processes",
    "loadtest_video_keyframes",
    "loadtest_video_scan_levels",
    "loadtest_video_search",
    "loadtest_video_lost_budget",
    "loadtest_video_search_newest",
    "loadtest_video_matchers",
    "soak",
    "matcher_speed",
    "robustness",
    "map_hygiene",
    "mapping_time",
    "xfeat_runtime",
    "gats_precision",
    "matcher_union",
    "nearest_blocks",
    "xfeat_runtime_kept_memory",
    "allocator",
    "ar_session",
    "ar_session_locate",
    "stream_frame_cost",
    "gravity_upright",
    "registration",
    "registration_lmo",
    "sfm_features",
    "track_cost",
    "track_cost_keyframes",
    "track_cost_keyframe_interval",
    "transport",
}


def eval_results_files() -> list[tuple[Path, type]]:
    files = []
    for path in sorted(RESULTS.glob("**/results.json")):
        if BENCH_OWN & set(path.relative_to(RESULTS).parts[:-1]):
            continue
        files.append((path, TrackResults if "runs" in json.loads(path.read_text()) else EvalResults))
    return files


def test_committed_results_cover_both_schemas():
    kinds = [cls for _, cls in eval_results_files()]
    assert kinds.count(EvalResults) >= 8 and kinds.count(TrackResults) >= 8


@pytest.mark.parametrize(
    ("path", "cls"),
    eval_results_files(),
    ids=lambda v: str(v.relative_to(RESULTS)) if isinstance(v, Path) else "",
)
def test_committed_results_round_trip(path: Path, cls: type):
    data = json.loads(path.read_text())
    results = cls.load(path)
    out = results.to_json()
    assert cls.from_json(json.loads(json.dumps(out))) == results
    assert out.pop("version") == RESULTS_VERSION
    data = dict(data)
    assert data.pop("version", RESULTS_VERSION) == RESULTS_VERSION  # files written before the schema lack it
    assert list(out) == list(data)
    for key in out:
        if key not in ("methods", "runs"):
            assert out[key] == data[key], key
    runs, old_runs = out.get("methods", out.get("runs")), data.get("methods", data.get("runs"))
    assert list(runs) == list(old_runs)
    for name, run in runs.items():
        old = old_runs[name]
        assert {k: run[k] for k in old} == old, name
        # keys added later (match diagnostics) read as None from files that lack them
        assert all(run[k] is None for k in set(run) - set(old)), name


def test_current_results_round_trip_exactly():
    data = json.loads((RESULTS / "ablation" / "lmo" / "obj_05" / "results.json").read_text())
    assert EvalResults.from_json(data).to_json() == {"version": RESULTS_VERSION, **data}


def test_other_version_is_refused(tmp_path: Path):
    data = json.loads((RESULTS / "lmo" / "obj_05" / "results.json").read_text())
    path = tmp_path / "results.json"
    path.write_text(json.dumps({**data, "version": 2}))
    with pytest.raises(ValueError, match=r"results version 2, this code reads version 1"):
        EvalResults.load(path)


def test_schema_mismatch_names_the_key():
    data = json.loads((RESULTS / "track" / "lmo" / "obj_05" / "results.json").read_text())
    del data["runs"]["tracking"]["state_per_frame"]
    with pytest.raises(ValueError, match="state_per_frame"):
        TrackResults.from_json(data)
    with pytest.raises(ValueError, match="unknown run"):
        TrackResults.from_json({**data, "runs": {"other": {}}})
