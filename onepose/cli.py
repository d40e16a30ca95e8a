"""Command line: `onepose map | localize | eval | render-demo | demo`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from onepose.core.bundle import BundleError, load_bundle, save_bundle
from onepose.core.memory import DEFAULT_KEEP_MB, keep_freed_memory
from onepose.core.scan import parse_scale
from onepose.core.sequence import DataError, PosedSequence, check_intrinsics, parse_intrinsics, read_image
from onepose.features.extractors import XFEAT_RUNTIMES, FeatureConfig, set_xfeat_runtime
from onepose.features.matching import PairMatcherConfig
from onepose.localization.guided import GuidedConfig
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.localization.pnp import PnPConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import (
    parse_slice,
    read_bop_scene,
    read_onepose_sequence,
    read_scan,
)
from onepose.readers.scan import REGISTERED, write_scan_manifest
from onepose.registration.register import register_scan
from onepose.registration.video import video_scan


def add_data_args(p: argparse.ArgumentParser, query: bool) -> None:
    p.add_argument(
        "--format", choices=["bop", "onepose", "scan"] + ([] if query else ["video"]), required=True
    )
    p.add_argument("--root", type=Path, help="bop: dataset root holding models/ and test/<scene>/")
    p.add_argument("--scene", type=int, help="bop: scene id")
    p.add_argument("--object", type=int, help="bop: object id")
    p.add_argument("--split", default="test", help="bop: split folder")
    p.add_argument("--map-seq", type=Path, help="onepose/scan: mapping sequence directory")
    p.add_argument("--map-frames", type=parse_slice, default=None, help="frame positions START:STOP:STEP")
    if query:
        p.add_argument("--query-seq", type=Path, help="onepose/scan: query sequence directory")
        p.add_argument(
            "--query-frames", type=parse_slice, default=None, help="frame positions START:STOP:STEP"
        )
        p.add_argument(
            "--query-roll",
            default="0",
            help="turn every query frame about its optical axis by DEG, or 'random' (a known change: the GT "
            "pose turns with it)",
        )
        p.add_argument(
            "--query-scale", type=float, default=1.0, help="downscale query frames by F (K scales with them)"
        )
        p.add_argument(
            "--query-whole-frame",
            action="store_true",
            help="with --query-roll: turn onto a canvas that keeps the whole frame, as a phone turned to "
            "portrait does (K's principal point moves with the canvas)",
        )


def read_data(args: argparse.Namespace, which: str) -> PosedSequence:
    frames = getattr(args, f"{which}_frames")
    if args.format == "bop":
        missing = [n for n in ("root", "scene", "object") if getattr(args, n) is None]
        if missing:
            raise SystemExit(f"--format bop needs --{' --'.join(missing)}")
        seq = read_bop_scene(args.root, args.scene, args.object, frames, args.split)
        return changed_query(args, seq) if which == "query" else seq
    seq_dir = getattr(args, f"{which}_seq")
    if seq_dir is None:
        raise SystemExit(f"--format {args.format} needs --{which}-seq")
    seq = read_onepose_sequence(seq_dir) if args.format == "onepose" else read_scan(seq_dir)
    seq = seq if frames is None else seq.subset(range(len(seq))[frames])
    return changed_query(args, seq) if which == "query" else seq


def dataset_info(args: argparse.Namespace) -> dict:
    """What results.json records of the data: its source and the query's view change."""
    keys = ("format", "scene", "object", "query_roll", "query_scale", "query_whole_frame")
    return {key: getattr(args, key) for key in keys}


def changed_query(args: argparse.Namespace, seq: PosedSequence) -> PosedSequence:
    from onepose.evaluation.view_change import change_view

    try:
        roll = args.query_roll if args.query_roll == "random" else float(args.query_roll)
        return change_view(seq, roll, args.query_scale, whole_frame=args.query_whole_frame)
    except ValueError as e:
        raise SystemExit(f"--query-roll / --query-scale: {e}") from None


def mapping_config(args: argparse.Namespace) -> MappingConfig:
    return MappingConfig(
        features=FeatureConfig(args.features, max_keypoints=args.max_keypoints),
        pair_matcher=None if args.pair_matcher is None else PairMatcherConfig(args.pair_matcher),
    )


def add_mapping_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--features", default="xfeat", help="xfeat | sift | aliked-n16 (mapping features)")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument(
        "--pair-matcher",
        choices=["lighterglue", "lightglue", "nn"],
        default=None,
        help="default: the feature's own",
    )


def localize_config(args: argparse.Namespace) -> LocalizeConfig:
    return LocalizeConfig(
        pnp=PnPConfig(threshold_px=args.pnp_threshold),
        rotations=(0, 1, 2, 3) if args.rotation_search else (0,),
        use_views=not args.no_views,
        guided=GuidedConfig() if args.guided else None,
    )


def add_localize_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--pnp-threshold",
        type=float,
        default=LocalizeConfig().pnp.threshold_px,
        help="RANSAC threshold in crop pixels, plus 1.5 image pixels x the crop's upsampling (at most 16)",
    )
    p.add_argument(
        "--rotation-search",
        action="store_true",
        help="try the crop in 4 quarter turns (objects rotated in the image), 4x the cost",
    )
    p.add_argument(
        "--no-views",
        action="store_true",
        help="match the scan's own descriptors only, not the bundle's turned view the query resembles",
    )
    p.add_argument(
        "--guided",
        action="store_true",
        help="once a pose is found, re-match near the projected points and re-solve (guided matching)",
    )


def cmd_map(args: argparse.Namespace) -> None:
    if args.format == "video":
        seq, report = register_video(args)
    else:
        seq, report = read_data(args, "map"), None
    bundle = build_bundle(seq, mapping_config(args))
    save_bundle(bundle, args.out)
    registration = {} if report is None else {"registration": report}
    print(
        json.dumps({"bundle": str(args.out), **bundle.mapping_stats, **registration}, indent=1, default=float)
    )


def register_video(args: argparse.Namespace) -> tuple[PosedSequence, dict]:
    """Frames of a plain video (or image folder) kept by motion, registered: poses, box, scale. The frames
    and the registered scan (registered.json, the scan layout) are written to --work."""
    if args.video is None:
        raise SystemExit("--format video needs --video FILE_OR_FOLDER")
    work = args.work or args.out.with_suffix("")
    K = None if args.intrinsics is None else parse_intrinsics(args.intrinsics, "--intrinsics")
    scale = parse_scale(args.board, args.known_dimension)
    scan = video_scan(args.video, work / "images", args.video.stem, K, scale)
    registration = register_scan(scan)
    seq = registration.sequence
    names = [str(p.relative_to(work)) for p in seq.image_paths]
    write_scan_manifest(
        work,
        seq.name,
        seq.box,
        names,
        seq.K,
        seq.T_cam_obj,
        frame_ids=seq.frame_ids,
        manifest_name=REGISTERED,
    )
    return seq, registration.report


def cmd_localize(args: argparse.Namespace) -> None:
    bundle = load_bundle(args.bundle)
    fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
    K = check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), "--intrinsics")
    box = None if args.box is None else np.array([float(v) for v in args.box.split(",")])
    image = read_image(args.image)
    result = Localizer(bundle, args.method, localize_config(args))(image, K, box)
    out = {
        "status": result.status,
        "T_cam_obj": None if result.T_cam_obj is None else result.T_cam_obj.tolist(),
        "num_keypoints": result.num_keypoints,
        "num_matches": result.num_matches,
        "num_inliers": result.num_inliers,
        "reprojection_error_px": result.reprojection_error,
        "timings_ms": result.timings_ms.measured(),
    }
    if args.overlay:
        from onepose.evaluation.viz import save_overlay

        save_overlay(
            args.overlay, image, K, None, result.T_cam_obj, bundle.box, f"{args.method}: {result.status}"
        )
    print(json.dumps(out, indent=1))
    if not result.success:
        sys.exit(3)


def query_breaks(args: argparse.Namespace, query_len: int) -> set[int]:
    """Query positions that start a new shot: the cut recorded in a synthetic video's video.json."""
    from onepose.synthetic.video import read_video_events

    events = read_video_events(args.query_seq) if args.format == "scan" and args.query_seq else None
    if not events or events.get("cut") is None:
        return set()
    positions = list(range(len(events["blur_px"])))
    if args.query_frames is not None:
        positions = positions[args.query_frames]
    cut = events["cut"]
    return {
        k for k, pos in enumerate(positions[:query_len]) if pos >= cut and (k == 0 or positions[k - 1] < cut)
    }


def cmd_eval_track(args: argparse.Namespace) -> None:
    from onepose.evaluation.track import TrackEvalConfig, evaluate_track, track_table
    from onepose.tracking.tracker import TrackerConfig

    if args.box is not None:
        raise SystemExit("onepose eval --track uses no GT or given box: drop --box")
    if args.method and len(args.method) > 1:
        raise SystemExit("onepose eval --track takes one --method")
    map_seq, query = read_data(args, "map"), read_data(args, "query")
    config = TrackEvalConfig(
        method=(args.method or ["avg-nn"])[0],
        mapping=mapping_config(args),
        tracker=TrackerConfig(localize=localize_config(args)),
        baseline=not args.no_baseline,
    )
    dataset = dataset_info(args)
    results = evaluate_track(
        map_seq, query, config, args.out, dataset, args.bundle, query_breaks(args, len(query))
    )
    print(track_table(results))
    print(f"\nwrote {args.out / 'results.json'}")


def cmd_eval(args: argparse.Namespace) -> None:
    from onepose.evaluation.evaluate import EvalConfig, evaluate, results_table

    if args.track:
        return cmd_eval_track(args)
    map_seq, query = read_data(args, "map"), read_data(args, "query")
    config = EvalConfig(
        methods=args.method or ["avg-nn"],
        box=args.box or "gt",
        mapping=mapping_config(args),
        localize=localize_config(args),
    )
    dataset = dataset_info(args)
    results = evaluate(map_seq, query, config, args.out, dataset)
    print(results_table(results))
    print(f"\nwrote {args.out / 'results.json'}")


def cmd_render_demo(args: argparse.Namespace) -> None:
    from onepose.synthetic.render import render_demo

    scan, query = render_demo(args.out, seed=args.seed)
    print(f"scan: {scan}\nquery: {query}")


def cmd_demo(args: argparse.Namespace) -> None:
    from onepose.evaluation.demo import run_demo

    run_demo(args.out, seed=args.seed, methods=args.method or None)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="onepose", description="One-shot object pose estimation without CAD models"
    )
    parser.add_argument(
        "--xfeat-runtime",
        choices=XFEAT_RUNTIMES,
        default="auto",
        help="what runs XFeat's network (auto: ONNX Runtime where the onnx extra is installed, as in the "
        "services)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("map", help="build a bundle from a posed scan, or from a plain video (--format video)")
    add_data_args(p, query=False)
    p.add_argument(
        "--video", type=Path, help="--format video: a video file or image folder, no poses, no box"
    )
    p.add_argument("--intrinsics", help="--format video: fx,fy,cx,cy of its frames; default: estimated")
    p.add_argument(
        "--board", help="--format video: scale from a ChArUco board, SXxSY:SQUARE_M:MARKER_M[:DICT]"
    )
    p.add_argument("--known-dimension", help="--format video: scale from one box side, AXIS=METRES")
    p.add_argument(
        "--work",
        type=Path,
        help="--format video: where frames and registered.json go (default: beside --out)",
    )
    add_mapping_args(p)
    p.add_argument("--out", type=Path, required=True, help="bundle file (.safetensors)")
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("localize", help="estimate the object pose in one image")
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--image", type=Path, required=True)
    p.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy of the image")
    p.add_argument("--box", help="x0,y0,x1,y1 of the object; default: the full frame")
    p.add_argument("--method", default="avg-nn")
    add_localize_args(p)
    p.add_argument("--overlay", type=Path, help="write an image with the predicted 3D box")
    p.set_defaults(func=cmd_localize)

    p = sub.add_parser("eval", help="map one sequence, localize another, report cm-deg / ADD and timings")
    add_data_args(p, query=True)
    add_mapping_args(p)
    p.add_argument(
        "--box", choices=["gt", "full", "given"], default=None, help="default gt; not with --track"
    )
    p.add_argument(
        "--method",
        action="append",
        help="[feature:]matcher, repeatable "
        "(avg-nn, avg-nn-oneway, gats, gats+avg-nn, avg-nn>gats+avg-nn, avg-attn, kmeans-nn, 2d2d-interval, "
        "2d2d-retrieval, sift:avg-nn, ...)",
    )
    add_localize_args(p)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument(
        "--track",
        action="store_true",
        help="query frames in order through the Tracker, no GT box; vs per-frame detection",
    )
    p.add_argument(
        "--bundle", type=Path, help="--track: reuse this bundle when it exists, else map and save it there"
    )
    p.add_argument(
        "--no-baseline", action="store_true", help="--track: skip the per-frame (detector + estimator) run"
    )
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render-demo", help="render the demo's synthetic scan and query sequence")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_render_demo)

    p = sub.add_parser("demo", help="render, map and localize a synthetic object end to end")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", action="append")
    p.set_defaults(func=cmd_demo)

    args = parser.parse_args(argv)
    # the services' allocator and feature runtime, so that timings here match theirs
    keep_freed_memory(DEFAULT_KEEP_MB)
    set_xfeat_runtime(args.xfeat_runtime)
    try:
        args.func(args)
    except (DataError, BundleError, ValueError) as e:
        print(f"onepose {args.command}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
