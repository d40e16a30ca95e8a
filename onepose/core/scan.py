"""What a scan upload says about itself before registration: its kind, its poses (if any), its scale source.

Three kinds: posed (camera poses in the object frame and a 3D box, as OnePose's capture app records), posed
without a box (an AR session's poses, the box found automatically), and unposed (images only: poses from
structure from motion, metric scale from a marker board, a known dimension, or none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import cv2
import numpy as np

from onepose.core.sequence import Box3D, DataError

DIMENSION_AXES = ("length", "width", "height")  # the box's longer side, its shorter side, its height


class ScanKind(StrEnum):
    POSED = "posed"
    POSED_NO_BOX = "posed_no_box"
    UNPOSED = "unposed"


@dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board (OpenCV's layout): squares across and down, side lengths in metres."""

    squares_x: int
    squares_y: int
    square_length_m: float
    marker_length_m: float
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise DataError("marker board: it needs at least 2 x 2 squares")
        if not (0 < self.marker_length_m < self.square_length_m):
            raise DataError("marker board: the marker must be smaller than its square, both positive")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise DataError(f"marker board: unknown ArUco dictionary {self.dictionary!r}")

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m, dictionary
        )


@dataclass(frozen=True)
class ScaleSource:
    """Where an unposed scan's metric scale comes from: "none" (object units: the object's measured diagonal
    is 1), "board" (a marker board in view), "dimension" (one side of the object, in metres)."""

    kind: str = "none"
    board: BoardSpec | None = None
    dimension_axis: str = ""  # one of DIMENSION_AXES
    dimension_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("none", "board", "dimension"):
            raise DataError(f"scale source {self.kind!r} is not one of none, board, dimension")
        if self.kind == "board" and self.board is None:
            raise DataError("scale source board: the board's layout is missing")
        if self.kind == "dimension":
            if self.dimension_axis not in DIMENSION_AXES:
                raise DataError(
                    f"known dimension: axis {self.dimension_axis!r} is not one of {DIMENSION_AXES}"
                )
            if not (np.isfinite(self.dimension_m) and self.dimension_m > 0):
                raise DataError(f"known dimension: length {self.dimension_m} m must be positive")


@dataclass(frozen=True)
class ScanInput:
    """A scan to register: N images of one camera, with what the upload knew about them."""

    kind: ScanKind
    name: str
    image_paths: list[Path]
    frame_ids: list[str]
    K: np.ndarray | None  # (N, 3, 3); None: estimated (unposed scans only)
    T_cam_world: np.ndarray | None  # (N, 4, 4) world-to-camera, metres (posed kinds)
    box: Box3D | None = None  # posed scans only
    scale: ScaleSource = field(default_factory=ScaleSource)
    # (N, 4) x0, y0, x1, y1 per frame, NaN rows where unknown: where the object is, for finding its 3D box
    # among others (a detector's or a user's boxes); None: the object is what the cameras look at
    boxes2d: np.ndarray | None = None
    # (N, 3) unit direction of gravity (down) in each camera, OpenCV axes, NaN rows where unknown (an AR
    # session's): the object frame's z is then up, and the support plane must face it
    gravity: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.image_paths)
        if self.K is None and self.kind != ScanKind.UNPOSED:
            raise DataError(f"{self.kind.value} scans need intrinsics for every frame")
        if (self.T_cam_world is None) != (self.kind == ScanKind.UNPOSED):
            state = "missing" if self.T_cam_world is None else "given"
            raise DataError(f"{self.kind.value} scan: camera poses are {state}")
        if (self.box is None) != (self.kind != ScanKind.POSED):
            raise DataError(
                f"{self.kind.value} scan: the 3D box is {'missing' if self.box is None else 'given'}"
            )
        if self.scale.kind != "none" and self.kind != ScanKind.UNPOSED:
            raise DataError("a scale source is for unposed scans; posed scans are metric already")
        arrays = (
            ("K", self.K),
            ("T_cam_world", self.T_cam_world),
            ("boxes2d", self.boxes2d),
            ("gravity", self.gravity),
        )
        for name, array in arrays:
            if array is not None and len(array) != n:
                raise DataError(f"scan: {len(array)} {name} for {n} images")


def parse_scale(board: str | None = None, dimension: str | None = None) -> ScaleSource:
    """A scale source from command-line text: board "SXxSY:SQUARE_M:MARKER_M[:DICT]" (e.g. 5x7:0.03:0.022),
    dimension "AXIS=METRES" (e.g. height=0.12); neither: none."""
    if board and dimension:
        raise DataError("give a marker board or a known dimension, not both")
    if board:
        try:
            squares, square, marker, *rest = board.split(":")
            sx, sy = (int(v) for v in squares.lower().split("x"))
            numbers = float(square), float(marker)
        except ValueError as e:
            raise DataError(
                f"marker board {board!r}: expected SXxSY:SQUARE_M:MARKER_M[:DICT] ({e})"
            ) from None
        return ScaleSource("board", BoardSpec(sx, sy, *numbers, *(rest[:1] or ["DICT_4X4_50"])))
    if dimension:
        axis, _, metres = dimension.partition("=")
        try:
            length = float(metres)
        except ValueError:
            raise DataError(
                f"known dimension {dimension!r}: expected AXIS=METRES, e.g. height=0.12"
            ) from None
        return ScaleSource("dimension", dimension_axis=axis, dimension_m=length)
    return ScaleSource()
