"""How well a registration recovered a scan: camera error after a similarity alignment, box overlap, scale."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onepose.core.geometry import camera_center, inverse, rotation_angle_deg
from onepose.core.sequence import Box3D, PosedSequence
from onepose.registration.scale import umeyama


@dataclass(frozen=True)
class Alignment:
    """x_true = s R x_found + t: the similarity taking the found object frame onto the true one."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def pose(self, T_cam_found: np.ndarray) -> np.ndarray:
        """An object-to-camera pose in the found frame, expressed in the true frame (metres of the found
        frame: a scale error shows up as translation error, as it would for a user)."""
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = self.R, self.t / self.s
        return T_cam_found @ inverse(S)


def align(found: PosedSequence, true: PosedSequence) -> tuple[Alignment, np.ndarray]:
    """Similarity from the found camera centres onto the true ones of the same frames (by frame id);
    also the indices of those frames in `true`."""
    index = {f: i for i, f in enumerate(true.frame_ids)}
    rows = np.array([index[f] for f in found.frame_ids])
    s, R, t = umeyama(
        np.stack([camera_center(T) for T in found.T_cam_obj]),
        np.stack([camera_center(T) for T in true.T_cam_obj[rows]]),
    )
    return Alignment(s, R, t), rows


def camera_errors(found: PosedSequence, true: PosedSequence) -> dict:
    """ATE (RMSE of camera centres after the similarity alignment, in the true frame's metres and as a share
    of the median camera distance), mean rotation error, and the alignment's scale error (0: right scale)."""
    a, rows = align(found, true)
    centres = np.stack([camera_center(T) for T in found.T_cam_obj]) @ (a.s * a.R).T + a.t
    truth = np.stack([camera_center(T) for T in true.T_cam_obj[rows]])
    ate = float(np.sqrt(((centres - truth) ** 2).sum(1).mean()))
    rot = [
        rotation_angle_deg(T[:3, :3] @ a.R.T, G[:3, :3])
        for T, G in zip(found.T_cam_obj, true.T_cam_obj[rows], strict=True)
    ]
    reach = float(np.median(np.linalg.norm(truth, axis=1)))
    return {
        "ate_m": ate,
        "ate_share": ate / reach,
        "rotation_deg": float(np.mean(rot)),
        "scale_error": abs(a.s - 1.0),
        "registered_share": len(rows) / len(true),
    }


def box_iou(box_a: Box3D, T_a: np.ndarray, box_b: Box3D, samples: int = 200_000, seed: int = 0) -> float:
    """IoU of box a (posed in b's frame by T_a, a similarity as a 4x4 whose rotation block may carry scale)
    and axis-aligned box b, by Monte Carlo over a's volume and b's."""
    rng = np.random.default_rng(seed)
    inv = np.linalg.inv(T_a)

    def sample(box: Box3D) -> np.ndarray:
        return box.min + rng.random((samples, 3)) * (box.max - box.min)

    def inside(box: Box3D, points: np.ndarray) -> np.ndarray:
        return np.all((points >= box.min) & (points <= box.max), axis=1)

    vol_a = float(np.prod(box_a.max - box_a.min)) * abs(np.linalg.det(T_a[:3, :3]))
    vol_b = float(np.prod(box_b.max - box_b.min))
    points_a = sample(box_a) @ T_a[:3, :3].T + T_a[:3, 3]  # in b's frame
    share_a_in_b = inside(box_b, points_a).mean()
    points_b = sample(box_b) @ inv[:3, :3].T + inv[:3, 3]
    share_b_in_a = inside(box_a, points_b).mean()
    intersection = 0.5 * (share_a_in_b * vol_a + share_b_in_a * vol_b)
    return float(intersection / (vol_a + vol_b - intersection))


def found_box_iou(
    found: PosedSequence, true: PosedSequence, found_box: Box3D | None = None, true_box: Box3D | None = None
) -> float:
    """IoU of the found box (default: the found scan's) with the true one (default: the true scan's), the
    found one taken into the true frame by the scans' camera alignment."""
    a, _ = align(found, true)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = a.s * a.R, a.t
    return box_iou(found_box or found.box, T, true_box or true.box)
