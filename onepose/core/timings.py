"""Per-stage wall times of one call of the localizer, detector or tracker, in milliseconds."""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass
class StageTimings:
    """A stage that did not run stays None, so `measured()` lists only what a call did."""

    decode: float | None = None  # image decoding, by callers that receive encoded frames (the services)
    crop: float | None = None
    features: float | None = None
    matching: float | None = None
    pnp: float | None = None
    flow: float | None = None  # tracker: optical flow of the tracked points
    detect: float | None = None  # bundle-only detection (its own features, matching and PnP)
    estimate: float | None = None  # tracker: the estimator calls, all stages (crop to PnP) together
    keyframe: float | None = None  # tracker: keyframe merge, triangulation and window bundle adjustment
    wait: float | None = None  # waiting for a slot of an estimator shared with other callers (the services)
    total: float | None = None  # the call's own wall time

    def add(self, other: StageTimings) -> None:
        """Adds the stages `other` measured, except its total: a caller's total is its own wall time."""
        for f in fields(self):
            ms = getattr(other, f.name)
            if f.name != "total" and ms is not None:
                setattr(self, f.name, (getattr(self, f.name) or 0.0) + ms)

    def measured(self) -> dict[str, float]:
        """{stage: ms} of the stages that ran, in pipeline order."""
        return {f.name: ms for f in fields(self) if (ms := getattr(self, f.name)) is not None}
