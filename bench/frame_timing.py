"""Per-frame time of several matchers on the same LM-O frames, interleaved frame by frame so that a shared or
noisy machine slows every method alike (GT boxes, one object, prebuilt NN map).

    python bench/frame_timing.py --object 5 --bundle bench/results/lmo-nn-mapping/obj_05/bundles/xfeat.safetensors
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from lmo import default_root  # noqa: E402

from onepose.core.bundle import load_bundle
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import machine_info, query_box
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
    query = read_bop_scene(args.root, 2, args.object, slice(2, 200, 4))
    bundle = load_bundle(args.bundle)
    localizers = {m: Localizer(bundle, m) for m in args.methods}
    image0 = query.load_image(0)
    for localize in localizers.values():  # warm-up and per-bundle preparation
        localize(image0, query.K[0], query_box(query, 0, "gt"))
    timings: dict[str, list[dict]] = {m: [] for m in args.methods}
    for i in range(len(query)):
        image = query.load_image(i)
        for m, localize in localizers.items():
            timings[m].append(localize(image, query.K[i], query_box(query, i, "gt")).timings_ms)
    rows = [
        {"method": m, **{f"ms {s} p50": metrics.percentiles([t[s] for t in ts])["p50"] for s in STAGES}}
        for m, ts in timings.items()
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    table = markdown_table(rows, list(rows[0]))
    (args.out / f"obj_{args.object:02d}.json").write_text(
        json.dumps({"machine": info, "object": args.object, "frames": len(query), "rows": rows}, indent=1)
    )
    (args.out / f"obj_{args.object:02d}.md").write_text(
        f"# Per-frame time, LM-O object {args.object}, {len(query)} frames, methods interleaved per frame\n\n"
        f"Command: `python bench/frame_timing.py --object {args.object} --bundle {args.bundle}`\n\nMachine: {info}\n\n{table}\n"
    )
    print(table)


if __name__ == "__main__":
    main()
