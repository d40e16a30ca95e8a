"""Turned and smaller LM-O queries (the novel-views protocol), with and without the map's augmented views.

    python bench/view_change.py --out bench/results/view_change [--objects 5 8] [--method avg-nn ...]

Every object of LM-O scene 2 is mapped once (frames 0:200:4, XFeat, mutual-NN pairs, the default
turned views) and queried on frames 2:200:4 with GT boxes, each frame turned about the principal point by
--rolls degrees or downscaled by --scales (onepose.evaluation.view_change: the GT pose and K follow
exactly); --whole-frame turns them onto a canvas that keeps the whole frame (a phone turned to portrait)
instead of the frame's own, which a quarter turn partly leaves. Each matcher runs twice on the same
bundle: matching the scan's own descriptors only ("plain") and matching the view the query resembles
("views"). Per object the runs go to OUT/obj_XX.json, so an
interrupted run resumes; OUT/summary.md and .json hold the mean over objects per condition.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from common import LMO_PROTOCOL, LMO_SCENE, REPO, default_root, lmo_sequences, machine_info, write_results

from onepose.core.bundle import load_bundle, save_bundle
from onepose.evaluation.evaluate import EvalConfig, evaluate
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.features.matching import PairMatcherConfig
from onepose.localization.localizer import LocalizeConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.mapping.views import rotation_views
from onepose.readers import list_bop_objects


def mapping(view_scales: list[float]) -> MappingConfig:
    """The default mapping, with turned views at every scale in view_scales (default: full size only)."""
    views = None if view_scales == [1.0] else rotation_views(45.0, scales=view_scales)
    return MappingConfig(pair_matcher=PairMatcherConfig("nn"), views=views)


def conditions(rolls: list[float], scales: list[float]) -> list[tuple[float, float]]:
    """Every roll at full size, then every scale upright."""
    return [(r, 1.0) for r in rolls] + [(0.0, s) for s in scales if s != 1]


def run_object(
    root: Path,
    obj: int,
    out: Path,
    bundles: Path,
    methods: list[str],
    grid: list[tuple[float, float]],
    config: MappingConfig,
    whole_frame: bool = False,
) -> dict:
    path = out / f"obj_{obj:02d}.json"
    runs = json.loads(path.read_text()) if path.is_file() else {}
    map_seq, query = lmo_sequences(root, obj)
    bundle_path = bundles / f"obj_{obj:02d}.safetensors"
    if bundle_path.is_file():
        bundle = load_bundle(bundle_path)
    else:
        t0 = time.perf_counter()
        bundle = build_bundle(map_seq, config)
        save_bundle(bundle, bundle_path)
        runs["mapping_s"] = time.perf_counter() - t0
    runs["mapping"] = bundle.mapping_stats
    for roll, scale in grid:
        changed = change_view(query, roll, scale, whole_frame=whole_frame)
        for method in methods:
            for use_views in (False, True):
                key = f"{method} {'views' if use_views else 'plain'} roll={roll:g} scale={scale:g}"
                if key in runs:
                    continue
                config = EvalConfig(
                    methods=[method],
                    localize=replace(LocalizeConfig(), use_views=use_views),
                    mapping=config,
                    num_overlays=0,
                )
                work = bundles / "runs" / f"obj_{obj:02d}"
                result = evaluate(map_seq, changed, config, work, {}, {"xfeat": bundle}).methods[method]
                runs[key] = {
                    "method": method,
                    "views": use_views,
                    "roll": roll,
                    "scale": scale,
                    **{k: result.metrics[k] for k in ("1cm1deg", "3cm3deg", "5cm5deg", "add_0.1d")},
                    "ms_total_p50": result.timing_ms["total_p50"],
                    "ms_matching_p50": result.timing_ms["matching_p50"],
                }
                path.write_text(json.dumps(runs, indent=1))
                print(obj, key, f"5cm5deg {runs[key]['5cm5deg']:.3f}", flush=True)
    return runs


def summarize(per_object: dict[int, dict], methods: list[str], grid: list[tuple[float, float]]) -> tuple:
    rows, data = [], {"objects": per_object, "mean": {}, "machine": machine_info()}
    for method in methods:
        for roll, scale in grid:
            row = {"method": method, "roll": roll, "scale": scale}
            for mode in ("plain", "views"):
                key = f"{method} {mode} roll={roll:g} scale={scale:g}"
                found = [runs[key] for runs in per_object.values() if key in runs]
                if not found:
                    continue
                for metric in ("1cm1deg", "5cm5deg", "ms_total_p50"):
                    row[f"{mode} {metric}"] = float(np.mean([r[metric] for r in found]))
                row["objects"] = len(found)
                data["mean"][key] = {k: row[f"{mode} {k}"] for k in ("1cm1deg", "5cm5deg", "ms_total_p50")}
            rows.append(row)
    columns = ["method", "roll", "scale", "objects"] + [
        f"{mode} {m}" for mode in ("plain", "views") for m in ("1cm1deg", "5cm5deg", "ms_total_p50")
    ]
    return markdown_table(rows, columns), data


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--out", type=Path, default=Path("bench/results/view_change"))
    parser.add_argument("--bundles", type=Path, default=REPO / "outputs" / "bench-view-change")
    parser.add_argument("--objects", type=int, nargs="*")
    parser.add_argument("--method", action="append")
    parser.add_argument("--rolls", type=float, nargs="*", default=[0, 45, 90, 180])
    parser.add_argument("--scales", type=float, nargs="*", default=[0.5])
    parser.add_argument(
        "--view-scales",
        type=float,
        nargs="*",
        default=[1.0],
        help="map turned views at these scales too (e.g. 1 0.5); keep --bundles apart per setting",
    )
    parser.add_argument(
        "--whole-frame", action="store_true", help="turn queries onto a canvas that keeps the whole frame"
    )
    args = parser.parse_args()
    if not (args.root / "test" / f"{LMO_SCENE:06d}").is_dir():
        sys.exit(
            f"LM-O scene {LMO_SCENE} not found under {args.root}: set ONEPOSE_SHARED_DATA or pass --root"
        )
    methods = args.method or ["avg-nn", "gats"]
    grid = conditions(args.rolls, args.scales)
    objects = args.objects or list_bop_objects(args.root, LMO_SCENE)
    args.out.mkdir(parents=True, exist_ok=True)
    config = mapping(args.view_scales)
    per_object = {
        obj: run_object(args.root, obj, args.out, args.bundles, methods, grid, config, args.whole_frame)
        for obj in objects
    }
    table, data = summarize(per_object, methods, grid)
    title = (
        f"LM-O scene {LMO_SCENE}, GT boxes, {LMO_PROTOCOL}, queries turned"
        f"{' (whole frame kept)' if args.whole_frame else ''} / downscaled: "
        "plain map descriptors vs the map's augmented views"
    )
    write_results(args.out, "summary", title, table, data, data["machine"])
    print(table)


if __name__ == "__main__":
    main()
