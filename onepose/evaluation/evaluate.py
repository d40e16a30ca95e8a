"""Evaluation: map a posed sequence, localize a query sequence with several methods,
write metrics and figures."""

from __future__ import annotations

import os
import platform
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from onepose.core import geometry
from onepose.core.bundle import Bundle, save_bundle
from onepose.core.geometry import object_crop_box
from onepose.core.sequence import PosedSequence
from onepose.evaluation import metrics, viz
from onepose.evaluation.results import EvalResults, MethodResult
from onepose.localization.localizer import LocalizationResult, LocalizeConfig, Localizer
from onepose.mapping.build import MappingConfig, build_bundle

BOX_MODES = ("gt", "full", "given")
CURVE_THRESHOLDS = np.arange(1, 11)


def parse_method(name: str) -> tuple[str, str]:
    """'[feature:]matcher' -> (feature, matcher); XFeat when no feature is named (e.g. 'sift:avg-nn')."""
    feature, _, matcher = name.rpartition(":")
    return feature or "xfeat", matcher


@dataclass
class EvalConfig:
    methods: list[str] = field(default_factory=lambda: ["avg-nn"])
    box: str = (
        "gt"  # gt: projected 3D box with the GT pose; full: whole frame; given: the sequence's 2D boxes
    )
    mapping: MappingConfig = field(default_factory=MappingConfig)
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    num_overlays: int = 8  # query frames drawn per method, evenly spaced


def machine_info() -> dict:
    cpu = platform.processor()
    try:
        cpu = next(
            line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def mapping_for(feature: str, base: MappingConfig) -> MappingConfig:
    """The base mapping config for another feature type, with that feature's default pair matcher."""
    if feature == base.features.name:
        return base
    return replace(base, features=replace(base.features, name=feature), pair_matcher=None)


def query_box(seq: PosedSequence, i: int, mode: str) -> np.ndarray | None:
    if mode == "gt":
        return object_crop_box(seq.K[i], seq.T_cam_obj[i], seq.box)
    if mode == "full":
        return None
    if seq.boxes2d is None or np.isnan(seq.boxes2d[i]).any():
        raise ValueError(
            f"{seq.name} frame {seq.frame_ids[i]}: --box given but the sequence has no 2D box for it"
        )
    return seq.boxes2d[i]


def correct_matches(
    result: LocalizationResult, bundle: Bundle, K: np.ndarray, T_gt: np.ndarray, config: LocalizeConfig
) -> int:
    """Matches whose 3D point reprojects with the GT pose within the PnP threshold (crop pixels)."""
    if result.correspondences is None or result.keypoints_image is None or not len(result.correspondences):
        return 0
    uv, _ = geometry.project(K, T_gt, bundle.points3d[result.correspondences.point_ids])
    crop_per_image_px = config.crop_size / (result.crop_box[2] - result.crop_box[0])
    error = np.linalg.norm(uv - result.keypoints_image, axis=1) * crop_per_image_px
    return int((error < config.pnp.threshold_px).sum())


def evaluate_method(
    bundle: Bundle,
    method: str,
    query: PosedSequence,
    config: EvalConfig,
    points: np.ndarray | None,
    out_dir: Path,
) -> tuple[dict, np.ndarray]:
    _, matcher = parse_method(method)
    localizer = Localizer(bundle, matcher, config.localize)
    records, timings, inliers, correct, precision = [], [], [], [], []
    overlay_ids = set(
        np.linspace(0, len(query) - 1, min(config.num_overlays, len(query))).round().astype(int).tolist()
    )
    for i in tqdm(range(len(query)), desc=method, unit="frame", leave=False):
        image = query.load_image(i)
        result = localizer(image, query.K[i], query_box(query, i, config.box))
        records.append((result.T_cam_obj, query.T_cam_obj[i]))
        timings.append(result.timings_ms.measured())
        inliers.append(result.num_inliers)
        n_correct = correct_matches(result, bundle, query.K[i], query.T_cam_obj[i], config.localize)
        correct.append(n_correct)
        if result.num_matches:
            precision.append(n_correct / result.num_matches)
        if i in overlay_ids:
            text = f"{method} {query.frame_ids[i]}: " + (
                f"{result.num_inliers} inliers" if result.success else result.status
            )
            viz.save_overlay(
                # a folder name every file system takes (`sift:avg-nn`, `avg-nn>gats+avg-nn`)
                out_dir / "overlays" / re.sub(r"[^\w.+-]", "_", method) / f"{query.frame_ids[i]}.jpg",
                image,
                query.K[i],
                query.T_cam_obj[i],
                result.T_cam_obj,
                query.box,
                text,
            )
    summary = metrics.summarize(records, query.diameter, points=points, symmetric=query.symmetric)
    summary["timing_ms"] = {
        f"{stage}_{p}": value
        for stage in (timings[0] if timings else [])
        for p, value in metrics.percentiles([t[stage] for t in timings]).items()
    }
    summary["median_inliers"] = float(np.median(inliers)) if inliers else None
    # matcher diagnostics against the GT pose, independent of RANSAC
    summary["median_correct_matches"] = float(np.median(correct)) if correct else None
    summary["match_precision"] = float(np.mean(precision)) if precision else None
    errors = metrics.frame_errors(records)
    return summary, np.maximum(errors["t_err_cm"], errors["R_err_deg"])


def evaluate(
    map_seq: PosedSequence,
    query: PosedSequence,
    config: EvalConfig,
    out_dir: Path | str,
    dataset: dict | None = None,
    bundles: dict[str, Bundle] | None = None,
) -> EvalResults:
    """bundles: prebuilt bundles by feature name (e.g. to compare matchers on one map);
    the others are built."""
    if config.box not in BOX_MODES:
        raise ValueError(f"unknown box mode {config.box!r}; choose one of {BOX_MODES}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    points = metrics.load_model_points(query.mesh_path, query.mesh_scale) if query.mesh_path else None
    bundles = dict(bundles or {})
    mapping_info = {feature: {**b.mapping_stats, "prebuilt": True} for feature, b in bundles.items()}
    results = EvalResults(
        methods={}, dataset=dataset or {}, machine=machine_info(), box=config.box, mapping=mapping_info
    )
    curves = {}
    for method in config.methods:
        feature, _ = parse_method(method)
        if feature not in bundles:
            mapping = mapping_for(feature, config.mapping)
            t0 = time.perf_counter()
            bundles[feature] = build_bundle(map_seq, mapping)
            save_bundle(bundles[feature], out_dir / "bundles" / f"{feature}.safetensors")
            mapping_info[feature] = {
                **bundles[feature].mapping_stats,
                "seconds": time.perf_counter() - t0,
                "config": asdict(mapping),
            }
        summary, max_err = evaluate_method(bundles[feature], method, query, config, points, out_dir)
        results.methods[method] = MethodResult(**summary)
        curves[method] = (CURVE_THRESHOLDS, metrics.accuracy_curve(max_err, CURVE_THRESHOLDS))
    results.dataset.update({"map_frames": len(map_seq), "query_frames": len(query), "object": query.name})
    results.save(out_dir / "results.json")
    (out_dir / "results.md").write_text(results_table(results) + "\n")
    viz.plot_accuracy(
        curves,
        out_dir / "accuracy.png",
        title=f"{query.name} ({config.box} box)",
        xlabel="threshold k (k cm, k deg)",
    )
    return results


def results_table(results: EvalResults) -> str:
    rows = []
    for name, r in results.methods.items():
        m, t = r.metrics, r.timing_ms
        rows.append(
            {
                "method": name,
                "frames": r.frames,
                "failures": r.failures,
                "1cm1deg": m["1cm1deg"],
                "3cm3deg": m["3cm3deg"],
                "5cm5deg": m["5cm5deg"],
                "ADD-0.1d": m["add_0.1d"],
                "ms total p50": t["total_p50"],
                "ms total p90": t["total_p90"],
                "ms features": t["features_p50"],
                "ms matching": t["matching_p50"],
                "ms pnp": t["pnp_p50"],
                "match precision": r.match_precision,
                "correct matches": r.median_correct_matches,
            }
        )
    return viz.markdown_table(rows, list(rows[0]) if rows else ["method"])
