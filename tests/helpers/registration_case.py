"""A scan to register: a hand-held orbit around a textured box in a room, a ChArUco board on the floor."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from onepose.core.scan import BoardSpec
from onepose.core.sequence import Box3D, PosedSequence
from onepose.readers import read_scan
from onepose.synthetic.meshes import make_object
from onepose.synthetic.render import FloorBoard
from onepose.synthetic.video import VideoConfig, render_video

BOARD = BoardSpec(5, 7, 0.03, 0.022)
ORBIT = VideoConfig(frames=120, deg_per_frame=3.0, occlusion=None, cut_at=None)


def render_registration_scan(root: Path, seed: int = 0) -> tuple[PosedSequence, Box3D]:
    """(every 4th frame of the orbit with its true poses and annotated box, the mesh's tight box)."""
    obj = make_object("box", seed)
    board_centre = (float(obj.box.max[0]) + 0.03 + BOARD.squares_x * BOARD.square_length_m / 2, 0.0)
    render_video(root, obj, ORBIT, seed=seed, floor_board=FloorBoard(BOARD, board_centre, yaw_deg=15.0))
    seq = read_scan(root)
    return seq.subset(range(0, len(seq), 4)), Box3D(obj.mesh.vertices.min(0), obj.mesh.vertices.max(0))


def tight_box(size) -> Box3D:
    half = np.asarray(size, float) / 2
    return Box3D(-half, half)
