"""Query crop size and keypoint count against accuracy and per-frame time, interleaved frame by frame.

    python bench/crop_size.py [--sizes 512 448 384 320] [--matched-sizes 448 384] [--keypoints 2048 1024]
        [--method avg-nn] [--objects 1 5 ...] [--synthetic 8] [--video-step 2] [--out bench/results/crop_size]

--sizes: the localizer's query crop against the default map (512 px mapping crops); --matched-sizes: maps
built from crops of that size (cached beside the default map), queried at the same size; --keypoints: the
query's top-k. Sets and cached maps are bench/pnp.py's: LM-O scene 2 (8 objects), the held-out synthetic
objects (32 queries each in another scene) and the 6 track videos (every --video-step-th frame); GT boxes.
Every frame runs every variant in turn, so a noisy machine slows them alike.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

from common import (
    DEFAULT_MAPPING,
    LMO_PROTOCOL,
    REPO,
    TRACK_VIDEOS,
    MapCase,
    default_root,
    lmo_cases,
    synthetic_cases,
    variant_rows,
    video_cases,
    write_results,
)

from onepose.core.sequence import PosedSequence
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import query_box
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import load_extractor
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.readers import list_bop_objects

SYNTHETIC_QUERIES = 32


@dataclass(frozen=True)
class Variant:
    map_size: int  # the mapping crop (512: the default map)
    query_size: int  # the localizer's crop
    keypoints: int  # the query's top-k

    @property
    def name(self) -> str:
        return f"map {self.map_size} px, query {self.query_size} px, {self.keypoints} keypoints"


def localizers(case: MapCase, method: str, variants: list[Variant]) -> dict[str, Localizer]:
    out = {}
    for v in variants:
        mapping = replace(DEFAULT_MAPPING, crop_size=v.map_size)
        bundle = case.bundle(mapping, "" if v.map_size == DEFAULT_MAPPING.crop_size else f"crop{v.map_size}")
        localizer = Localizer(bundle, method, LocalizeConfig(crop_size=v.query_size))
        localizer.extractor = load_extractor(replace(localizer.extractor.config, max_keypoints=v.keypoints))
        out[v.name] = localizer
    return out


def run_case(variants: dict[str, Localizer], query: PosedSequence) -> dict:
    rows = {name: {"t_err_cm": [], "R_err_deg": [], "ms": [], "features_ms": []} for name in variants}
    names = list(variants)
    for i in range(len(query)):
        image, box = query.load_image(i), query_box(query, i, "gt")
        for name in names[i % len(names) :] + names[: i % len(names)]:  # rotate who runs first
            result = variants[name](image, query.K[i], box)
            t_err, R_err = metrics.pose_errors(result.T_cam_obj, query.T_cam_obj[i])
            row = rows[name]
            row["t_err_cm"].append(t_err)
            row["R_err_deg"].append(R_err)
            row["ms"].append(result.timings_ms.total)
            row["features_ms"].append(result.timings_ms.features)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[512, 448, 384, 320], help="query crops on the default map"
    )
    parser.add_argument(
        "--matched-sizes", type=int, nargs="*", default=[448, 384], help="maps and queries at this crop"
    )
    parser.add_argument("--keypoints", type=int, nargs="+", default=[2048])
    parser.add_argument("--method", default="avg-nn")
    parser.add_argument("--objects", type=int, nargs="*", help="LM-O objects; default all 8")
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects")
    parser.add_argument("--video-step", type=int, default=2, help="every n-th frame of the videos")
    parser.add_argument("--videos", type=Path, default=REPO / "outputs" / "bench-track")
    parser.add_argument("--cache", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--out", type=Path, default=Path("bench/results/crop_size"))
    args = parser.parse_args()
    objects = args.objects or list_bop_objects(args.root, 2)
    sets = {
        f"LM-O scene 2 ({len(objects)} objects, {LMO_PROTOCOL})": lmo_cases(args.root, objects, args.cache),
        f"held-out synthetic ({args.synthetic} objects, {SYNTHETIC_QUERIES} queries each)": synthetic_cases(
            args.cache / "synthetic", args.synthetic, SYNTHETIC_QUERIES
        ),
        f"synthetic videos ({len(TRACK_VIDEOS)}, every {args.video_step}-th frame)": video_cases(
            args.videos, args.video_step
        ),
    }
    default = DEFAULT_MAPPING.crop_size
    variants = [Variant(default, s, k) for s in args.sizes for k in args.keypoints]
    variants += [Variant(s, s, k) for s in args.matched_sizes for k in args.keypoints]
    body = (
        f"{args.method}, GT boxes, the default mapping with its crop size as named. Accuracy: mean over"
        " objects; ms: the localizer's own stage timings, pooled over every frame."
    )
    data: dict = {"method": args.method, "sets": {}}
    for title, cases in sets.items():
        runs = {}
        for name, case in cases.items():
            runs[name] = run_case(localizers(case, args.method, variants), case.query)
            print(name, "done", flush=True)
        timings = {"features ms": "features_ms", "total ms": "ms"}
        rows = variant_rows(runs, [v.name for v in variants], timings)
        body += f"\n\n## {title}\n\n" + markdown_table(rows, list(rows[0]))
        data["sets"][title] = {"summary": rows, "objects": runs}
        print(title, "\n" + markdown_table(rows, list(rows[0])), flush=True)
    write_results(args.out, "results", f"Query crop size and keypoints ({args.method})", body, data)


if __name__ == "__main__":
    main()
