"""GATs with its per-frame layers in fp32 and in bf16, next to Avg + NN: same bundles, same frames, on LM-O
and the held-out synthetic objects.

    python bench/gats_precision.py --bundles outputs/bench-pnp --out bench/results/gats_precision

The bundles and queries are bench/xfeat_runtime_lmo.py's: LM-O (one bundle per object, built when missing),
upright and turned by 90 deg, and `--synthetic N` held-out synthetic objects; GT boxes. The three variants
take turns frame by frame, as in bench/frame_timing.py, so that a noisy machine slows all alike. Per
variant: the mean over objects of 5cm5deg, 3cm3deg and 1cm1deg, and of the per-object p50 of the frame time
and of its matching stage. bf16 is `gats` under torch's CPU autocast (the matrix products in bfloat16, the map
encoding and the dual-softmax in fp32), registered here as the matcher `gats-bf16`; it can only pay where the
CPU multiplies bfloat16 in hardware (AVX512-BF16, AMX: the results record whether this one does).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from common import (
    REPO,
    default_root,
    interleaved_frames,
    machine_info,
    object_means,
    success_rates,
    upright_and_turned_sets,
    write_results,
)

from onepose.evaluation import metrics
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import Features, set_xfeat_runtime
from onepose.localization.localizer import Localizer
from onepose.localization.matchers import Correspondences, GATsMatcher, register_matcher
from onepose.models.gats import WEIGHTS_DIR, dual_softmax_matches

VARIANTS = {"avg-nn fp32": "avg-nn", "gats fp32": "gats", "gats bf16": "gats-bf16"}


class BF16GATsMatcher(GATsMatcher):
    """GATsMatcher with its per-frame layers under bf16 autocast."""

    @torch.no_grad()
    def __call__(self, query: Features, bundle) -> Correspondences:
        if len(query) == 0 or len(bundle.points3d) == 0:
            return Correspondences.empty()
        inputs, encoded_map = self.inputs(bundle)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            similarity = self.model.similarity(
                torch.from_numpy(query.descriptors).float()[None], *inputs, encoded_map=encoded_map
            )
        matches, scores = dual_softmax_matches(similarity[0].float(), self.threshold)
        return Correspondences(matches[:, 0], matches[:, 1], scores)


def bf16_gats(feature_name: str) -> BF16GATsMatcher:
    assert feature_name == "xfeat", "the shipped GATs weights take XFeat descriptors"
    return BF16GATsMatcher(WEIGHTS_DIR / "gats_xfeat.safetensors")


def native_bf16() -> bool:
    capabilities = torch.cpu.get_capabilities()
    return bool(capabilities.get("avx512_bf16") or capabilities.get("amx_bf16"))


def interleaved(bundle, query) -> dict[str, dict]:
    """Per variant: success rates and the p50 frame and matching ms over the query's frames."""
    localizers = {name: Localizer(bundle, method) for name, method in VARIANTS.items()}
    return {
        name: {
            **success_rates(metrics.frame_errors(run["records"])),
            "ms_total_p50": float(np.median([t["total"] for t in run["timings"]])),
            "ms_matching_p50": float(np.median([t["matching"] for t in run["timings"]])),
        }
        for name, run in interleaved_frames(query, localizers).items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--bundles", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects (0: none)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/gats_precision"))
    args = parser.parse_args()
    set_xfeat_runtime("auto")  # as the services run it
    register_matcher("gats-bf16", bf16_gats)
    sets = upright_and_turned_sets(args.root, args.bundles, args.synthetic)
    runs: dict[tuple[str, str, str, str], dict] = {}
    for data, (cases, rolls) in sets.items():
        for name, case in cases.items():
            bundle = case.bundle()
            for roll in rolls:
                for variant, result in interleaved(bundle, change_view(case.query, roll)).items():
                    runs[(data, name, f"{roll:g}", variant)] = result
                    print(data, name, f"{roll:g}", variant, {k: round(v, 3) for k, v in result.items()})
    rows = object_means(sets, runs, VARIANTS, "variant")
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "results",
        "GATs' per-frame layers in fp32 and bf16, next to Avg + NN, on LM-O (8 objects) and held-out "
        "synthetic objects",
        table,
        {"rows": rows, "runs": {" ".join(k): v for k, v in runs.items()}, "native_bf16": native_bf16()},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
