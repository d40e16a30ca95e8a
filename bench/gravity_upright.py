"""Gravity-upright crops against the map's turned views, on frames of a phone held in portrait, landscape or
upside down.

    python bench/gravity_upright.py [--session outputs/bench-ar-session/box-20s-3] [--every 10]
        [--out bench/results/gravity_upright]

Frames of a synthetic AR session (bench/ar_session.py renders it) are turned by 0-3 quarter turns as an app
turns the camera image before sending it (services.client.ar.rotate_image_frame: K, the camera and its
gravity turn exactly with it). Each turned frame is localized in its ground-truth box by Avg + NN in four
variants: with the map's turned views or without, each with the frame's gravity (upright crop) or without.
Variants run interleaved frame by frame on the same frames, one after another on this machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import write_results

from onepose.core.bundle import load_bundle
from onepose.core.geometry import object_crop_box
from onepose.evaluation import metrics
from onepose.evaluation.viz import markdown_table
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.synthetic.ar_session import read_ar_session
from services.client.ar import rotate_image_frame

VARIANTS = {
    "views": (LocalizeConfig(), False),
    "views + gravity": (LocalizeConfig(), True),
    "no views": (LocalizeConfig(use_views=False), False),
    "no views + gravity": (LocalizeConfig(use_views=False), True),
}


def turned_frame(image, K, T_cam_obj, T_world_cam, clockwise: int):
    """The frame an app sends after turning the image `clockwise` quarter turns: image, K, GT pose, gravity
    (the world is z-up)."""
    h, w = image.shape[:2]
    K2, T_world_cam2, _ = rotate_image_frame(K, T_world_cam, (w, h), clockwise)
    turn = np.linalg.inv(T_world_cam2) @ T_world_cam  # old camera -> new camera
    gravity = T_world_cam2[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    return np.ascontiguousarray(np.rot90(image, -clockwise)), K2, turn @ T_cam_obj, gravity


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--session", type=Path, default=Path("outputs/bench-ar-session/box-20s-3"))
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("bench/results/gravity_upright"))
    args = parser.parse_args()
    session = read_ar_session(args.session / "session")
    bundle = load_bundle(args.session / "bundle.safetensors")
    seq = session.sequence
    localizers = {name: Localizer(bundle, "avg-nn", config) for name, (config, _) in VARIANTS.items()}
    map_roll = localizers["views"].map_up_roll
    records = {(name, turns): [] for name in VARIANTS for turns in range(4)}
    times = {key: [] for key in records}
    frames = range(0, len(seq), args.every)
    for i in frames:
        # the true camera's gravity: the device's, whose noise is not what is measured here
        T_world_cam = session.T_world_cam_true[i]
        for turns in range(4):
            image, K, T_gt, gravity = turned_frame(
                seq.load_image(i), seq.K[i], seq.T_cam_obj[i], T_world_cam, turns
            )
            box = object_crop_box(K, T_gt, seq.box)
            for name, (_, use_gravity) in VARIANTS.items():
                t0 = time.perf_counter()
                result = localizers[name](image, K, box, gravity if use_gravity else None)
                times[(name, turns)].append((time.perf_counter() - t0) * 1000)
                records[(name, turns)].append((result.T_cam_obj, T_gt))
    rows, data = [], {"frames": len(frames), "map_up_roll_deg": map_roll, "runs": {}}
    for name in VARIANTS:
        row = {"variant": name}
        for turns in range(4):
            summary = metrics.summarize(records[(name, turns)], seq.diameter)
            row[f"5cm5deg {90 * turns} deg"] = summary["metrics"]["5cm5deg"]
            data["runs"][f"{name} {90 * turns}"] = summary | {"ms": metrics.percentiles(times[(name, turns)])}
        row["ms p50 (all turns)"] = float(np.median([t for turns in range(4) for t in times[(name, turns)]]))
        rows.append(row)
    body = markdown_table(rows, list(rows[0]))
    print(body)
    note = (
        f"{len(frames)} frames of {args.session.name} (every {args.every}th), each turned clockwise by "
        f"0, 90, 180 and 270 deg; ground-truth boxes; the map's up roll: "
        + ("none (its images' rolls spread too wide)" if map_roll is None else f"{map_roll:.1f} deg")
    )
    write_results(
        args.out, "results", "Gravity-upright crops vs turned views (Avg + NN)", body, data, note=note
    )


if __name__ == "__main__":
    main()
