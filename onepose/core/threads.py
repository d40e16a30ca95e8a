"""Scheduling of background threads next to the threads that serve frames."""

from __future__ import annotations

import os
import sys
import threading


def lower_thread_priority(nice: int) -> None:
    """Lowers the calling thread's scheduling priority by `nice` (Linux schedules threads on their own;
    elsewhere this would lower the whole process, so it does nothing there)."""
    if nice and sys.platform.startswith("linux"):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
