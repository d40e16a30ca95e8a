"""Matchers that give the PnP more matches, against Avg + NN and GATs alone: GATs and Avg + NN pooled into
one PnP (`gats+avg-nn`, onepose.localization.matchers.union) and one-way Avg + NN (`avg-nn-oneway`: every
keypoint's nearest point, the 512 most similar, no mutual check). Same bundles, same frames, on LM-O and the
held-out synthetic objects.

    python bench/matcher_union.py --bundles outputs/bench-pnp --out bench/results/matcher_union

The bundles and queries are bench/xfeat_runtime_lmo.py's: LM-O (one bundle per object, built when missing),
upright and turned by 90 deg, and `--synthetic N` held-out synthetic objects; GT boxes. The matchers take
turns frame by frame. Per matcher: the mean over objects of 1cm1deg, 3cm3deg and 5cm5deg, and of the
per-object p50 of the frame time. The row "better of the two, by GT" takes, per frame, whichever of GATs and
Avg + NN alone is closer to the ground truth: not a method (it reads the answer), but the bound that
pooling their matches aims at (when both are run). `--methods` runs a subset, e.g. the escalating
`avg-nn>gats+avg-nn` (Avg + NN, the pooled matcher where Avg + NN's pose keeps under 30 inliers) against
the two it is made of:

    python bench/matcher_union.py --bundles outputs/bench-pnp --out bench/results/matcher_union/escalating \
        --methods avg-nn gats+avg-nn "avg-nn>gats+avg-nn"
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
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
from onepose.features.extractors import set_xfeat_runtime
from onepose.localization.localizer import Localizer

METHODS = ("avg-nn", "avg-nn-oneway", "gats", "gats+avg-nn", "avg-nn>gats+avg-nn")
BOUND = "better of the two, by GT"


def compared(bundle, query, methods: tuple[str, ...]) -> dict[str, dict]:
    """Per matcher (and the bound, when both of its matchers run): success rates and the p50 frame ms over
    the query's frames."""
    runs = interleaved_frames(query, {method: Localizer(bundle, method) for method in methods})
    errors = {method: metrics.frame_errors(run["records"]) for method, run in runs.items()}
    out = {
        method: {
            **success_rates(errors[method]),
            "ms_total_p50": float(np.median([t["total"] for t in run["timings"]])),
        }
        for method, run in runs.items()
    }
    if not {"avg-nn", "gats"} <= set(methods):
        return out
    worst = {
        m: np.nan_to_num(np.maximum(errors[m]["t_err_cm"], errors[m]["R_err_deg"]), nan=np.inf)
        for m in ("avg-nn", "gats")
    }
    better = {
        k: np.where(worst["gats"] < worst["avg-nn"], errors["gats"][k], errors["avg-nn"][k])
        for k in ("t_err_cm", "R_err_deg")
    }
    out[BOUND] = {**success_rates(better), "ms_total_p50": float("nan")}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--bundles", type=Path, default=REPO / "outputs" / "bench-pnp")
    parser.add_argument("--synthetic", type=int, default=8, help="held-out synthetic objects (0: none)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/matcher_union"))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    args = parser.parse_args()
    methods = tuple(args.methods)
    set_xfeat_runtime("auto")  # as the services run it
    sets = upright_and_turned_sets(args.root, args.bundles, args.synthetic)
    runs: dict[tuple[str, str, str, str], dict] = {}
    for data, (cases, rolls) in sets.items():
        for name, case in cases.items():
            bundle = case.bundle()
            for roll in rolls:
                for method, result in compared(bundle, change_view(case.query, roll), methods).items():
                    runs[(data, name, f"{roll:g}", method)] = result
                    print(data, name, f"{roll:g}", method, {k: round(v, 3) for k, v in result.items()})
    shown = (*methods, BOUND) if {"avg-nn", "gats"} <= set(methods) else methods
    rows = object_means(sets, runs, shown, "matcher")
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "results",
        "Pooled and one-way matches against Avg + NN and GATs alone, on LM-O (8 objects) and held-out "
        "synthetic objects",
        table,
        {"rows": rows, "runs": {" ".join(k): v for k, v in runs.items()}},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
