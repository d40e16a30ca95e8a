"""Robustness curves on held-out synthetic objects: accuracy against in-plane rotation, scale and occlusion.

    python bench/robustness.py --out bench/results/robustness [--objects 6] [--queries 6]

Query views of the ablation's held-out objects (bench/ablation.py renders them into ABLATION/data; maps are
built with the ablation's config, or reused from ABLATION/synthetic/NAME/bundles) are transformed with an
exactly known effect on the pose or intrinsics, then localized with GT boxes:
- rotation: the image turned about the principal point by 0-180 deg, i.e. the camera rolled (pose R_z T);
- scale: the image downscaled by a factor (the object seen from farther away: fewer pixels on it);
- occlusion: a random photo patch covering a share of the object's box.
Rotation and scale run each matcher with the map's augmented views (the default, onepose.mapping.views)
and without them; rotation also with test-time rotation search and no views (quarter turns of the crop,
LocalizeConfig.rotations: the answer before views, at 4x the cost).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from common import ABLATION_MAPPING, machine_info, synthetic_objects, write_results

from onepose.core.bundle import BundleError, load_bundle, save_bundle
from onepose.core.geometry import object_crop_box
from onepose.evaluation import metrics, viz
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.mapping.build import build_bundle
from onepose.readers import read_scan
from onepose.synthetic.textures import make_texture

ROTATIONS = [0, 30, 60, 90, 120, 150, 180]
SCALES = [1.0, 0.7, 0.5, 0.35, 0.25]
OCCLUSIONS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
SEARCH = (0, 1, 2, 3)


def rotate_view(
    image: np.ndarray, K: np.ndarray, T: np.ndarray, degrees: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image turned counter-clockwise about the principal point = camera rolled about its axis (fx == fy)."""
    M = cv2.getRotationMatrix2D((float(K[0, 2]), float(K[1, 2])), degrees, 1.0)
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    roll = np.eye(4)
    roll[:2, :2] = [[c, s], [-s, c]]
    return cv2.warpAffine(image, M, (image.shape[1], image.shape[0])), K, roll @ T


def scale_view(
    image: np.ndarray, K: np.ndarray, T: np.ndarray, factor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h, w = image.shape[:2]
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    sx, sy = size[0] / w, size[1] / h
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])  # pixel centres at integers
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), S @ K, T


def occlude_view(image: np.ndarray, box: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    if share <= 0:
        return image
    x0, y0, x1, y1 = box
    area = share * (x1 - x0) * (y1 - y0)
    aspect = rng.uniform(0.5, 2.0)
    w, h = min(np.sqrt(area * aspect), x1 - x0), min(np.sqrt(area / aspect), y1 - y0)
    w, h = max(w, area / max(h, 1)), max(h, area / max(w, 1))  # keep the area when one side hit the box
    px, py = rng.uniform(x0, max(x0, x1 - w)), rng.uniform(y0, max(y0, y1 - h))
    out = image.copy()
    ix0, iy0 = int(max(px, 0)), int(max(py, 0))
    ix1, iy1 = int(min(px + w, image.shape[1])), int(min(py + h, image.shape[0]))
    if ix1 > ix0 and iy1 > iy0:
        out[iy0:iy1, ix0:ix1] = make_texture(rng, iy1 - iy0, ix1 - ix0)
    return out


def curve(localizers: dict[str, dict[str, Localizer]], views: list) -> dict[str, dict[str, float]]:
    out = {}
    for name, localize in localizers.items():
        records, inliers = [], []
        for obj, image, K, T, box in views:
            result = localize[obj](image, K, object_crop_box(K, T, box))
            records.append((result.T_cam_obj, T))
            inliers.append(result.num_inliers)
        errors = metrics.frame_errors(records)
        worst = np.maximum(errors["t_err_cm"], errors["R_err_deg"])
        out[name] = {f"{k}cm{k}deg": float(np.mean(np.nan_to_num(worst, nan=np.inf) < k)) for k in (1, 3, 5)}
        out[name]["median_inliers"] = float(np.median(inliers))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/robustness"))
    parser.add_argument("--ablation", type=Path, default=Path("bench/results/ablation"))
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--queries", type=int, default=6, help="query views per object (evenly spaced)")
    parser.add_argument("--methods", nargs="*", default=["avg-nn", "gats"])
    parser.add_argument(
        "--search-methods", nargs="*", default=["avg-nn", "gats"], help="also run these with rotation search"
    )
    parser.add_argument("--rotations", type=float, nargs="*", default=ROTATIONS)
    parser.add_argument("--scales", type=float, nargs="*", default=SCALES)
    parser.add_argument("--occlusions", type=float, nargs="*", default=OCCLUSIONS)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    objects = synthetic_objects(args.ablation / "data", args.objects)
    base, searching, queries = {}, {}, []
    for name, folder in objects:
        bundle_path = args.ablation / "synthetic" / name / "bundles" / "xfeat.safetensors"
        try:
            bundle = load_bundle(bundle_path)
        except BundleError:  # missing, or of an older format: map again
            bundle = build_bundle(read_scan(folder / "scan"), ABLATION_MAPPING)
            save_bundle(bundle, bundle_path)
        for m in args.methods:
            base.setdefault(m, {})[name] = Localizer(bundle, m)
            base.setdefault(f"{m} without views", {})[name] = Localizer(
                bundle, m, LocalizeConfig(use_views=False)
            )
        for m in args.search_methods:
            searching.setdefault(f"{m} + rotation search", {})[name] = Localizer(
                bundle, m, LocalizeConfig(rotations=SEARCH, use_views=False)
            )
        query = read_scan(folder / "query")
        for i in np.linspace(0, len(query) - 1, args.queries).round().astype(int):
            queries.append((name, query.load_image(i), query.K[i], query.T_cam_obj[i], query.box))
    results: dict[str, dict] = {
        "machine": machine_info(),
        "objects": [n for n, _ in objects],
        "frames_per_level": len(queries),
    }
    studies = {
        "rotation_deg": (
            args.rotations,
            lambda q, v: (q[0], *rotate_view(q[1], q[2], q[3], v), q[4]),
            {**base, **searching},
        ),
        "scale": (args.scales, lambda q, v: (q[0], *scale_view(q[1], q[2], q[3], v), q[4]), base),
        "occlusion_share": (
            args.occlusions,
            lambda q, v: (
                q[0],
                occlude_view(q[1], object_crop_box(q[2], q[3], q[4]), v, rng),
                q[2],
                q[3],
                q[4],
            ),
            base,
        ),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    lines = []
    for study, (levels, transform, localizers) in studies.items():
        rows, curves = [], {m: ([], []) for m in localizers}
        for level in levels:
            views = [transform(q, level) for q in queries]
            scores = curve(localizers, views)
            for m, s in scores.items():
                rows.append({study: level, "method": m, **s})
                curves[m][0].append(level)
                curves[m][1].append(s["5cm5deg"])
            print(study, level, {m: round(s["5cm5deg"], 3) for m, s in scores.items()}, flush=True)
        results[study] = rows
        viz.plot_accuracy(
            {m: (np.array(x), np.array(y)) for m, (x, y) in curves.items()},
            args.out / f"{study}.png",
            title=f"5cm5deg against {study}",
            xlabel=study,
        )
        lines.append(f"## {study}\n\n![{study}]({study}.png)\n\n" + viz.markdown_table(rows, list(rows[0])))
    write_results(
        args.out,
        "results",
        f"Robustness on held-out synthetic objects ({len(queries)} query views per level, GT boxes)",
        "\n\n".join(lines),
        results,
        results["machine"],
    )


if __name__ == "__main__":
    main()
