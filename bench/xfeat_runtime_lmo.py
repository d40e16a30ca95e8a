"""Avg + NN with XFeat's network under torch and under ONNX Runtime: same bundles, same frames, on LM-O and
the held-out synthetic objects.

    python bench/xfeat_runtime_lmo.py --bundles outputs/bench-pnp --out bench/results/xfeat_runtime

The LM-O bundles are bench/pnp.py's (one per object, obj_XX.safetensors; built here when missing), upright
and turned by 90 deg; the synthetic objects are bench/pnp.py's held-out set (`--synthetic N` objects, 16
queries each, rendered and mapped under BUNDLES/synthetic when missing). Mean over objects of 5cm5deg,
1cm1deg and the per-object p50 of the frame and feature times; the runtimes take turns object by object.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import (
    REPO,
    default_root,
    machine_info,
    object_means,
    upright_and_turned_sets,
    write_results,
)

from onepose.evaluation.evaluate import EvalConfig, evaluate
from onepose.evaluation.view_change import change_view
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import set_xfeat_runtime

RUNTIMES = ("torch", "onnxruntime")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--bundles", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects (0: none)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/xfeat_runtime"))
    args = parser.parse_args()
    sets = upright_and_turned_sets(args.root, args.bundles, args.synthetic)
    runs: dict[tuple[str, str, str, str], dict] = {}
    for data, (cases, rolls) in sets.items():
        for name, case in cases.items():
            bundle = case.bundle()
            for roll in rolls:
                for runtime in RUNTIMES:  # in turn, object by object: a drifting machine slows both alike
                    set_xfeat_runtime(runtime)
                    config = EvalConfig(methods=["avg-nn"], num_overlays=0)
                    work = args.bundles / "runs" / f"runtime_{data}_{name.split()[0]}"
                    query = change_view(case.query, roll)
                    result = evaluate(case.scan, query, config, work, {}, {"xfeat": bundle})
                    r = result.methods["avg-nn"]
                    runs[(data, name, f"{roll:g}", runtime)] = {
                        "5cm5deg": r.metrics["5cm5deg"],
                        "1cm1deg": r.metrics["1cm1deg"],
                        "ms_total_p50": r.timing_ms["total_p50"],
                        "ms_features_p50": r.timing_ms["features_p50"],
                    }
    rows = object_means(sets, runs, RUNTIMES, "runtime")
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "lmo",
        "Avg + NN on LM-O (8 objects) and held-out synthetic objects, XFeat under torch and ONNX Runtime",
        table,
        {"rows": rows, "runs": {" ".join(k): v for k, v in runs.items()}},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
