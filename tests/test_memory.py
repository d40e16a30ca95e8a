"""The allocator setting keeps freed memory in the process: later frames reuse pages instead of faulting."""

import subprocess
import sys

import pytest

# six 8 MB blocks live at once, freed, six times over: the page faults of the last five rounds
ROUNDS = """
import resource, sys
import numpy as np
from onepose.core.memory import keep_freed_memory
applied = keep_freed_memory(int(sys.argv[1]))
def round_():
    blocks = [np.ones(1 << 20) for _ in range(6)]  # 8 MB each, every page touched
    del blocks
round_()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    round_()
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def faults(keep_mb: int) -> tuple[bool, int]:
    out = subprocess.run(
        [sys.executable, "-c", ROUNDS, str(keep_mb)], capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_memory_is_reused_without_page_faults():
    applied, kept = faults(64)
    default_applied, default = faults(0)
    assert applied and not default_applied
    # glibc's default trims the freed blocks and faults them in again (numpy asks for huge pages where it
    # can, so fewer faults than the 4 kB pages touched: 61,440)
    assert default > 5000
    assert kept < default // 50
