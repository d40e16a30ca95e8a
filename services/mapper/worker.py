"""`python -m services.mapper.worker`: an RQ worker executing mapping jobs
(run as many as needed, anywhere)."""

from __future__ import annotations

from ..common.config import ServiceConfig
from ..common.cpus import configure_cpus, set_passive_waits
from ..common.jobs import WorkerTiming, run_worker
from ..common.server import setup_logging, start_metrics


def main() -> None:
    set_passive_waits()  # before a job imports torch
    config = ServiceConfig()
    if not config.queue.startswith("redis://"):
        raise SystemExit(
            "ONEPOSE_QUEUE must be a redis:// URL for separate workers (inprocess runs jobs in the mapper)"
        )
    setup_logging(config.log_level)
    configure_cpus(config, "worker")
    start_metrics(config.metrics_port)
    timing = WorkerTiming(
        heartbeat_interval_s=config.worker_heartbeat_s,
        heartbeat_grace_s=config.worker_heartbeat_grace_s,
        maintenance_interval_s=config.worker_maintenance_s,
        poll_timeout_s=config.worker_poll_s,
    )
    run_worker(config.queue, "onepose-mapping", timing=timing, allowed_modules=config.job_modules)


if __name__ == "__main__":
    main()
