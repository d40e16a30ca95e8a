"""Diagnostic, not model selection: GATs' pose accuracy on LM-O against its match-confidence threshold.

The shipped threshold (0.1) was chosen on synthetic validation objects; this shows what it costs on real data.
Nothing here feeds back into the shipped model or its threshold.

    python bench/gats_threshold.py --objects 5 8 9 --out bench/results/gats-threshold
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import default_root, lmo_dataset, lmo_label, lmo_sequences, machine_info, write_results

from onepose.core.bundle import load_bundle
from onepose.evaluation.evaluate import EvalConfig, evaluate
from onepose.evaluation.viz import markdown_table
from onepose.localization.matchers import GATsMatcher, register_matcher
from onepose.models.gats import WEIGHTS_DIR

THRESHOLDS = [0.005, 0.02, 0.05, 0.1, 0.2]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--objects", type=int, nargs="+", default=[5, 8, 9])
    parser.add_argument("--bundles", type=Path, default=Path("bench/results/lmo-nn-mapping"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/gats-threshold"))
    args = parser.parse_args()
    methods = []
    for t in THRESHOLDS:
        register_matcher(
            f"gats@{t}", lambda feature, t=t: GATsMatcher(WEIGHTS_DIR / "gats_xfeat.safetensors", t)
        )
        methods.append(f"gats@{t}")
    rows = []
    for obj in args.objects:
        map_seq, query = lmo_sequences(args.root, obj)
        bundle = load_bundle(args.bundles / f"obj_{obj:02d}" / "bundles" / "xfeat.safetensors")
        results = evaluate(
            map_seq,
            query,
            EvalConfig(methods=methods, box="gt", num_overlays=0),
            args.out / f"obj_{obj:02d}",
            lmo_dataset(obj),
            {"xfeat": bundle},
        )
        for m, r in results.methods.items():
            rows.append(
                {
                    "object": lmo_label(obj),
                    "threshold": float(m.split("@")[1]),
                    **{k: r.metrics[k] for k in ("3cm3deg", "5cm5deg", "add_0.1d")},
                    "match precision": r.match_precision,
                    "correct matches": r.median_correct_matches,
                }
            )
    table = markdown_table(
        rows, ["object", "threshold", "3cm3deg", "5cm5deg", "add_0.1d", "match precision", "correct matches"]
    )
    info = machine_info()
    title = "Diagnostic: GATs on LM-O against the confidence threshold (NOT used to select the shipped 0.1)"
    write_results(args.out, "summary", title, table, {"machine": info, "rows": rows}, info)
    print(table)


if __name__ == "__main__":
    main()
