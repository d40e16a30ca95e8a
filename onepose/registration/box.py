"""The object's 3D box found in a scan's point cloud, and the object frame it defines.

The object is what the cameras look at, standing on the dominant plane near that point: the support plane
is found by RANSAC, the points above it near where the optical axes converge are clustered, and the largest
cluster gets an oriented box whose base lies on the plane. The box fixes the object frame: origin at the
box's centre, z along the plane's normal (or gravity's up, when known), x along the box's longer side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from onepose.core.geometry import camera_center
from onepose.core.sequence import Box3D, DataError

SIDE_TOLERANCE = 0.03  # a point lies along a footprint side within this share of the longer side


@dataclass(frozen=True)
class BoxConfig:
    # lengths are shares of the median camera distance to the object, since units are unknown before scaling
    plane_threshold: float = 0.006
    plane_iterations: int = 2000
    above_plane: float = 0.012  # points lower than this belong to the support
    search_radius: float = 0.6  # around the point the cameras look at
    cluster_radius: float = 0.04  # neighbours closer than this join one cluster
    outlier_percentile: float = 1.0  # trimmed from each side of the cluster before the box fit
    max_up_angle_deg: float = 20.0  # a plane this far off a known up is not the support
    max_below_plane: float = 0.05  # share of the points near the object that may lie under the support
    min_object_points: int = 20
    # the mapping box is the fitted one grown by this share of its diagonal on each side, as an annotator
    # leaves a margin: points on the object's faces must fall strictly inside it
    padding: float = 0.03
    seed: int = 0


@dataclass(frozen=True)
class FoundBox:
    T_world_obj: np.ndarray  # (4, 4) rigid: the object frame in the world (input) frame
    box: Box3D  # in the object frame: centred, axis-aligned, padded
    tight: Box3D  # the fitted box before padding (the object's measured extent)
    num_points: int  # points of the object's cluster
    plane_normal: np.ndarray  # (3,) up, world frame


def convergence_point(T_cam_world: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis: what the scan looks at."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for T in T_cam_world:
        axis = T[2, :3]  # the camera's z in world coordinates
        P = np.eye(3) - np.outer(axis, axis)
        A += P
        b += P @ camera_center(T)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def support_plane(
    points: np.ndarray,
    cameras: np.ndarray,
    threshold: float,
    iterations: int,
    rng: np.random.Generator,
    up: np.ndarray | None,
    max_up_angle_deg: float,
    max_below: float,
) -> tuple[np.ndarray, float]:
    """(unit normal n towards the cameras, offset d) of the plane n.x + d = 0 that most points lie within
    `threshold` of while at most `max_below` of them lie beneath it (an object's flat top holds many points
    too, but the floor and the object's sides lie under it); refined by least squares on its inliers. Only
    planes within max_up_angle_deg of `up` when it is given."""
    best, best_count = None, -1
    cos_max = np.cos(np.radians(max_up_angle_deg))
    camera_side = np.median(cameras, axis=0)
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if n @ (camera_side - a) < 0:
            n = -n
        if up is not None and n @ up < cos_max:
            continue
        height = points @ n - n @ a
        count = int((np.abs(height) < threshold).sum())
        if count > best_count and (height < -3 * threshold).mean() <= max_below:
            best, best_count = (n, -n @ a), count
    if best is None:
        raise DataError(
            "no support plane found under the scan's points: is the object standing on a surface?"
        )
    n, d = best
    inliers = points[np.abs(points @ n + d) < threshold]
    centre = inliers.mean(0)
    n = np.linalg.svd(inliers - centre)[2][-1]  # least-squares normal of the inliers
    if n @ (camera_side - centre) < 0:
        n = -n
    return n, float(-n @ centre)


def find_box(
    points: np.ndarray,
    T_cam_world: np.ndarray,
    config: BoxConfig = BoxConfig(),
    up: np.ndarray | None = None,
    cue: np.ndarray | None = None,
) -> FoundBox:
    """The object's box from world points and the registered cameras (see the module docstring).
    up: gravity's up in the world frame, when known. cue: (P,) bool, the points that image-space cues put on
    the object (e.g. inside its 2D boxes, see points_in_boxes); they replace "near where the cameras look"."""
    target = convergence_point(T_cam_world)
    centres = np.stack([camera_center(T) for T in T_cam_world])
    reach = float(np.median(np.linalg.norm(centres - target, axis=1)))
    close = np.linalg.norm(points - target, axis=1) < 1.5 * reach
    near, cue = points[close], None if cue is None else cue[close]
    if len(near) < 50:
        raise DataError(
            f"only {len(near)} points near what the cameras look at; the object has too little texture"
        )
    rng = np.random.default_rng(config.seed)
    n, d = support_plane(
        near,
        centres,
        config.plane_threshold * reach,
        config.plane_iterations,
        rng,
        up,
        config.max_up_angle_deg,
        config.max_below_plane,
    )
    height = near @ n + d
    on_plane = near - np.outer(height, n)
    target_on_plane = target - (target @ n + d) * n
    horizontal = np.linalg.norm(on_plane - target_on_plane, axis=1)
    where = horizontal < config.search_radius * reach if cue is None else cue
    candidates = near[(height > config.above_plane * reach) & where]
    if len(candidates) < 20:
        raise DataError(
            f"only {len(candidates)} points stand on the support plane where the cameras look; the object has"
            " "
            "too little texture, or the scan does not circle it"
        )
    pairs = cKDTree(candidates).query_pairs(config.cluster_radius * reach, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(candidates),) * 2)
    _, labels = connected_components(graph, directed=False)
    cluster = candidates[labels == np.bincount(labels).argmax()]
    if len(cluster) < config.min_object_points:
        raise DataError(
            f"the object's points are scattered (largest cluster {len(cluster)} points): too little texture"
        )
    return _oriented_box(cluster, n, d, config.outlier_percentile, config.padding)


def points_in_boxes(
    points: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, boxes2d: np.ndarray, min_share: float = 0.7
) -> np.ndarray:
    """(P,) bool: points that project inside the frames' 2D boxes (x0, y0, x1, y1; NaN rows: none) in at least
    min_share of the boxed frames that have them in front."""
    inside = np.zeros(len(points))
    seen = np.zeros(len(points))
    for K_i, T, box in zip(K, T_cam_world, boxes2d, strict=True):
        if np.isnan(box).any():
            continue
        cam = points @ T[:3, :3].T + T[:3, 3]
        front = cam[:, 2] > 0
        uv = cam[:, :2] / np.where(front, cam[:, 2], 1.0)[:, None] * [K_i[0, 0], K_i[1, 1]] + K_i[:2, 2]
        inside += front & np.all((uv >= box[:2]) & (uv <= box[2:]), axis=1)
        seen += front
    return (seen > 0) & (inside >= min_share * np.maximum(seen, 1))


def _oriented_box(cluster: np.ndarray, n: np.ndarray, d: float, trim: float, padding: float) -> FoundBox:
    """Box of a cluster standing on the plane (n, d): its base on the plane, its footprint the rectangle, over
    the trimmed extents along its own sides (stray points cannot widen it whichever way the object is turned),
    whose sides the most points lie along: an object's faces line up with its box. Least area alone ties on
    rounded footprints (a cylinder beside a box fits at 0 and 45 deg alike)."""
    helper = np.eye(3)[np.argmin(np.abs(n))]  # any horizontal basis
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    height = cluster @ n + d
    uv = np.stack([cluster @ e1, cluster @ e2], 1)
    best = None
    for theta in np.radians(np.arange(0.0, 90.0, 1.0)):
        c, s = np.cos(theta), np.sin(theta)
        turned = uv @ np.array([[c, -s], [s, c]])  # coordinates along (c, s) and (-s, c)
        lo, hi = np.percentile(turned, [trim, 100 - trim], axis=0)
        tolerance = SIDE_TOLERANCE * (hi - lo).max()
        on_sides = ((np.abs(turned - lo) < tolerance) | (np.abs(turned - hi) < tolerance)).any(axis=1).sum()
        key = (int(on_sides), -float(np.prod(hi - lo)))
        if best is None or key > best[0]:
            best = (key, theta, lo, hi)
    _, theta, lo, hi = best
    side_a = np.cos(theta) * e1 + np.sin(theta) * e2
    side_b = np.cross(n, side_a)
    (cu, cv), (length, width) = (lo + hi) / 2, hi - lo
    centre_uv = cu * side_a + cv * side_b
    if width > length:  # x along the longer side
        length, width, side_a = width, length, side_b
    h_hi = float(np.percentile(height, 100 - trim))
    x, z = side_a, n
    y = np.cross(z, x)
    centre = centre_uv - d * n + 0.5 * h_hi * n  # above the footprint's centre on the plane
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = np.stack([x, y, z], 1)
    T_world_obj[:3, 3] = centre
    half = 0.5 * np.array([length, width, h_hi])
    margin = padding * 2 * np.linalg.norm(half)
    inside = np.all(np.abs((cluster - centre) @ T_world_obj[:3, :3]) <= half, axis=1)
    padded = Box3D(-half - margin, half + margin)
    return FoundBox(T_world_obj, padded, Box3D(-half, half), int(inside.sum()), n)
