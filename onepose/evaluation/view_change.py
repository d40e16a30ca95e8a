"""Real query frames seen turned or smaller, with an exactly known effect: the novel-views protocol.

Roll: the camera turned about its optical axis by an angle. The image changes by the homography
K R K^-1 (exact for any intrinsics), the pose by R, K not at all: parts of the frame turn out of it (a
quarter turn of a 640 x 480 frame loses 80 px at each side). `whole_frame` instead grows the canvas to the
turned frame's bounding box, as a phone turned to portrait keeps its whole picture: K's principal point
moves by the canvas offset, exactly. Scale: the image downscaled by a factor
(area interpolation, like a camera farther away with the same optics); K scales with it exactly, using the
pixel-centre convention of the rest of the code, and the pose stays. Boxes follow. Nothing here may feed
training: it measures.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from onepose.core.sequence import PosedSequence, encoded_image_size


def roll_rotation(deg: float) -> np.ndarray:
    """(3, 3) rotation of camera coordinates about the optical axis: the image turns by `deg`
    (counter-clockwise as displayed, y down)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy): pixel centres at integers, x' = sx (x + 0.5) - 0.5."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


@dataclass(frozen=True)
class ChangedViewSequence(PosedSequence):
    """`source` frames downscaled by `scale`, then turned by rolls_deg[i]; K, poses and boxes match them."""

    source: PosedSequence | None = None
    rolls_deg: np.ndarray | None = None
    scale: float = 1.0
    sizes: list[tuple[int, int]] | None = None  # (width, height) after scaling
    canvases: list[tuple[int, int]] | None = None  # (width, height) after turning
    scaled_K: np.ndarray | None = None  # (N, 3, 3) of the scaled frames, before turning

    def subset(self, indices: list[int] | np.ndarray) -> ChangedViewSequence:
        indices = [int(i) for i in indices]
        return replace(
            super().subset(indices),
            source=self.source.subset(indices),
            rolls_deg=self.rolls_deg[indices],
            sizes=[self.sizes[i] for i in indices],
            canvases=[self.canvases[i] for i in indices],
            scaled_K=self.scaled_K[indices],
        )

    def load_image(self, i: int) -> np.ndarray:
        image = self.source.load_image(i)
        w, h = self.sizes[i]
        if (w, h) != image.shape[1::-1]:
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        if self.rolls_deg[i] % 360:
            H = self.K[i] @ roll_rotation(self.rolls_deg[i]) @ np.linalg.inv(self.scaled_K[i])
            image = cv2.warpPerspective(
                image, H, self.canvases[i], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
        return image


def turned_canvas(K: np.ndarray, R: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """K and (width, height) of the canvas that holds the whole frame of `size` turned by R: its pixel
    edges' bounding box, the top-left edge at (-0.5, -0.5) as in every image."""
    w, h = size
    edges = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    turned = cv2.perspectiveTransform(edges[None], K @ R @ np.linalg.inv(K))[0]
    low = turned.min(0)
    canvas = np.ceil(turned.max(0) - low - 1e-6).astype(int)
    shift = np.array([[1.0, 0.0, -0.5 - low[0]], [0.0, 1.0, -0.5 - low[1]], [0.0, 0.0, 1.0]])
    return shift @ K, (int(canvas[0]), int(canvas[1]))


def change_view(
    seq: PosedSequence,
    roll_deg: float | str = 0.0,
    scale: float = 1.0,
    seed: int = 0,
    whole_frame: bool = False,
) -> PosedSequence:
    """`seq` with every frame turned by roll_deg ("random": uniform in [0, 360) per frame, from seed) and
    downscaled by `scale` (0 < scale <= 1); whole_frame: on a canvas that keeps all of the turned frame."""
    if not 0 < scale <= 1:
        raise ValueError(f"--query-scale must be in (0, 1], got {scale}")
    n = len(seq)
    rolls = (
        np.random.default_rng(seed).uniform(0, 360, n)
        if roll_deg == "random"
        else np.full(n, float(roll_deg))
    )
    if scale == 1 and not np.any(rolls % 360):
        return seq
    K, T, sizes, canvases, boxes = seq.K.copy(), seq.T_cam_obj.copy(), [], [], None
    scaled_K = seq.K.copy()
    if seq.boxes2d is not None:
        boxes = np.full_like(seq.boxes2d, np.nan)
    for i in range(n):
        w, h = encoded_image_size(Path(seq.image_paths[i]).read_bytes(), str(seq.image_paths[i]))
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        sizes.append(size)
        scaled_K[i] = scaled_intrinsics(seq.K[i], size[0] / w, size[1] / h)
        R = roll_rotation(rolls[i])
        K[i], canvas = (
            turned_canvas(scaled_K[i], R, size) if whole_frame and rolls[i] % 360 else (scaled_K[i], size)
        )
        canvases.append(canvas)
        T[i, :3] = R @ T[i, :3]
        if boxes is not None and not np.isnan(seq.boxes2d[i]).any():
            x0, y0, x1, y1 = seq.boxes2d[i]
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
            corners = (corners + 0.5) * [size[0] / w, size[1] / h] - 0.5
            H = K[i] @ R @ np.linalg.inv(scaled_K[i])
            moved = cv2.perspectiveTransform(corners[None], H)[0]
            boxes[i] = [*moved.min(0), *moved.max(0)]
    fields = {f: getattr(seq, f) for f in PosedSequence.__dataclass_fields__}
    fields.update(
        K=K,
        T_cam_obj=T,
        boxes2d=boxes,
        extra={
            **seq.extra,
            "view_change": {"roll_deg": roll_deg, "scale": scale, "whole_frame": whole_frame},
        },
    )
    return ChangedViewSequence(
        **fields,
        source=seq,
        rolls_deg=rolls,
        scale=scale,
        sizes=sizes,
        canvases=canvases,
        scaled_K=scaled_K,
    )
