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

from onepose.core.geometry import camera_center, rotation_angle_deg
from onepose.core.scan import ScanInput, ScanKind
from onepose.core.sequence import Box3D, DataError
from onepose.evaluation import metrics
from onepose.evaluation.registration import align, camera_errors, found_box_iou
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_bop_scene
from onepose.registration.register import register_model
from onepose.registration.scale import umeyama
from onepose.registration.sfm import SfMResult, reconstruct

OBJECTS = (1, 5, 6, 8, 9, 10, 11, 12)


def localize(bundle, query, to_truth) -> dict:
    localizer = Localizer(bundle, "avg-nn")
    records = []
    for i in range(len(query)):
        result = localizer(query.load_image(i), query.K[i], query.boxes2d[i])
        T = result.T_cam_obj
        records.append((None if T is None else to_truth(T), query.T_cam_obj[i]))
    return metrics.summarize(records, query.diameter)


def save_sfm(path: Path, sfm: SfMResult, seconds: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        seconds=seconds,
        num_models=sfm.num_models,
        **{
            k: getattr(sfm, k)
            for k in ("T_cam_world", "K", "registered", "points", "point_errors", "point_track_lengths")
        },
    )


def load_sfm(path: Path) -> tuple[SfMResult, float]:
    data = np.load(path)
    fields = {
        k: data[k]
        for k in ("T_cam_world", "K", "registered", "points", "point_errors", "point_track_lengths")
    }
    sfm = SfMResult(
        **fields, num_models=int(data["num_models"]), mean_reprojection_px=float(data["point_errors"].mean())
    )
    return sfm, float(data["seconds"])


def local_agreement(sfm: SfMResult, rows: list[int], T_true: np.ndarray) -> dict:
    """How the reconstruction agrees with an object's ground truth frame to frame (which holds even where the
    object was moved between segments of the sequence): the relative rotation and the baseline direction
    between consecutive frames that see it, and the camera error over windows of 30 such frames."""
    rot, direction = [], []
    for a, b, Ta, Tb in zip(rows[:-1], rows[1:], T_true[:-1], T_true[1:], strict=True):
        found = sfm.T_cam_world[b] @ np.linalg.inv(sfm.T_cam_world[a])
        truth = Tb @ np.linalg.inv(Ta)
        rot.append(rotation_angle_deg(found[:3, :3], truth[:3, :3]))
        u, v = found[:3, 3], truth[:3, 3]
        direction.append(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))
    windows = []
    for lo in range(0, len(rows) - 29, 30):
        found = np.stack([camera_center(T) for T in sfm.T_cam_world[rows[lo : lo + 30]]])
        truth = np.stack([camera_center(T) for T in T_true[lo : lo + 30]])
        s, R, t = umeyama(found, truth)
        windows.append(1000 * float(np.median(np.linalg.norm(s * found @ R.T + t - truth, axis=1))))
    return {
        "step rot err deg (median)": float(np.median(rot)),
        "steps off > 5 deg": f"{int(np.sum(np.array(rot) > 5))}/{len(rot)}",
        "step direction err deg (median)": float(np.median(direction)),
        "30-frame window ATE mm": ", ".join(f"{w:.0f}" for w in windows),
    }


def rearrangements(scene: dict) -> int:
    """Frames at which some pair of objects changed its relative pose (by > 5 deg or 2 cm) since the previous
    frame both were seen in: a static scene has none."""
    moves = set()
    objs = sorted(scene)
    for a, b in zip(objs[:-1], objs[1:], strict=True):
        A, B = scene[a], scene[b]
        common = [f for f in A.frame_ids if f in set(B.frame_ids)]
        rel = [
            np.linalg.inv(A.T_cam_obj[A.frame_ids.index(f)]) @ B.T_cam_obj[B.frame_ids.index(f)]
            for f in common
        ]
        for f, r0, r1 in zip(common[1:], rel[:-1], rel[1:], strict=True):
            if rotation_angle_deg(r0[:3, :3], r1[:3, :3]) > 5 or np.linalg.norm(r0[:3, 3] - r1[:3, 3]) > 0.02:
                moves.add(f)
    return len(moves)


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
    parser.add_argument("--data", type=Path, default=Path("outputs/bench-registration"))
    args = parser.parse_args()
    root = default_root()
    if not root.is_dir():
        raise SystemExit(f"LM-O not found at {root} (set ONEPOSE_SHARED_DATA)")
    scene = {obj: read_bop_scene(root, LMO_SCENE, obj) for obj in args.objects}
    paths = sorted({p for seq in scene.values() for p in seq.image_paths})
    frame_ids = [str(int(p.stem)) for p in paths]
    K = np.stack([next(iter(scene.values())).K[0]] * len(paths))  # one camera for the scene
    cache = args.data / "lmo-scene2-sfm.npz"
    if cache.is_file():  # the reconstruction of an earlier run (its time as it was measured then)
        sfm, sfm_s = load_sfm(cache)
    else:
        t0 = time.perf_counter()
        sfm = reconstruct(paths, K)
        sfm_s = time.perf_counter() - t0
        save_sfm(cache, sfm, sfm_s)
    print(
        f"reconstructed {sfm.registered.sum()}/{len(paths)} images in {sfm_s:.0f} s ({sfm.num_models} models)"
    )
    moved = rearrangements(scene)
    print(f"objects rearranged at {moved} of the {len(paths)} frames (from the ground truth)")
    data = {
        "rearranged_at_frames": moved,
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
        rows_of_obj = [position[f] for f in true.frame_ids]
        local = local_agreement(sfm, rows_of_obj, true.T_cam_obj)
        try:
            registration = register_model(scan, sfm)
        except DataError as e:
            row = {
                "object": f"{obj} {NAMES.get(obj, '')}",
                "frames (visible)": len(true),
                **local,
                "registration": f"failed: {e}",
            }
            rows.append(row)
            data["objects"][obj] = {"row": row}
            print(markdown_table([row], list(row)), flush=True)
            continue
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
            **local,
            "registration": "ok",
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
    columns = list(dict.fromkeys(k for row in rows for k in row))
    body = markdown_table(rows, columns)
    print(body)
    note = (
        "The scene is not static: by its own ground truth, objects were moved relative to each other at "
        f"{moved} of its frames, so one reconstruction of all images cannot hold every object in place. "
        f"Reconstruction: {data['registered']}/{len(paths)} images registered ({sfm.num_models} models), "
        f"{sfm_s:.0f} s on this machine (SIFT extraction, matching and incremental mapping). ATE after a "
        "similarity alignment of each object's visible frames, as a share of the median camera distance."
    )
    write_results(args.out, "results", "Registration from LM-O scene 2's images alone", body, data, note=note)


if __name__ == "__main__":
    main()
