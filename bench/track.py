"""Tracking benchmark (`onepose eval --track` on many sequences): synthetic videos and LM-O scene 2.

    python bench/track.py --out bench/results/track [--synthetic box cylinder composite]
        [--still held:box held:composite turntable:cylinder] [--lmo [5 8 ...]]
        [--frames 200] [--lmo-bundles bench/results/lmo] [--method gats] [--no-baseline]

Synthetic: each object gets a rendered scan (mapping) and a separate ordered video, rendered under
outputs/bench-track/: `--synthetic` a hand-held camera orbiting the object (motion blur, an occluder, a
cut), `--still` a still camera and background with the object moving (held: turned and carried by a hand
that covers part of it; turntable: turning in place). LM-O: map frames 0:200:4, query
2:200:4 (NOT a video: ~27 deg between consecutive frames), reusing OUT_LMO/obj_XX/bundles/xfeat.safetensors
from bench/lmo.py when present (mapped and saved there otherwise). No GT box is used anywhere.
A finished sequence is not rerun unless --force. Summary: OUT/summary.md and OUT/summary.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import LMO_SCENE, NAMES, default_root, lmo_dataset, lmo_sequences, machine_info, write_results

from onepose.evaluation.results import TRACKING_RUN, TrackResults
from onepose.evaluation.track import TrackEvalConfig, evaluate_track, track_rows
from onepose.evaluation.viz import markdown_table
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig
from onepose.readers import list_bop_objects, read_scan
from onepose.synthetic.video import VideoConfig, read_video_events, render_video_case, still_camera_config
from onepose.tracking.tracker import TrackerConfig

BUDGET_MS = 1000 / 30


def run_synthetic(
    kind: str, seed: int, video: VideoConfig, out: Path, data: Path, config: TrackEvalConfig, force: bool
) -> None:
    if (out / "results.json").is_file() and not force:
        return
    scan_dir, video_dir = data / "scan", data / "video"
    if not (video_dir / "video.json").is_file() or force:
        render_video_case(data, kind, seed, video)
    events = read_video_events(video_dir)
    breaks = set() if events["cut"] is None else {events["cut"]}
    dataset = {
        "format": "scan",
        "kind": kind,
        "motion": video.motion,
        "seed": seed,
        "video": {k: events[k] for k in ("cut", "occlusion", "config")},
    }
    evaluate_track(
        read_scan(scan_dir), read_scan(video_dir), config, out, dataset, data / "xfeat.safetensors", breaks
    )


def run_lmo(root: Path, obj: int, out: Path, bundles: Path, config: TrackEvalConfig, force: bool) -> None:
    if (out / "results.json").is_file() and not force:
        return
    map_seq, query = lmo_sequences(root, obj)
    evaluate_track(
        map_seq,
        query,
        config,
        out,
        lmo_dataset(obj),
        bundles / f"obj_{obj:02d}" / "bundles" / "xfeat.safetensors",
    )


def summarize(out: Path) -> tuple[str, dict]:
    """(markdown body, summary.json data) over every finished sequence under out."""
    summary: dict = {"machine": machine_info(), "sequences": {}, "mean": {}}
    sections, tracked = [], []
    for group in ("synthetic", "still", "lmo"):
        rows = []
        for path in sorted((out / group).glob("*/results.json")):
            res = TrackResults.load(path)
            summary["sequences"][f"{group}/{path.parent.name}"] = res.to_json()
            tracked.append(res.runs[TRACKING_RUN].timing_ms["tracked"])
            name = path.parent.name
            rows += track_rows(res, f"{name} {NAMES.get(int(name[4:]), '')}" if group == "lmo" else name)
        if not rows:
            continue
        mean_rows = []
        for run in dict.fromkeys(r["run"] for r in rows):
            mine = [r for r in rows if r["run"] == run]
            mean = {"object": "mean", "run": run}
            for key, value in mine[0].items():
                if key not in mean and isinstance(value, (int, float)):
                    values = [r[key] for r in mine if r[key] is not None]
                    mean[key] = float(np.mean(values)) if values else None
            mean_rows.append(mean)
        summary["mean"][group] = mean_rows
        sections.append(f"## {group}\n\n" + markdown_table(rows + mean_rows, list(rows[0])))
    all_p50 = [t["p50"] for t in tracked if t["p50"] is not None]
    budget = (
        f"Tracked-frame latency p50 (median over sequences with tracked frames): {np.median(all_p50):.1f} ms "
        f"against the {BUDGET_MS:.1f} ms budget of a 30 fps stream "
        f"({'within' if np.median(all_p50) < BUDGET_MS else 'OVER'} budget)."
        if all_p50
        else "No tracked frames."
    )
    return "\n\n".join([budget, *sections]), summary


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/track"))
    parser.add_argument(
        "--data", type=Path, default=Path("outputs/bench-track"), help="rendered synthetic sequences"
    )
    parser.add_argument(
        "--synthetic", nargs="*", default=None, help="object kinds (default: box cylinder composite)"
    )
    parser.add_argument(
        "--still",
        nargs="*",
        default=None,
        help="still-camera videos as MOTION:KIND (default: held:box held:composite turntable:cylinder)",
    )
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument(
        "--pair-matcher", default="nn", help="synthetic mapping pair matcher (nn | lighterglue | default)"
    )
    parser.add_argument(
        "--lmo", nargs="*", type=int, default=None, help="LM-O object ids (default: every object of scene 2)"
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument(
        "--lmo-bundles", type=Path, default=Path("bench/results/lmo"), help="bench/lmo.py output with bundles"
    )
    parser.add_argument("--method", default="avg-nn", help="2D-3D matcher of the estimator and the detector")
    parser.add_argument(
        "--no-baseline", action="store_true", help="skip the per-frame (detector + estimator) runs"
    )
    parser.add_argument(
        "--keyframe-interval",
        type=int,
        default=TrackerConfig.keyframe_interval,
        help="tracked frames between the tracker's estimator keyframes",
    )
    parser.add_argument("--force", action="store_true")
    parser.add_argument(
        "--note", default="", help="conditions of the run for the summary, e.g. other load on the machine"
    )
    args = parser.parse_args()
    t0 = time.perf_counter()
    mapping = MappingConfig(
        pair_matcher=None if args.pair_matcher == "default" else PairMatcherConfig(args.pair_matcher)
    )
    tracker = TrackerConfig(keyframe_interval=args.keyframe_interval)
    config = TrackEvalConfig(
        method=args.method, mapping=mapping, tracker=tracker, baseline=not args.no_baseline
    )
    if args.synthetic is not None:
        for seed, kind in enumerate(args.synthetic or ["box", "cylinder", "composite"]):
            video = VideoConfig(frames=args.frames)
            run_synthetic(
                kind, seed, video, args.out / "synthetic" / kind, args.data / kind, config, args.force
            )
    if args.still is not None:
        for seed, case in enumerate(args.still or ["held:box", "held:composite", "turntable:cylinder"], 10):
            motion, kind = case.split(":", 1)
            video = still_camera_config(motion, args.frames)
            name = f"{motion}-{kind.removeprefix('ycb:')}"
            run_synthetic(kind, seed, video, args.out / "still" / name, args.data / name, config, args.force)
    if args.lmo is not None:
        for obj in args.lmo or list_bop_objects(args.root, LMO_SCENE):
            run_lmo(
                args.root,
                obj,
                args.out / "lmo" / f"obj_{obj:02d}",
                args.lmo_bundles,
                TrackEvalConfig(method=args.method, tracker=tracker, baseline=not args.no_baseline),
                args.force,
            )
    text, summary = summarize(args.out)
    title = "Tracking benchmark (`onepose eval --track`, no GT box)"
    write_results(args.out, "summary", title, text, summary, summary["machine"], args.note)
    print(text)
    print(f"\n{time.perf_counter() - t0:.0f} s; wrote {args.out / 'summary.md'}")


if __name__ == "__main__":
    main()
