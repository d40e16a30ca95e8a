"""Robust PnP on the same 2D-3D matches: accuracy and time of each estimator, interleaved frame by frame.

    python bench/pnp.py [--objects 1 5 ...] [--synthetic 8] [--video-step 2] [--query-roll 90]
        [--out bench/results/pnp]

LM-O scene 2 objects are mapped with the default (frames 0:200:4) and queried on frames 2:200:4; the
held-out synthetic objects (the "test" seeds of onepose.training.data, 32 queries each in another scene) are
mapped from their scans; the 6 hand-held and still-camera videos of bench/track.py (every --video-step-th
frame; outputs/bench-track, rendered and mapped when missing) are the third set. Bundles and renders are
cached in outputs/bench-pnp. Every query frame is
described and matched once by the default Avg + NN localizer (GT box, the bundle view it chooses); each
variant then solves the same matches, so the tables isolate the estimator: pycolmap's uniform LO-RANSAC
(the default before), poselib's, confidence-ordered PROSAC sampling (poselib; the matches' similarity
orders them), the inlier threshold (fixed crop pixels, or the localizer's crop pixels plus image pixels
times the crop's upsampling, capped), and guided re-matching after the pose.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from common import (
    LMO_PROTOCOL,
    REPO,
    TRACK_VIDEOS,
    MapCase,
    default_root,
    lmo_cases,
    success_rates,
    synthetic_cases,
    variant_rows,
    video_cases,
    write_results,
)

from onepose.core import geometry
from onepose.core.bundle import Bundle
from onepose.core.sequence import PosedSequence
from onepose.core.timings import StageTimings
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import query_box
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.localization.guided import GuidedConfig, guided_resolve
from onepose.localization.localizer import LocalizeConfig, Localizer, crop_pnp
from onepose.localization.pnp import PnPConfig, solve_pnp
from onepose.readers import list_bop_objects

SYNTHETIC_QUERIES = 32


@dataclass(frozen=True)
class Variant:
    pnp: PnPConfig
    scaled_threshold: bool = False  # the localizer's: pnp.threshold_px + 1.5 px x upsampling, at most 16
    ordered: bool = True  # pass the similarities (progressive sampling where the backend does it)
    guided: bool = False


UNIFORM_POSELIB = PnPConfig(max_iterations=10000, progressive=False)
DEFAULT = LocalizeConfig().pnp
VARIANTS = {
    "pycolmap, 10000 trials, 8 px (before)": Variant(PnPConfig(backend="pycolmap", max_iterations=10000)),
    "poselib, 10000 uniform trials, 8 px": Variant(UNIFORM_POSELIB),
    "poselib, 1000 uniform trials, 8 px": Variant(PnPConfig(progressive=False), ordered=False),
    "poselib PROSAC, 1000 trials, 8 px": Variant(PnPConfig(max_iterations=1000)),
    "poselib PROSAC, 300 trials, 8 px": Variant(PnPConfig(max_iterations=300)),
    "poselib PROSAC, 1000 trials, 16 px": Variant(PnPConfig(threshold_px=16.0)),
    "pycolmap, 10000 trials, 4 px + 1.5 px x upsampling (<= 16)": Variant(
        PnPConfig(backend="pycolmap", threshold_px=4.0, max_iterations=10000), scaled_threshold=True
    ),
    "poselib PROSAC, 1000 trials, 4 px + 1.5 px x upsampling (<= 16, now)": Variant(
        DEFAULT, scaled_threshold=True
    ),
    "now + guided re-matching": Variant(DEFAULT, scaled_threshold=True, guided=True),
}


def frame_matches(localizer: Localizer, image: np.ndarray, K: np.ndarray, box: np.ndarray) -> dict:
    """The default localizer's features and matches of one frame, in crop pixels with the crop's K."""
    size = localizer.config.crop_size
    crop, K_crop, A = geometry.crop(image, K, geometry.square_box(box), (size, size))
    timings = StageTimings(crop=0.0, features=0.0, matching=0.0, pnp=0.0)
    features = localizer.describe(crop, 0, timings)
    view = localizer.view_bundle(localizer.candidate_views(features, timings)[0])
    corr = localizer.matcher(features, view)
    return {
        "uv": features.keypoints[corr.keypoint_ids].astype(np.float64),
        "xyz": localizer.bundle.points3d[corr.point_ids].astype(np.float64),
        "scores": corr.scores.astype(np.float64),
        "keypoints": features.keypoints,
        "descriptors": features.descriptors,
        "point_descriptors": view.point_descriptors,
        "points3d": localizer.bundle.points3d,
        "K": K_crop,
        "size": (size, size),
        "upsampling": float(A[0, 0]),
    }


def solve(frame: dict, variant: Variant) -> np.ndarray | None:
    config = (
        crop_pnp(LocalizeConfig(pnp=variant.pnp), frame["upsampling"])
        if variant.scaled_threshold
        else variant.pnp
    )
    scores = frame["scores"] if variant.ordered else None
    result = solve_pnp(frame["uv"], frame["xyz"], frame["K"], frame["size"], config, scores)
    if result.T_cam_obj is None or not variant.guided:
        return result.T_cam_obj
    guided = guided_resolve(
        frame["keypoints"],
        frame["descriptors"],
        frame["points3d"],
        frame["point_descriptors"],
        frame["K"],
        result.T_cam_obj,
        frame["size"],
        GuidedConfig(),
        result.num_inliers,
    )
    return result.T_cam_obj if guided is None else guided[1].T_cam_obj


def run_sequence(bundle: Bundle, query: PosedSequence) -> dict[str, dict]:
    localizer = Localizer(bundle, "avg-nn")
    frames = [
        frame_matches(localizer, query.load_image(i), query.K[i], query_box(query, i, "gt"))
        for i in range(len(query))
    ]
    rows = {name: {"ms": [], "t_err_cm": [], "R_err_deg": []} for name in VARIANTS}
    for i, frame in enumerate(frames):
        for name, variant in VARIANTS.items():  # interleaved: a noisy machine slows every variant alike
            tick = time.perf_counter()
            T = solve(frame, variant)
            rows[name]["ms"].append((time.perf_counter() - tick) * 1000)
            t_err, R_err = metrics.pose_errors(T, query.T_cam_obj[i])
            rows[name]["t_err_cm"].append(t_err)
            rows[name]["R_err_deg"].append(R_err)
    for row in rows.values():
        row["matches"] = [len(f["uv"]) for f in frames]
    return rows


def runs_of(cases: dict[str, MapCase], roll: float) -> dict[str, dict]:
    runs = {}
    for name, case in cases.items():
        runs[name] = run_sequence(case.bundle(), change_view(case.query, roll))
        print(name, "done", flush=True)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--objects", type=int, nargs="*", help="LM-O objects; default all 8")
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects")
    parser.add_argument("--video-step", type=int, default=2, help="every n-th frame of the videos")
    parser.add_argument("--videos", type=Path, default=REPO / "outputs" / "bench-track")
    parser.add_argument("--query-roll", type=float, default=0.0, help="turn every query frame by DEG")
    parser.add_argument("--cache", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--out", type=Path, default=Path("bench/results/pnp"))
    args = parser.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    objects = args.objects or list_bop_objects(args.root, 2)
    sets = {
        f"LM-O scene 2 ({len(objects)} objects, {LMO_PROTOCOL})": runs_of(
            lmo_cases(args.root, objects, args.cache), args.query_roll
        ),
        f"held-out synthetic ({args.synthetic} objects, {SYNTHETIC_QUERIES} queries each)": runs_of(
            synthetic_cases(args.cache / "synthetic", args.synthetic, SYNTHETIC_QUERIES), args.query_roll
        ),
        f"synthetic videos ({len(TRACK_VIDEOS)}, every {args.video_step}-th frame)": runs_of(
            video_cases(args.videos, args.video_step), args.query_roll
        ),
    }
    body = (
        f"GT boxes, queries turned by {args.query_roll:g} deg; the default map and Avg + NN matches of each"
        " frame, solved by every variant in turn. Accuracy: mean over objects; ms: one solve (and guided"
        " re-matching where named), pooled over every frame."
    )
    data: dict = {"query_roll": args.query_roll, "sets": {}}
    for title, runs in sets.items():
        rows = variant_rows(runs, list(VARIANTS), {"ms": "ms"})
        per_object = [
            {"variant": v, **{name: success_rates(r[v])["5cm5deg"] for name, r in runs.items()}}
            for v in VARIANTS
        ]
        body += f"\n\n## {title}\n\n" + markdown_table(rows, list(rows[0]))
        body += "\n\n5cm5deg per object:\n\n" + markdown_table(per_object, list(per_object[0]))
        data["sets"][title] = {"summary": rows, "objects": runs}
        print(title, "\n" + markdown_table(rows, list(rows[0])), flush=True)
    stem = "results" if args.query_roll == 0 else f"roll_{args.query_roll:g}"
    write_results(args.out, stem, "Robust PnP on the same 2D-3D matches", body, data)


if __name__ == "__main__":
    main()
