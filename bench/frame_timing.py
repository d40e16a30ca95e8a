"""Per-frame time of several matchers on the same LM-O frames, interleaved frame by frame so that a shared or
noisy machine slows every method alike (GT boxes, one object, prebuilt NN map).

    python bench/frame_timing.py --object 5 --bundle outputs/bench-view-change/obj_05.safetensors
        [--variants views no-views rotation-search guided pycolmap-pnp] [--query-roll 90]
        [--runtimes torch onnxruntime]

Each method runs in each variant: with the bundle's turned views (the default), without them, with
test-time rotation search (4 quarter turns, no views: the answer before views), with guided
re-matching on top of the views, or with the views and the PnP before bench/pnp.py (pycolmap-pnp).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import LMO_QUERY_FRAMES, LMO_SCENE, default_root, machine_info, write_results

from onepose.core.bundle import load_bundle
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import query_box
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import XFEAT_RUNTIMES, set_xfeat_runtime
from onepose.localization.guided import GuidedConfig
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.localization.pnp import PnPConfig
from onepose.readers import read_bop_scene

STAGES = ("features", "matching", "pnp", "total")
VARIANTS = {
    "views": LocalizeConfig(),
    "no-views": LocalizeConfig(use_views=False),
    "rotation-search": LocalizeConfig(rotations=(0, 1, 2, 3), use_views=False),
    "guided": LocalizeConfig(guided=GuidedConfig()),
    # the PnP before bench/pnp.py: pycolmap's uniform LO-RANSAC, 10000 trials, a fixed 8 px threshold
    "pycolmap-pnp": LocalizeConfig(
        pnp=PnPConfig(backend="pycolmap", threshold_px=8.0, max_iterations=10000),
        image_threshold_px=0.0,
        hedge_iterations=1000,
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--object", type=int, default=5)
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--methods", nargs="*", default=["avg-nn", "gats", "avg-attn", "kmeans-nn"])
    parser.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), default=["views"])
    parser.add_argument("--query-roll", type=float, default=0.0, help="turn every query frame by DEG")
    parser.add_argument(
        "--runtimes", nargs="*", choices=XFEAT_RUNTIMES, default=["torch"], help="what runs XFeat's network"
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/frame_timing"))
    args = parser.parse_args()
    query = change_view(read_bop_scene(args.root, LMO_SCENE, args.object, LMO_QUERY_FRAMES), args.query_roll)
    bundle = load_bundle(args.bundle)
    localizers = {}
    for runtime in args.runtimes:
        set_xfeat_runtime(runtime)  # the extractors made from here on run on it
        suffix = f" {runtime}" if len(args.runtimes) > 1 else ""
        for m in args.methods:
            for v in args.variants:
                localizers[f"{m} {v}{suffix}"] = Localizer(bundle, m, VARIANTS[v])
    image0 = query.load_image(0)
    for localize in localizers.values():  # warm-up and per-bundle preparation
        localize(image0, query.K[0], query_box(query, 0, "gt"))
    timings: dict[str, list[dict]] = {m: [] for m in localizers}
    records: dict[str, list] = {m: [] for m in localizers}
    for i in range(len(query)):
        image = query.load_image(i)
        for m, localize in localizers.items():
            result = localize(image, query.K[i], query_box(query, i, "gt"))
            timings[m].append(result.timings_ms.measured())
            records[m].append((result.T_cam_obj, query.T_cam_obj[i]))
    rows = []
    for m, ts in timings.items():
        errors = metrics.frame_errors(records[m])
        worst = np.nan_to_num(np.maximum(errors["t_err_cm"], errors["R_err_deg"]), nan=np.inf)
        rows.append(
            {
                "method": m,
                **{f"ms {s} p50": metrics.percentiles([t[s] for t in ts])["p50"] for s in STAGES},
                "ms total p90": metrics.percentiles([t["total"] for t in ts])["p90"],
                "5cm5deg": float(np.mean(worst < 5)),
            }
        )
    info, table = machine_info(), markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        f"obj_{args.object:02d}" + (f"_roll{args.query_roll:g}" if args.query_roll else ""),
        f"Per-frame time, LM-O object {args.object}, {len(query)} frames turned by {args.query_roll:g} deg, "
        "methods interleaved per frame",
        table,
        {
            "machine": info,
            "object": args.object,
            "roll": args.query_roll,
            "frames": len(query),
            "runtimes": args.runtimes,
            "rows": rows,
        },
        info,
    )
    print(table)


if __name__ == "__main__":
    main()
