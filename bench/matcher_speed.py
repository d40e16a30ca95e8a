"""2D-3D matcher speed alone: ms per query against the number of 3D points, with 1000 query keypoints.

    python bench/matcher_speed.py --out bench/results/matcher_speed [--threads 2]

Inputs are random unit descriptors with tracks of 2-8 leaves (matching cost does not depend on the values).
Each matcher sees the bundle once before timing, so its per-bundle preparation (leaf sampling, K-Means) is
excluded, as in a long-running localizer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from common import machine_info, write_results

from onepose.core.bundle import Bundle
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import Features
from onepose.localization.matchers import load_matcher

POINTS = [500, 1000, 2000, 3000, 4000, 5000]
MATCHERS = ["gats", "avg-attn", "avg-nn", "kmeans-nn"]


def unit(rng: np.random.Generator, *shape: int) -> np.ndarray:
    x = rng.standard_normal(shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def random_bundle(num_points: int, rng: np.random.Generator, dim: int = 64) -> Bundle:
    lengths = rng.integers(2, 9, num_points)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    track = unit(rng, int(offsets[-1]), dim)
    mean = np.add.reduceat(track, offsets[:-1], axis=0)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    none = np.zeros(0, np.int32)
    return Bundle(
        points3d=rng.standard_normal((num_points, 3)).astype(np.float32),
        point_descriptors=mean,
        track_offsets=offsets,
        track_images=np.zeros(len(track), np.int32),
        track_keypoints=np.zeros(len(track), np.int32),
        track_descriptors=track,
        view_track_descriptors=np.zeros((0, len(track), dim), np.float16),
        image_offsets=np.zeros(1, np.int64),
        keypoints=np.zeros((0, 2), np.float32),
        descriptors=np.zeros((0, dim), np.float16),
        keypoint_point3d=none,
        image_K=np.zeros((0, 3, 3)),
        image_T_cam_obj=np.zeros((0, 4, 4)),
        image_global=np.zeros((0, 1), np.float32),
        vlad_codebook=np.zeros((1, dim), np.float32),
        box_min=-np.ones(3),
        box_max=np.ones(3),
        meta={"features": {"name": "xfeat"}},
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/matcher_speed"))
    parser.add_argument("--keypoints", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--matcher", action="append")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    query = Features(
        rng.uniform(0, 512, (args.keypoints, 2)).astype(np.float32),
        unit(rng, args.keypoints, 64),
        np.ones(args.keypoints, np.float32),
        (512, 512),
    )
    names = args.matcher or MATCHERS
    matchers = {name: load_matcher(name, "xfeat") for name in names}
    rows = []
    for num_points in POINTS:
        bundle = random_bundle(num_points, rng)
        row = {"points": num_points}
        for name, matcher in matchers.items():
            matcher(query, bundle)  # warm-up and per-bundle preparation
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                matcher(query, bundle)
                times.append((time.perf_counter() - t0) * 1000)
            row[f"{name} ms p50"] = float(np.median(times))
        rows.append(row)
        print(row, flush=True)
    info = {**machine_info(), "torch_threads": torch.get_num_threads()}
    table = markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "results",
        f"2D-3D matching time per query, {args.keypoints} query keypoints (median of {args.repeats})",
        table,
        {"machine": info, "keypoints": args.keypoints, "rows": rows},
        info,
    )
    print(table)


if __name__ == "__main__":
    main()
