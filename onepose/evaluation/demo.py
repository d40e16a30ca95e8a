"""End-to-end demo on a rendered object: render scan + test sequence, map, localize every test frame."""

from __future__ import annotations

import time
from pathlib import Path

from onepose.evaluation.evaluate import EvalConfig, evaluate, results_table
from onepose.evaluation.results import EvalResults
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo

DEMO_METHODS = ["avg-nn", "gats", "2d2d-retrieval"]


def run_demo(out_dir: Path | str, seed: int = 0, methods: list[str] | None = None) -> EvalResults:
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    scan_dir, query_dir = render_demo(out_dir / "data", seed=seed)
    scan, query = read_scan(scan_dir), read_scan(query_dir)
    print(
        f"rendered {len(scan)} scan frames and {len(query)} test frames of '{scan.name}' "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    results = evaluate(
        scan,
        query,
        EvalConfig(methods=methods or DEMO_METHODS, box="gt"),
        out_dir,
        {"format": "scan", "seed": seed},
    )
    stats = results.mapping["xfeat"]
    print(
        f"map: {stats['points']} points from {stats['images']} images, "
        f"mean track length {stats['mean_track_length']:.1f}, {stats['seconds']:.1f} s"
    )
    print(results_table(results))
    print(
        f"\nresults: {out_dir / 'results.json'}  overlays: {out_dir / 'overlays'}  "
        f"plot: {out_dir / 'accuracy.png'}"
    )
    return results
