"""The CPU budget of a service process: torch's threads from the CPUs the process may use (its affinity and
cgroup quota, not the host's core count), passive OpenMP waits, and mapping below localization.

Two torch processes with spinning OpenMP threads on the same cores slow each other 13-30x: a thread that
waits for a descheduled partner spins through its time slice. `bench/results/cpu_sharing/` measures it.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from onepose.core.memory import keep_freed_memory

from .config import ServiceConfig

log = logging.getLogger("onepose.cpus")

CGROUP_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")  # cgroup v2: "<quota> <period>" or "max <period>"


def set_passive_waits() -> None:
    """OpenMP threads sleep instead of spinning while they wait (unless the operator chose otherwise). Read
    when torch loads its OpenMP runtime, so call it before torch is imported."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def available_cpus(cpu_max: Path = CGROUP_CPU_MAX) -> int:
    """CPUs this process may run on: its affinity mask, capped by the cgroup's CPU quota (rounded up)."""
    cpus = len(os.sched_getaffinity(0))
    try:
        quota, period = cpu_max.read_text().split()[:2]
        if quota != "max":
            cpus = min(cpus, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):  # no cgroup v2 here, or an unexpected format: the affinity stands
        pass
    return cpus


def configure_cpus(config: ServiceConfig, role: str) -> int:
    """torch intra-op threads for this process (ONEPOSE_TORCH_THREADS, else the available CPUs) and its
    allocator (ONEPOSE_MALLOC_KEEP_MB, onepose.core.memory); mapping
    processes ("mapper", "worker") also lower their priority by ONEPOSE_MAPPING_NICE, so that a localizer on
    the same CPUs keeps its latency. Returns the thread count."""
    import torch

    from onepose.features.extractors import set_xfeat_runtime

    threads = config.torch_threads or available_cpus()
    torch.set_num_threads(threads)
    keep_freed_memory(config.malloc_keep_mb)
    xfeat_runtime = set_xfeat_runtime(config.xfeat_runtime)
    nice = config.mapping_nice if role in ("mapper", "worker") else 0
    if nice:
        os.nice(nice)
    log.info(
        "cpu budget",
        extra={
            "fields": {
                "role": role,
                "torch_threads": threads,
                "xfeat_runtime": xfeat_runtime,
                "nice": os.nice(0),
                "malloc_keep_mb": config.malloc_keep_mb,
                "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            }
        },
    )
    return threads
