"""Choose a trained GATs file's match threshold by pose accuracy on synthetic validation objects.

Training keeps the checkpoint with the best match F1 against strict 3 px assignments (`train.validate`). The
threshold that gives the best *poses* can differ: the localizer's PnP samples matches in decreasing confidence
order (PROSAC), so low-confidence matches add inliers without drowning the confident ones. This sweeps the
threshold over the validation split's objects (never trained on; rendered with images and mapped as the
mapper does, cached in --data), localizing every query with its ground-truth box, and writes the threshold
with the best mean of the 1/3/5 cm-deg success rates into the weights file's config.

    python -m onepose.training.operating_point --weights onepose/weights/gats_xfeat.safetensors \
        --data outputs/gats-operating-point
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from safetensors import safe_open
from tqdm import tqdm

from onepose.core.bundle import Bundle, load_bundle, save_bundle
from onepose.core.geometry import object_crop_box
from onepose.core.sequence import PosedSequence
from onepose.evaluation.metrics import summarize
from onepose.localization.localizer import Localizer
from onepose.localization.matchers.gats import GATsMatcher
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.models.gats import load_model, save_model
from onepose.readers import read_scan
from onepose.training.data import TrainingDataConfig, object_seed, render_object_scans

THRESHOLDS = (0.01, 0.02, 0.05, 0.1, 0.2)
METRICS = ("1cm1deg", "3cm3deg", "5cm5deg")


def validation_objects(data: Path, count: int, queries: int) -> list[tuple[Bundle, PosedSequence]]:
    """(bundle, query sequence) of the validation split's first `count` objects, rendered and mapped when
    missing."""
    objects = []
    for i in tqdm(range(count), desc="validation objects", unit="obj"):
        folder = data / f"val_{i:03d}"
        if not (folder / "query" / "scan.json").is_file():
            render_object_scans(object_seed("val", i), folder, TrainingDataConfig(n_query=queries))
        bundle_path = folder / "bundle.safetensors"
        if not bundle_path.is_file():
            save_bundle(build_bundle(read_scan(folder / "scan"), MappingConfig()), bundle_path)
        objects.append((load_bundle(bundle_path), read_scan(folder / "query")))
    return objects


def pose_accuracy(
    weights: Path, threshold: float, objects: list[tuple[Bundle, PosedSequence]]
) -> dict[str, float]:
    """Success rates over all validation queries of the GATs localizer at one threshold (GT boxes)."""
    records = []
    for bundle, query in objects:
        # the registry's matchers load the shipped files at their stored threshold: this one is swept
        localizer = Localizer(bundle, "avg-nn")
        localizer.matcher = GATsMatcher(weights, threshold)
        for i in range(len(query)):
            box = object_crop_box(query.K[i], query.T_cam_obj[i], query.box)
            result = localizer(query.load_image(i), query.K[i], box)
            records.append((result.T_cam_obj, query.T_cam_obj[i]))
    metrics = summarize(records, None)["metrics"]
    return {k: metrics[k] for k in METRICS}


def choose_threshold(
    weights: Path, objects: list[tuple[Bundle, PosedSequence]], thresholds: tuple[float, ...]
) -> tuple[float, dict[str, dict[str, float]]]:
    """The threshold with the best mean success rate, and every threshold's rates."""
    sweep = {}
    for t in tqdm(thresholds, desc=weights.name, unit="threshold"):
        sweep[str(t)] = pose_accuracy(weights, t, objects)
    best = max(thresholds, key=lambda t: np.mean(list(sweep[str(t)].values())))
    return best, sweep


def write_threshold(weights: Path, threshold: float, record: dict) -> None:
    """Store the threshold in the file's config, the sweep next to the training record."""
    with safe_open(str(weights), "pt") as f:
        info = json.loads(f.metadata().get("info", "{}"))
    model = load_model(weights)
    model.config = replace(model.config, match_threshold=threshold)
    tmp = save_model(model, weights.with_name(weights.name + ".tmp"), {**info, "operating_point": record})
    tmp.replace(weights)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--weights", type=Path, nargs="+", required=True)
    parser.add_argument("--data", type=Path, required=True, help="validation renders and bundles (cache)")
    parser.add_argument("--objects", type=int, default=12)
    parser.add_argument("--queries", type=int, default=32, help="query views per validation object")
    parser.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    args = parser.parse_args()
    objects = validation_objects(args.data, args.objects, args.queries)
    for weights in args.weights:
        best, sweep = choose_threshold(weights, objects, tuple(args.thresholds))
        record = {
            "objects": args.objects,
            "queries": sum(len(q) for _, q in objects),
            "threshold": best,
            "sweep": sweep,
        }
        write_threshold(weights, best, record)
        print(weights, json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
