"""Registering objects from plain videos: structure from motion, the automatic box and metric scale, measured
against the renderer's ground truth, then localization with the recovered maps against the ground-truth map.

    python bench/registration.py [--kinds box composite cylinder] [--out bench/results/registration]

Each object is filmed by a hand-held camera orbiting it in a room with a printed 5 x 7 ChArUco board (3 cm
squares) on the floor beside it (every 3rd frame of 180 is the scan); a second hand-held video in another room
(occluded stretch and a cut included) is the test sequence. Each scan is registered five ways:

    GT poses + GT box       the posed scan as OnePose's capture app records it (the reference)
    AR poses, box found     posed, no box: the box is found automatically
    unposed + board         structure from motion, scale from the board
    unposed + height        structure from motion, scale from the object's true height
    unposed, no scale       structure from motion, object units (scored after a similarity alignment)

Registration is scored by the camera error after a similarity alignment to the true poses (ATE), the found
box's IoU with the annotated box (the mesh's box plus 5 mm each side; the found box has a 3 % margin), the
measured object's IoU with the mesh's tight box, and the scale error; each map is then built (XFeat, the
default) and every 4th test frame is localized by Avg + NN in its ground-truth 2D box, its pose expressed in
the true object frame through the scan's alignment (with the alignment's rigid part only, so a scale error
costs what it costs a user; the unscaled map's poses are scaled by the alignment).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import BOARD, SCAN_VIDEO, TEST_VIDEO, render_case, write_results

from onepose.core.bundle import load_bundle, save_bundle
from onepose.core.geometry import object_crop_box
from onepose.core.scan import ScaleSource, ScanInput, ScanKind
from onepose.core.sequence import Box3D
from onepose.evaluation import metrics
from onepose.evaluation.registration import align, camera_errors, found_box_iou
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers.scan import read_scan
from onepose.registration.register import register_scan
from onepose.synthetic.meshes import make_object


def variants(true, size: np.ndarray) -> dict[str, ScanInput | None]:
    height = float(size[2])  # what a user measures: the object's own height
    common = dict(name=true.name, image_paths=true.image_paths, frame_ids=true.frame_ids, K=true.K)
    return {
        "GT poses + GT box": None,
        "AR poses, box found": ScanInput(ScanKind.POSED_NO_BOX, T_cam_world=true.T_cam_obj, **common),
        "unposed + board": ScanInput(
            ScanKind.UNPOSED, T_cam_world=None, scale=ScaleSource("board", BOARD), **common
        ),
        "unposed + height": ScanInput(
            ScanKind.UNPOSED,
            T_cam_world=None,
            scale=ScaleSource("dimension", dimension_axis="height", dimension_m=height),
            **common,
        ),
        "unposed, no scale": ScanInput(ScanKind.UNPOSED, T_cam_world=None, **common),
    }


def localize(bundle, test, alignment, scaled: bool, every: int) -> dict:
    localizer = Localizer(bundle, "avg-nn")
    records, times = [], []
    for i in range(0, len(test), every):
        box = object_crop_box(test.K[i], test.T_cam_obj[i], test.box)
        t0 = time.perf_counter()
        result = localizer(test.load_image(i), test.K[i], box)
        times.append((time.perf_counter() - t0) * 1000)
        T = result.T_cam_obj
        if T is not None and alignment is not None:
            T = alignment.pose(T)
            if not scaled:
                T[:3, 3] *= alignment.s
        records.append((T, test.T_cam_obj[i]))
    return metrics.summarize(records, test.diameter) | {"ms": metrics.percentiles(times)}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--kinds", nargs="+", default=["box", "composite", "cylinder"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=4, help="test frames")
    parser.add_argument("--data", type=Path, default=Path("outputs/bench-registration"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/registration"))
    args = parser.parse_args()
    rows, data = [], {"objects": {}}
    for kind in args.kinds:
        root = args.data / f"{kind}-{args.seed}"
        scan_dir, test_dir = render_case(root, kind, args.seed)
        true = read_scan(scan_dir)
        true = true.subset(range(0, len(true), 3))
        test = read_scan(test_dir)
        data["objects"][kind] = {}
        obj = make_object(kind, args.seed)
        mesh_box = Box3D(obj.mesh.vertices.min(0), obj.mesh.vertices.max(0))
        for name, scan in variants(true, mesh_box.max - mesh_box.min).items():
            entry = {"object": kind, "variant": name}
            t0 = time.perf_counter()
            if scan is None:
                found, alignment, report = true, None, {}
            else:
                registration = register_scan(scan)
                found, report = registration.sequence, registration.report
                alignment = align(found, true)[0]
                cams = camera_errors(found, true)
                size = np.array(report["object_size"])
                entry |= {
                    "registered": f"{report['registered_frames']}/{report['frames']}",
                    "ATE % of distance": 100 * cams["ate_share"],
                    "rot deg": cams["rotation_deg"],
                    "box IoU": found_box_iou(found, true),
                    "object IoU": found_box_iou(found, true, Box3D(-size / 2, size / 2), mesh_box),
                    "scale error %": None if name.endswith("no scale") else 100 * cams["scale_error"],
                    "scale spread %": 100 * report["scale_spread"] if name.endswith("board") else None,
                    "register s": time.perf_counter() - t0,
                }
                report["camera_errors"] = cams
            bundle_path = (
                root / f"bundle-{name.replace(' ', '_').replace(',', '').replace('+', 'and')}.safetensors"
            )
            save_bundle(build_bundle(found, MappingConfig()), bundle_path)
            summary = localize(
                load_bundle(bundle_path), test, alignment, not name.endswith("no scale"), args.every
            )
            entry |= {"5cm5deg": summary["metrics"]["5cm5deg"], "1cm1deg": summary["metrics"]["1cm1deg"]}
            rows.append(entry)
            data["objects"][kind][name] = {"registration": report, "localization": summary, "row": entry}
            print(markdown_table([entry], list(entry)), flush=True)
    columns = list(dict.fromkeys(k for row in rows for k in row))
    body = markdown_table(rows, columns)
    print(body)
    note = (
        f"Scans: every 3rd frame of a {SCAN_VIDEO.frames}-frame hand-held orbit (640x480) with a "
        f"{BOARD.squares_x}x{BOARD.squares_y} ChArUco board of {100 * BOARD.square_length_m:.0f} cm squares "
        f"on the floor; test: every {args.every}th frame of a {TEST_VIDEO.frames}-frame hand-held video in "
        "another room, GT 2D boxes, Avg + NN. ATE after a similarity alignment, as a share of the median "
        "camera "
        "distance. `register s` includes SfM (SIFT, pycolmap), box and scale."
    )
    write_results(args.out, "results", "Registration from plain video (synthetic)", body, data, note=note)


if __name__ == "__main__":
    main()
