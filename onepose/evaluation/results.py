"""Schema of `results.json`: EvalResults from `onepose eval`, TrackResults from `onepose eval --track`.

The JSON keys are the dataclass fields. Files written before the schema had a version carry no `version`
key and read as version 1.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Self

RESULTS_VERSION = 1
TRACKING_RUN = "tracking"
PER_FRAME_RUN = "per-frame"  # detector box + estimator on every frame, no tracking


def _check_version(data: dict, source: str) -> None:
    version = data.get("version", 1)
    if version != RESULTS_VERSION:
        raise ValueError(
            f"{source}: results version {version}, this code reads version {RESULTS_VERSION}; "
            "rerun the evaluation or read it with the onepose release that wrote it"
        )


def _build(cls: type, data: dict, source: str):
    """cls(**data) with the schema mismatch (a missing or unknown key) named in the error."""
    try:
        return cls(**data)
    except TypeError as e:
        raise ValueError(f"{source}: not a {cls.__name__} ({e})") from e


@dataclass(kw_only=True)
class RunSummary:
    """metrics.summarize: success rates over all frames, medians over the frames that have a pose."""

    frames: int
    failures: int
    metrics: dict[str, float | None]  # "1cm1deg", "3cm3deg", "5cm5deg", "add_0.1d"
    median_t_err_cm: float | None
    median_R_err_deg: float | None
    median_add_cm: float | None


@dataclass(kw_only=True)
class MethodResult(RunSummary):
    """One localization method of `onepose eval` over the query frames."""

    timing_ms: dict[str, float | None]  # "{stage}_p50" / "{stage}_p90"
    median_inliers: float | None
    # matcher diagnostics against the GT pose; absent in files written before they were added
    median_correct_matches: float | None = None
    match_precision: float | None = None


@dataclass(kw_only=True)
class EvalResults:
    version: int = RESULTS_VERSION
    methods: dict[str, MethodResult]
    dataset: dict[str, Any]  # format, object, map_frames, query_frames, (bop) scene
    machine: dict[str, Any]  # evaluate.machine_info()
    box: str  # query box mode: gt | full | given
    mapping: dict[str, dict[str, Any]]  # per feature: bundle stats, and how it was obtained

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict, source: str = "results") -> Self:
        _check_version(data, source)
        methods = {name: _build(MethodResult, r, f"{source} {name}") for name, r in data["methods"].items()}
        return _build(cls, {**data, "methods": methods}, source)

    @classmethod
    def load(cls, path: Path | str) -> Self:
        return cls.from_json(json.loads(Path(path).read_text()), str(path))

    def save(self, path: Path | str) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1, default=float))


@dataclass(kw_only=True)
class TrackingRun(RunSummary):
    """The Tracker over the query frames in order."""

    jitter: dict[str, float | int | None]  # pairs, deg_p50, deg_p95, cm_p50, cm_p95
    states: dict[str, float]  # share of frames per tracker state
    # share of each state's frames within 5 cm, 5 deg (None: the state never occurred)
    by_state_5cm5deg: dict[str, float | None]
    errors_per_frame: dict[str, list[float]]  # t_err_cm, R_err_deg
    # p50, p95, count per kind of frame: "tracked" (flow only), "keyframe" (the estimator checked the track),
    # "estimated" (a new track), "lost"; files before "keyframe" counted keyframes in their state
    timing_ms: dict[str, dict[str, float | int | None]]
    detections: int
    detection_success: float | None  # share of detections with IoU >= 0.5 against the GT box
    box_success: float | None
    state_per_frame: list[str]
    # longest run of consecutive tracked frames more than 10 deg off (None in files written before it)
    longest_wrong_tracked: int | None = None

    # "5cm5deg_by_state" is no identifier; the JSON keeps that key
    def to_json(self) -> dict:
        return {("5cm5deg_by_state" if k == "by_state_5cm5deg" else k): v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict, source: str) -> Self:
        data = dict(data)
        if "5cm5deg_by_state" in data:
            data["by_state_5cm5deg"] = data.pop("5cm5deg_by_state")
        return _build(cls, data, source)


@dataclass(kw_only=True)
class PerFrameRun(RunSummary):
    """Box-free per-frame estimation: the detector's box and the estimator on every frame."""

    jitter: dict[str, float | int | None]
    timing_ms: dict[str, dict[str, float | int | None]]  # "estimated" (detect + localize), "detect"
    detections: int
    detection_success: float | None
    detection_iou_p50: float | None

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(kw_only=True)
class TrackResults:
    version: int = RESULTS_VERSION
    runs: dict[str, TrackingRun | PerFrameRun]  # TRACKING_RUN, and PER_FRAME_RUN unless --no-baseline
    method: str
    dataset: dict[str, Any]  # as EvalResults, plus breaks (query positions that start a new shot)
    mapping: dict[str, Any]  # the bundle: path, reused, stats (and config when mapped now)
    tracker_config: dict[str, Any]
    machine: dict[str, Any]
    gt_box: str

    def to_json(self) -> dict:
        data = asdict(self)
        data["runs"] = {name: run.to_json() for name, run in self.runs.items()}
        return data

    @classmethod
    def from_json(cls, data: dict, source: str = "results") -> Self:
        _check_version(data, source)
        runs: dict[str, TrackingRun | PerFrameRun] = {}
        for name, run in data["runs"].items():
            if name == TRACKING_RUN:
                runs[name] = TrackingRun.from_json(run, f"{source} {name}")
            elif name == PER_FRAME_RUN:
                runs[name] = _build(PerFrameRun, run, f"{source} {name}")
            else:
                raise ValueError(f"{source}: unknown run {name!r}")
        return _build(cls, {**data, "runs": runs}, source)

    @classmethod
    def load(cls, path: Path | str) -> Self:
        return cls.from_json(json.loads(Path(path).read_text()), str(path))

    def save(self, path: Path | str) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1, default=float))
