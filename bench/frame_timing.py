"""Per-frame time of several matchers on the same LM-O frames, interleaved frame by frame so that a shared or
noisy machine slows every method alike (GT boxes, one object, prebuilt NN map).

    python bench/frame_timing.py --object 5
        --bundle bench/results/lmo-nn-mapping/obj_05/bundles/xfeat.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import LMO_QUERY_FRAMES, LMO_SCENE, default_root, machine_info, write_results

from onepose.core.bundle import load_bundle
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import query_box
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.readers import read_bop_scene

STAGES = ("features", "matching", "pnp", "total")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--object", type=int, default=5)
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--methods", nargs="*", default=["avg-nn", "gats", "avg-attn", "kmeans-nn"])
    parser.add_argument("--out", type=Path, default=Path("bench/results/frame_timing"))
    args = parser.parse_args()
    query = read_bop_scene(args.root, LMO_SCENE, args.object, LMO_QUERY_FRAMES)
    bundle = load_bundle(args.bundle)
    localizers = {m: Localizer(bundle, m) for m in args.methods}
    image0 = query.load_image(0)
    for localize in localizers.values():  # warm-up and per-bundle preparation
        localize(image0, query.K[0], query_box(query, 0, "gt"))
    timings: dict[str, list[dict]] = {m: [] for m in args.methods}
    for i in range(len(query)):
        image = query.load_image(i)
        for m, localize in localizers.items():
            timings[m].append(localize(image, query.K[i], query_box(query, i, "gt")).timings_ms.measured())
    rows = [
        {"method": m, **{f"ms {s} p50": metrics.percentiles([t[s] for t in ts])["p50"] for s in STAGES}}
        for m, ts in timings.items()
    ]
    info, table = machine_info(), markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        f"obj_{args.object:02d}",
        f"Per-frame time, LM-O object {args.object}, {len(query)} frames, methods interleaved per frame",
        table,
        {"machine": info, "object": args.object, "frames": len(query), "rows": rows},
        info,
    )
    print(table)


if __name__ == "__main__":
    main()
