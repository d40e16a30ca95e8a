"""Registration on real images: LM-O scene 2 reconstructed from its images alone, each object's box found
from its 2D boxes, and localization with the recovered maps against the ground-truth-posed maps.

    python bench/registration_lmo.py [--objects 1 5 6 8 9 10 11 12] [--out bench/results/registration_lmo]

The scene's 200 images (one Kinect camera circling a cluttered table; known intrinsics) are reconstructed
once by structure from motion (SIFT, sequential + retrieval pairs, pycolmap), with no poses. Its cameras are
compared with the ground truth after a similarity alignment (ATE). Each of the 8 objects is then registered
from that reconstruction as an unposed scan whose frames carry the object's ground-truth 2D boxes
(BOP bbox_visib) as the image-space cue that tells it from the other objects on the table; there is no
marker board or known dimension, so maps are in object units and poses are scored after the similarity
alignment of the scan's cameras (its scale included). Maps are built from the registered frames among
0:200:4 and localize 2:200:4 by Avg + NN in ground-truth boxes; the ground-truth-posed maps of the same
frames (the LM-O bench's protocol) run beside them. The query images were part of the reconstruction (as
the whole scene's images are); localization uses none of their reconstructed poses.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import LMO_MAP_FRAMES, LMO_QUERY_FRAMES, LMO_SCENE, NAMES, default_root, write_results

from onepose.core.scan import ScanInput, ScanKind
from onepose.core.sequence import Box3D
from onepose.evaluation import metrics
from onepose.evaluation.registration import align, camera_errors, found_box_iou
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_bop_scene
from onepose.registration.register import register_model
from onepose.registration.sfm import reconstruct

OBJECTS = (1, 5, 6, 8, 9, 10, 11, 12)


def localize(bundle, query, to_truth) -> dict:
    localizer = Localizer(bundle, "avg-nn")
    records = []
    for i in range(len(query)):
        result = localizer(query.load_image(i), query.K[i], query.boxes2d[i])
        T = result.T_cam_obj
        records.append((None if T is None else to_truth(T), query.T_cam_obj[i]))
    return metrics.summarize(records, query.diameter)


def in_metres(alignment):
    """A pose of the object-unit map in the true frame and metres, by the scan's similarity alignment."""

    def to_truth(T: np.ndarray) -> np.ndarray:
        T = alignment.pose(T)
        T[:3, 3] *= alignment.s
        return T

    return to_truth


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--objects", type=int, nargs="+", default=list(OBJECTS))
    parser.add_argument("--out", type=Path, default=Path("bench/results/registration_lmo"))
    args = parser.parse_args()
    root = default_root()
    if not root.is_dir():
        raise SystemExit(f"LM-O not found at {root} (set ONEPOSE_SHARED_DATA)")
    scene = {obj: read_bop_scene(root, LMO_SCENE, obj) for obj in args.objects}
    paths = sorted({p for seq in scene.values() for p in seq.image_paths})
    frame_ids = [str(int(p.stem)) for p in paths]
    K = np.stack([next(iter(scene.values())).K[0]] * len(paths))  # one camera for the scene
    t0 = time.perf_counter()
    sfm = reconstruct(paths, K)
    sfm_s = time.perf_counter() - t0
    print(
        f"reconstructed {sfm.registered.sum()}/{len(paths)} images in {sfm_s:.0f} s ({sfm.num_models} models)"
    )
    data = {
        "images": len(paths),
        "registered": int(sfm.registered.sum()),
        "models": sfm.num_models,
        "sfm_s": sfm_s,
        "objects": {},
    }
    rows = []
    for obj in args.objects:
        true = scene[obj]
        position = {f: i for i, f in enumerate(frame_ids)}
        boxes = np.full((len(paths), 4), np.nan)
        for f, box in zip(true.frame_ids, true.extra["bbox_visib"], strict=True):
            boxes[position[f]] = box
        scan = ScanInput(ScanKind.UNPOSED, true.name, paths, frame_ids, K, None, boxes2d=boxes)
        registration = register_model(scan, sfm)
        found, report = registration.sequence, registration.report
        common = [f for f in found.frame_ids if f in set(true.frame_ids)]
        found_here = found.subset([found.frame_ids.index(f) for f in common])
        cams = camera_errors(found_here, true)
        size = np.array(report["object_size"])
        iou = found_box_iou(found_here, true, Box3D(-size / 2, size / 2), true.box)
        map_ids = set(frame_ids[LMO_MAP_FRAMES])
        found_map = found.subset([i for i, f in enumerate(found.frame_ids) if f in map_ids])
        true_map = read_bop_scene(root, LMO_SCENE, obj, LMO_MAP_FRAMES)
        query = read_bop_scene(root, LMO_SCENE, obj, LMO_QUERY_FRAMES)
        alignment, _ = align(found_here, true)
        recovered = localize(build_bundle(found_map, MappingConfig()), query, in_metres(alignment))
        reference = localize(build_bundle(true_map, MappingConfig()), query, lambda T: T)
        row = {
            "object": f"{obj} {NAMES.get(obj, '')}",
            "frames (visible)": len(true),
            "ATE % of distance": 100 * cams["ate_share"],
            "rot deg": cams["rotation_deg"],
            "object IoU": iou,
            "box points": report["box_points"],
            "map frames": f"{len(found_map)}/{len(true_map)}",
            "5cm5deg GT map": reference["metrics"]["5cm5deg"],
            "5cm5deg recovered map": recovered["metrics"]["5cm5deg"],
        }
        rows.append(row)
        data["objects"][obj] = {
            "row": row,
            "registration": report,
            "camera_errors": cams,
            "recovered": recovered,
            "reference": reference,
        }
        print(markdown_table([row], list(row)), flush=True)
    mean = {
        "object": "mean",
        **{k: float(np.mean([r[k] for r in rows])) for k in rows[0] if isinstance(rows[0][k], float)},
    }
    body = markdown_table([*rows, mean], list(rows[0]))
    print(body)
    note = (
        f"Reconstruction: {data['registered']}/{len(paths)} images registered ({sfm.num_models} models), "
        f"{sfm_s:.0f} s on this machine (SIFT extraction, matching and incremental mapping). ATE after a "
        "similarity alignment of each object's visible frames, as a share of the median camera distance."
    )
    write_results(args.out, "results", "Registration from LM-O scene 2's images alone", body, data, note=note)


if __name__ == "__main__":
    main()
