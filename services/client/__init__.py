"""Python client of the OnePose services: `OnePoseClient` and helpers that build frames from images."""

from .client import (
    OnePoseClient,
    encode_image,
    make_frame,
    pose_matrix,
    read_sequence_dir,
    sequence_frames,
)
from .loadtest import loadtest

__all__ = [
    "OnePoseClient",
    "encode_image",
    "loadtest",
    "make_frame",
    "pose_matrix",
    "read_sequence_dir",
    "sequence_frames",
]
