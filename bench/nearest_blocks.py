"""Nearest neighbours between descriptors in blocks of rows against the whole similarity matrix at once.

    python bench/nearest_blocks.py --out bench/results/nearest_blocks [--repeats 30]

`onepose.features.matching.nearest_neighbours` (every matcher's and the detector's nearest-neighbour search)
computes a similarity matrix of more than WHOLE_ELEMENTS BLOCK_ELEMENTS at a time, and a smaller one whole.
"whole" is the same function with one block, as the code did before 93c0c28; "blocks" always in blocks; the
column "library" says which of the two the library's rule takes at that size. Sizes: query keypoints of an
estimator crop (2,048) and of the detector's frame descriptions at 1024 and 1536 px (8,192 and 15,458: a
640 x 480 LM-O frame), against maps of 520, 2,376 (LM-O's eggbox and can) and 8,000 points; with and without
the column maxima that a mutual check needs. The two take turns call by call, on random unit descriptors
(the cost does not depend on their values).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from common import machine_info, write_results

from onepose.evaluation.viz import markdown_table
from onepose.features import matching

ROWS = [2048, 8192, 15458]
COLUMNS = [520, 2376, 8000]
WHOLE = 2**62  # one block: the whole matrix


def unit(rng: np.random.Generator, rows: int, dim: int) -> torch.Tensor:
    x = rng.standard_normal((rows, dim)).astype(np.float32)
    return torch.from_numpy(x / np.linalg.norm(x, axis=1, keepdims=True))


def time_call(block_elements: int, d0: torch.Tensor, d1: torch.Tensor, column_max: bool) -> float:
    """ms of one search with blocks of `block_elements` similarities, whatever the matrix's size."""
    matching.BLOCK_ELEMENTS, matching.WHOLE_ELEMENTS = block_elements, 0
    t0 = time.perf_counter()
    matching.nearest_neighbours(d0, d1, column_max=column_max)
    return (time.perf_counter() - t0) * 1000


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/nearest_blocks"))
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    blocks, whole_up_to = matching.BLOCK_ELEMENTS, matching.WHOLE_ELEMENTS
    rng = np.random.default_rng(0)
    rows = []
    for num_rows in ROWS:
        for num_columns in COLUMNS:
            d0 = unit(rng, num_rows, 64)
            d1 = unit(rng, num_columns, 64)
            for column_max in (False, True):
                times: dict[str, list[float]] = {"whole": [], "blocks": []}
                for repeat in range(args.repeats + 1):
                    for label, elements in (("whole", WHOLE), ("blocks", blocks)):
                        ms = time_call(elements, d0, d1, column_max)
                        if repeat:  # the first call of each is a warm-up
                            times[label].append(ms)
                whole, blocked = (float(np.median(times[k])) for k in ("whole", "blocks"))
                row = {
                    "keypoints": num_rows,
                    "points": num_columns,
                    "column max": column_max,
                    "whole ms p50": whole,
                    "blocks ms p50": blocked,
                    "speed-up": whole / blocked,
                    "library": "whole" if num_rows * num_columns <= whole_up_to else "blocks",
                }
                rows.append(row)
                print(row, flush=True)
    matching.BLOCK_ELEMENTS, matching.WHOLE_ELEMENTS = blocks, whole_up_to
    info = {**machine_info(), "torch_threads": torch.get_num_threads()}
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "results",
        f"Nearest neighbours in blocks of {blocks} similarities against the whole matrix (the library: "
        f"whole up to {whole_up_to}) "
        f"(median of {args.repeats}, interleaved)",
        table,
        {"machine": info, "block_elements": blocks, "whole_elements": whole_up_to, "rows": rows},
        info,
    )
    print(table)


if __name__ == "__main__":
    main()
