"""glibc malloc settings for a process that allocates and frees tens of MB of tensors every frame.

By default glibc hands large freed blocks back to the kernel (trim, munmap), so later tensors land on fresh
pages and page-fault on first touch. Kept memory cuts the faults of an estimated frame tenfold
(bench/results/allocator) and speeds an isolated loop of GATs matches and XFeat extractions by about 20 %;
whole frames measured no faster there. The price is that up to `megabytes` of freed memory per malloc arena
stays mapped after a peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1  # mallopt parameters (glibc malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 << 20  # glibc's cap: larger blocks are always mapped on their own
DEFAULT_KEEP_MB = 64  # services: ONEPOSE_MALLOC_KEEP_MB


def keep_freed_memory(megabytes: int) -> bool:
    """Blocks up to 32 MB come from the heap and up to `megabytes` of freed memory stays there instead of
    going back to the kernel. 0 keeps glibc's defaults. Returns whether the settings were applied (False on
    a libc without mallopt, e.g. musl or macOS)."""
    if megabytes <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(
        mallopt(M_TRIM_THRESHOLD, megabytes << 20)
    )
