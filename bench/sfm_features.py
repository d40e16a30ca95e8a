"""Which features reconstruct object scans best: COLMAP's SIFT or XFeat + LighterGlue imported into the
reconstruction (onepose.registration.sfm), on the registration bench's synthetic scans and LM-O scene 2.

    python bench/sfm_features.py [--features sift xfeat] [--kinds box composite cylinder] [--lmo]
        [--out bench/results/sfm_features]

Each scan is reconstructed with the given intrinsics and no poses; cameras are scored after a similarity
alignment to the truth (ATE as a share of the median camera distance, mean rotation error), with the share of
frames registered, points, mean reprojection error and wall time on this machine. The synthetic scans are
bench/registration.py's (rendered there when missing); LM-O's cameras are taken in the frame of the object
seen in most of its images.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import LMO_SCENE, default_root, render_case, write_results

from onepose.core.geometry import camera_center, rotation_angle_deg
from onepose.evaluation.viz import markdown_table
from onepose.readers import read_bop_scene, read_scan
from onepose.registration.scale import umeyama
from onepose.registration.sfm import SfMConfig, reconstruct


def score(sfm, T_true: np.ndarray) -> dict:
    reg = sfm.registered
    found = np.stack([camera_center(T) for T in sfm.T_cam_world[reg]])
    truth = np.stack([camera_center(T) for T in T_true[reg]])
    s, R, t = umeyama(found, truth)
    ate = np.sqrt(((s * found @ R.T + t - truth) ** 2).sum(1).mean())
    rot = [
        rotation_angle_deg(a[:3, :3] @ R.T, b[:3, :3])
        for a, b in zip(sfm.T_cam_world[reg], T_true[reg], strict=True)
    ]
    reach = np.median(np.linalg.norm(truth - truth.mean(0), axis=1))
    return {
        "registered": f"{int(reg.sum())}/{len(reg)}",
        "ATE % of distance": 100 * ate / reach,
        "rot deg": float(np.mean(rot)),
        "points": len(sfm.points),
        "reproj px": sfm.mean_reprojection_px,
    }


def lmo_scan() -> tuple[list[Path], np.ndarray, np.ndarray]:
    """LM-O scene 2's images seen by its most-seen object, K and that object's poses (a static world)."""
    root = default_root()
    seqs = [read_bop_scene(root, LMO_SCENE, obj) for obj in (1, 5, 6, 8, 9, 10, 11, 12)]
    ref = max(seqs, key=len)
    return ref.image_paths, ref.K, ref.T_cam_obj


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--features", nargs="+", default=["sift", "xfeat"])
    parser.add_argument("--kinds", nargs="+", default=["box", "composite", "cylinder"])
    parser.add_argument(
        "--lmo", action="store_true", help="also LM-O scene 2 (its images seen by one object)"
    )
    parser.add_argument("--data", type=Path, default=Path("outputs/bench-registration"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/sfm_features"))
    args = parser.parse_args()
    scans = {}
    for kind in args.kinds:
        true = read_scan(render_case(args.data / f"{kind}-0", kind, 0)[0])
        true = true.subset(range(0, len(true), 3))
        scans[kind] = (true.image_paths, true.K, true.T_cam_obj)
    if args.lmo:
        scans["LM-O scene 2"] = lmo_scan()
    rows, data = [], {}
    for name, (paths, K, T) in scans.items():
        for feature in args.features:
            t0 = time.perf_counter()
            sfm = reconstruct(paths, K, SfMConfig(features=feature))
            row = {"scan": name, "features": feature, **score(sfm, T), "s": time.perf_counter() - t0}
            rows.append(row)
            data[f"{name} {feature}"] = row
            print(markdown_table([row], list(row)), flush=True)
    body = markdown_table(rows, list(rows[0]))
    print(body)
    note = "SIFT: COLMAP's (CPU) with its matcher; xfeat: 4096 XFeat keypoints per image, LighterGlue."
    write_results(args.out, "results", "SfM features for object scans", body, data, note=note)


if __name__ == "__main__":
    main()
