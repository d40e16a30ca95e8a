"""Readers turning datasets on disk into PosedSequence."""

from __future__ import annotations

from onepose.readers.bop import list_bop_objects, read_bop_scene
from onepose.readers.onepose_layout import read_onepose_sequence
from onepose.readers.scan import read_scan

__all__ = ["list_bop_objects", "parse_slice", "read_bop_scene", "read_onepose_sequence", "read_scan"]


def parse_slice(text: str) -> slice:
    """'START:STOP[:STEP]' (any part may be empty) -> slice, for command-line frame selections."""
    parts = text.strip().split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"malformed slice {text!r}: expected START:STOP or START:STOP:STEP, e.g. 0:200:4")
    try:
        start, stop, *step = (int(p) if p.strip() else None for p in parts)
    except ValueError:
        raise ValueError(
            f"malformed slice {text!r}: START, STOP and STEP must be integers or empty"
        ) from None
    step = step[0] if step else None
    if step == 0:
        raise ValueError(f"malformed slice {text!r}: STEP must not be zero")
    return slice(start, stop, step)
