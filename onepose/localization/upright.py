"""Gravity-upright crops: turn the query crop by quarter turns so that the world's up points the way the
object's up pointed in the scan.

A phone held in portrait or landscape, or on its side, turns the object in the image by a multiple of about
90 deg. When the frame says where gravity points (AR sessions), the crop is turned before features so that
the query looks like the scan; what is left (under 45 deg) the map's turned views cover. The scan's own up
comes from the bundle: the object frame's +z (a OnePose box stands on its support plane) as the mapping
images saw it. A map whose images saw it at many rolls (a scan turned in the hand) gives no such up, and an
object laid on its side breaks the premise; the views still answer then, as without gravity.

Rolls are in degrees, counter-clockwise as displayed (image y down), from the image's up (-v) to the
direction in question.
"""

from __future__ import annotations

import numpy as np

from onepose.core.bundle import Bundle

MAX_MAP_ROLL_SPREAD_DEG = 30.0  # a map whose images' up rolls spread wider has no up to turn queries to


def image_roll_deg(K: np.ndarray, point_cam: np.ndarray, direction_cam: np.ndarray) -> float:
    """Roll of a 3D direction as seen at a camera-frame point: the angle of its image, counter-clockwise as
    displayed, from the image's up."""
    p = np.asarray(point_cam, float)
    q = p + 1e-3 * np.linalg.norm(p) * np.asarray(direction_cam, float)
    uv = [(K @ x)[:2] / (K @ x)[2] for x in (p, q)]
    du, dv = uv[1] - uv[0]
    # up is (0, -1); counter-clockwise as displayed (y down) is clockwise in the (u, v) maths frame
    return float(np.degrees(np.arctan2(-du, -dv)))


def map_up_roll(bundle: Bundle) -> tuple[float, float]:
    """(circular mean, circular spread) in degrees of the roll of the object's +z in the mapping crops, seen
    at the box centre."""
    centre = np.append(bundle.box.center, 1.0)
    rolls = []
    for K, T in zip(bundle.image_K, bundle.image_T_cam_obj, strict=True):
        point = (T @ centre)[:3]
        if point[2] <= 0:
            continue
        rolls.append(np.radians(image_roll_deg(K, point, T[:3, 2])))
    if not rolls:
        return 0.0, 180.0
    mean_vector = np.mean(np.exp(1j * np.asarray(rolls)))
    spread = np.degrees(np.sqrt(max(-2 * np.log(max(abs(mean_vector), 1e-12)), 0.0)))
    return float(np.degrees(np.angle(mean_vector))), float(spread)


def upright_turns(K: np.ndarray, box2d: np.ndarray, gravity_cam: np.ndarray, map_roll_deg: float) -> int:
    """Counter-clockwise quarter turns (np.rot90's k) of the crop of `box2d` that bring the query's up (minus
    gravity, seen at the box centre) closest to the map's up roll."""
    x0, y0, x1, y1 = box2d
    centre = np.linalg.solve(K, [(x0 + x1) / 2, (y0 + y1) / 2, 1.0])
    roll = image_roll_deg(K, centre, -np.asarray(gravity_cam, float))
    # np.rot90 by k turns the content counter-clockwise by 90 k: the up roll becomes roll + 90 k
    return int(np.round((map_roll_deg - roll) / 90.0)) % 4
