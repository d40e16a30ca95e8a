"""Avg + NN on LM-O with XFeat's network under torch and under ONNX Runtime: same bundles, same frames.

    python bench/xfeat_runtime_lmo.py --bundles outputs/bench-view-change --out bench/results/xfeat_runtime

The bundles are bench/view_change.py's (one per object, obj_XX.safetensors). Upright and turned by 90 deg;
mean over the 8 objects of 5cm5deg, 1cm1deg and the per-object p50 of the frame and feature times.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import REPO, default_root, lmo_sequences, machine_info, write_results

from onepose.core.bundle import load_bundle
from onepose.evaluation.evaluate import EvalConfig, evaluate
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import set_xfeat_runtime

OBJECTS = (1, 5, 6, 8, 9, 10, 11, 12)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--bundles", type=Path, default=REPO / "outputs" / "bench-view-change")
    parser.add_argument("--out", type=Path, default=Path("bench/results/xfeat_runtime"))
    args = parser.parse_args()
    runs: dict[str, dict] = {}
    for runtime in ("torch", "onnxruntime"):
        set_xfeat_runtime(runtime)
        for obj in OBJECTS:
            map_seq, query = lmo_sequences(args.root, obj)
            bundle = load_bundle(args.bundles / f"obj_{obj:02d}.safetensors")
            for roll in (0.0, 90.0):
                config = EvalConfig(methods=["avg-nn"], num_overlays=0)
                work = args.bundles / "runs" / f"runtime_{obj:02d}"
                result = evaluate(map_seq, change_view(query, roll), config, work, {}, {"xfeat": bundle})
                r = result.methods["avg-nn"]
                runs[f"{runtime} {obj} {roll:g}"] = {
                    "5cm5deg": r.metrics["5cm5deg"],
                    "1cm1deg": r.metrics["1cm1deg"],
                    "ms_total_p50": r.timing_ms["total_p50"],
                    "ms_features_p50": r.timing_ms["features_p50"],
                }
    rows = []
    for runtime in ("torch", "onnxruntime"):
        for roll in ("0", "90"):
            found = [v for k, v in runs.items() if k.startswith(f"{runtime} ") and k.endswith(f" {roll}")]
            rows.append(
                {
                    "runtime": runtime,
                    "roll": roll,
                    **{m: float(np.mean([f[m] for f in found])) for m in found[0]},
                }
            )
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "lmo",
        "Avg + NN on LM-O (8 objects), XFeat under torch and ONNX Runtime",
        table,
        {"rows": rows, "runs": runs},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
