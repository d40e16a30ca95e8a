"""Waiting for a condition by polling it against a deadline, instead of sleeping a fixed time and hoping."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(
    predicate: Callable[[], T], timeout_s: float = 10.0, what: str = "", poll_s: float = 0.02
) -> T:
    """Calls `predicate` until it returns something truthy and returns that; fails after `timeout_s`.

    The timeout bounds a hang, it is not a measurement: pick it generous, a loaded machine only makes the
    wait longer, never the test fail.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what or predicate}")
        time.sleep(poll_s)
