"""Background jobs (mapping): an in-process thread pool by default, RQ over Redis when distributed.

A job is named by import path, "package.module:function", and must live under an allow-listed package
prefix (ServiceConfig.job_modules, default "services."), checked where it is submitted and again where it
runs, so a message in the queue cannot run arbitrary code. Job functions look like

    def build_map(progress: Callable[[str, float, str], None], **kwargs) -> dict

with JSON-serialisable kwargs and result; progress(stage, fraction, message) is visible through status().
Nothing is pickled: RQ jobs use rq's JSONSerializer.
"""

from __future__ import annotations

import collections
import ctypes
import dataclasses
import importlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

import redis
import rq
from rq.exceptions import DuplicateJobError, NoSuchJobError
from rq.executions import Execution
from rq.job import Job as RQJob
from rq.job import JobStatus as RQState
from rq.results import Result
from rq.serializers import JSONSerializer

from .messages import redact


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


@dataclass
class JobStatus:
    job_id: str
    state: JobState
    stage: str  # last progress() report
    fraction: float
    message: str
    attempt: int  # 1 for the first run, counts up on retries; 0 while never started
    error: str | None  # set when state is "failed"
    result: dict | None  # set when state is "succeeded"


class JobNotFound(KeyError):
    """No job with this id (never submitted, or expired)."""


class JobQueue(Protocol):
    def submit(self, func: str, kwargs: dict, job_id: str, retries: int = 2) -> str:
        """Queue `func(progress, **kwargs)` under `job_id`, retried up to `retries` times on failure.
        Job ids are idempotency keys: submitting an id the queue still knows returns it unchanged."""

    def status(self, job_id: str) -> JobStatus:
        """JobNotFound for unknown ids."""

    def depth(self) -> int:
        """Jobs waiting to start."""

    def close(self) -> None: ...


def check_job_func(func: str, allowed: Sequence[str]) -> str:
    """`func` if it is a 'package.module:function' path under an allowed prefix, else ValueError.
    Nothing is imported, so an API process can check jobs it never runs."""
    module, _, name = func.partition(":")
    if not (module and name.isidentifier() and all(p.isidentifier() for p in module.split("."))):
        raise ValueError(f"job function must look like 'package.module:function', got {func!r}")
    if not any(module.startswith(p) or module == p.rstrip(".") for p in allowed):
        raise ValueError(f"job function {func!r} is not under an allowed package {tuple(allowed)}")
    return func


def resolve_job_func(func: str, allowed: Sequence[str]) -> Callable[..., dict]:
    module, _, name = check_job_func(func, allowed).partition(":")
    fn = getattr(importlib.import_module(module), name, None)
    if not callable(fn):
        raise ValueError(f"job function {func!r} does not exist")
    return fn


def _json_copy(value: Any, what: str) -> Any:
    """Round-trip through JSON: both queues accept and return exactly what RQ's serializer can carry."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what} must be JSON-serialisable: {e}") from e


def _error_text(e: BaseException) -> str:
    """What status() reports of a failure: clients see it, so without server paths or storage keys."""
    return redact(f"{type(e).__name__}: {e}")


def _checked_result(result: Any) -> dict:
    if not isinstance(result, dict):
        raise TypeError(f"job functions must return a dict, got {type(result).__name__}")
    return _json_copy(result, "job result")


# --------------------------------------------------------------------------------------------- in-process


class JobTimedOut(RuntimeError):
    """An attempt ran longer than the queue's job timeout."""


class InProcessQueue:
    """Jobs run on threads of this process, at most `workers` at once (single-node deployments, tests).
    Lost on exit.

    Statuses of finished jobs are kept for the `keep_finished` most recent ones, so a long-running
    embedded mapper does not grow without bound.

    An attempt that runs past `job_timeout_s` fails without a retry, as RQ's job timeout does: a thread
    cannot be killed, so the job's next progress report raises JobTimedOut (mapping reports per image and
    per pair), and status() reports it failed from then on even if it never reports again (a hung native
    call); whatever the thread does afterwards no longer changes its status. Its worker slot is given up
    when the timeout is noticed, so a hung thread never keeps the next job waiting.
    """

    def __init__(
        self,
        workers: int = 1,
        *,
        allowed_modules: Sequence[str],
        keep_finished: int = 1000,
        job_timeout_s: float = 3600.0,
    ):
        self._allowed = tuple(allowed_modules)
        self._workers = workers
        self._lock = threading.Lock()
        self._jobs: dict[str, JobStatus] = {}
        self._waiting: collections.deque[tuple[str, Callable[..., dict], dict, int]] = collections.deque()
        self._slots: dict[str, threading.Thread] = {}  # job id -> the thread running it in a worker slot
        self._started: dict[str, float] = {}  # monotonic start of the running attempt
        self._finished: collections.deque[str] = collections.deque()
        self._keep_finished = keep_finished
        self._closed = False
        self.job_timeout_s = job_timeout_s

    def submit(self, func: str, kwargs: dict, job_id: str, retries: int = 2) -> str:
        fn = resolve_job_func(func, self._allowed)
        kwargs = _json_copy(kwargs, "job kwargs")
        with self._lock:
            if job_id in self._jobs:
                return job_id
            if self._closed:
                raise RuntimeError("the job queue is closed")
            self._jobs[job_id] = JobStatus(job_id, JobState.QUEUED, "", 0.0, "", 0, None, None)
            self._waiting.append((job_id, fn, kwargs, retries))
            self._dispatch_locked()
        return job_id

    def _dispatch_locked(self) -> None:
        while self._waiting and len(self._slots) < self._workers and not self._closed:
            job = self._waiting.popleft()
            thread = threading.Thread(target=self._run, args=job, name=f"onepose-job-{job[0]}", daemon=True)
            self._slots[job[0]] = thread
            thread.start()

    def _update_locked(self, job_id: str, **changes: Any) -> None:
        current = self._jobs.get(job_id)
        if current is None or current.state in (JobState.SUCCEEDED, JobState.FAILED):
            return  # forgotten, or ended (a timed-out job's thread may still be running)
        self._jobs[job_id] = dataclasses.replace(current, **changes)
        if changes.get("state") in (JobState.SUCCEEDED, JobState.FAILED):
            self._started.pop(job_id, None)
            self._slots.pop(job_id, None)  # the slot goes to the next job, even if the thread still runs
            self._dispatch_locked()
            self._finished.append(job_id)
            while len(self._finished) > self._keep_finished:
                self._jobs.pop(self._finished.popleft(), None)

    def _check_deadline_locked(self, job_id: str) -> None:
        started = self._started.get(job_id)
        if started is not None and time.monotonic() - started > self.job_timeout_s:
            error = f"JobTimedOut: the attempt ran longer than the job timeout of {self.job_timeout_s:g} s"
            self._update_locked(job_id, state=JobState.FAILED, error=error)

    def _run(self, job_id: str, fn: Callable[..., dict], kwargs: dict, retries: int) -> None:
        me = threading.current_thread()

        def update(**changes: Any) -> None:
            """Changes the job's status while this thread still runs it (not after its timeout)."""
            with self._lock:
                self._check_deadline_locked(job_id)
                if self._slots.get(job_id) is not me:
                    raise JobTimedOut(
                        f"the attempt ran longer than the job timeout of {self.job_timeout_s:g} s"
                    )
                self._update_locked(job_id, **changes)

        def progress(stage: str, fraction: float, message: str = "") -> None:
            update(stage=stage, fraction=_clamp(fraction), message=message)

        try:
            for attempt in range(1, retries + 2):
                with self._lock:
                    self._started[job_id] = time.monotonic()
                update(state=JobState.RUNNING, attempt=attempt, stage="", fraction=0.0, message="")
                try:
                    result = _checked_result(fn(progress, **kwargs))
                except JobTimedOut:
                    return  # already failed; a retry would time out alike
                except Exception as e:
                    if attempt > retries:
                        update(state=JobState.FAILED, error=_error_text(e))
                    continue
                update(state=JobState.SUCCEEDED, fraction=1.0, result=result)
                return
        except JobTimedOut:
            return  # ended while it ran (timed out): a late result changes nothing

    def status(self, job_id: str) -> JobStatus:
        with self._lock:
            if job_id not in self._jobs:
                raise JobNotFound(job_id)
            self._check_deadline_locked(job_id)
            return dataclasses.replace(self._jobs[job_id])

    def depth(self) -> int:
        with self._lock:
            return sum(s.state == JobState.QUEUED for s in self._jobs.values())

    def close(self) -> None:
        """Drop jobs not yet started and wait for the running ones, each at most until its timeout."""
        with self._lock:
            self._closed = True
            self._waiting.clear()
            running = [(thread, self._started.get(job_id)) for job_id, thread in self._slots.items()]
        for thread, started in running:
            left = self.job_timeout_s - (time.monotonic() - started) if started is not None else None
            thread.join(timeout=None if left is None else max(0.0, left))


def _clamp(fraction: float) -> float:
    return min(1.0, max(0.0, float(fraction)))


# --------------------------------------------------------------------------------------------------- RQ

# rq states not listed here (queued, scheduled for a retry interval, deferred, rate limited...) are waiting
_STATES = {
    RQState.STARTED: JobState.RUNNING,
    RQState.FINISHED: JobState.SUCCEEDED,
    RQState.FAILED: JobState.FAILED,
    RQState.STOPPED: JobState.FAILED,
    RQState.CANCELED: JobState.FAILED,
}


class _GuardedJob(RQJob):
    """An rq Job that only ever calls the entry point below: rq would otherwise import and run whatever
    function name a message in Redis carries."""

    allowed_modules: tuple[str, ...] = ()  # set by the _Worker performing it; empty (no worker) runs nothing

    @property
    def func(self):
        if self.func_name != _RQ_ENTRY:
            raise PermissionError(f"refusing to run {self.func_name!r}: jobs must go through {_RQ_ENTRY}")
        return super().func


def _rq_entry(func: str, kwargs: dict) -> dict:
    """Runs inside the rq work horse: resolves `func` against this worker's allow-list, counts the
    attempt and stores progress in job.meta, which status() reads from any process."""
    job = rq.get_current_job()
    fn = resolve_job_func(func, job.allowed_modules)
    meta = job.meta
    meta.update(attempt=int(meta.get("attempt", 0)) + 1, stage="", fraction=0.0, message="", error=None)
    job.save_meta()

    def progress(stage: str, fraction: float, message: str = "") -> None:
        meta.update(stage=stage, fraction=_clamp(fraction), message=message)
        job.save_meta()

    try:
        return _checked_result(fn(progress, **kwargs))
    except BaseException as e:  # includes rq's JobTimeoutException
        meta["error"] = _error_text(e)
        job.save_meta()
        raise


_RQ_ENTRY = f"{__name__}.{_rq_entry.__name__}"


class RQQueue:
    """Jobs in Redis, run by `run_worker` processes anywhere; survives restarts of both sides."""

    def __init__(
        self,
        redis_url: str,
        name: str = "onepose-mapping",
        job_timeout_s: int = 3600,
        result_ttl_s: int = 7 * 24 * 3600,
        *,
        allowed_modules: Sequence[str],
    ):
        self._allowed = tuple(allowed_modules)
        self._redis = redis.Redis.from_url(redis_url)
        self._queue = rq.Queue(name, connection=self._redis, serializer=JSONSerializer, job_class=_GuardedJob)
        self.job_timeout_s = job_timeout_s
        self.result_ttl_s = result_ttl_s

    def submit(self, func: str, kwargs: dict, job_id: str, retries: int = 2) -> str:
        check_job_func(func, self._allowed)
        try:
            self._queue.enqueue_call(
                _RQ_ENTRY,
                kwargs={"func": func, "kwargs": _json_copy(kwargs, "job kwargs")},
                job_id=job_id,
                timeout=self.job_timeout_s,
                result_ttl=self.result_ttl_s,
                failure_ttl=self.result_ttl_s,
                retry=rq.Retry(max=retries) if retries > 0 else None,
                meta={"attempt": 0},
                unique=True,  # atomic: two API replicas submitting one id enqueue it once
            )
        except DuplicateJobError:
            pass
        return job_id

    def status(self, job_id: str) -> JobStatus:
        try:
            job = _GuardedJob.fetch(job_id, connection=self._redis, serializer=JSONSerializer)
        except NoSuchJobError:
            raise JobNotFound(job_id) from None
        state = _STATES.get(job.get_status(refresh=False), JobState.QUEUED)
        meta = job.meta
        error = result = None
        if state == JobState.FAILED:
            # the entry point's message, else rq's (a job abandoned by a dead worker never reached it)
            error = meta.get("error") or redact(_last_line(job.latest_result()))
        elif state == JobState.SUCCEEDED:
            result = job.return_value()
        return JobStatus(
            job_id=job_id,
            state=state,
            stage=str(meta.get("stage", "")),
            fraction=1.0 if state == JobState.SUCCEEDED else float(meta.get("fraction", 0.0)),
            message=str(meta.get("message", "")),
            attempt=int(meta.get("attempt", 0)),
            error=error,
            result=result,
        )

    def depth(self) -> int:
        return self._queue.count

    def close(self) -> None:
        self._redis.close()


def _last_line(result: Result | None) -> str:
    text = (result.exc_string if result is not None else None) or "job failed"
    return text.strip().splitlines()[-1]


class _Worker(rq.Worker):
    """rq's forking worker with a configurable abandoned-job delay (rq fixes the grace at 60 s; see
    WorkerTiming), and a work horse that dies with it."""

    def __init__(self, *args: Any, heartbeat_grace_s: int, allowed_modules: tuple[str, ...], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.heartbeat_grace_s = heartbeat_grace_s
        self.allowed_modules = allowed_modules

    def perform_job(self, job: RQJob, queue: rq.Queue, execution: Execution) -> bool:
        job.allowed_modules = self.allowed_modules  # read by _rq_entry, in this work horse
        return super().perform_job(job, queue, execution)

    def get_heartbeat_ttl(self, job: RQJob, working_time: float = 0.0) -> int:
        # rq shrinks this as the job nears its timeout; a job overrunning it (the horse is only killed at
        # timeout + 60 s) would then look abandoned and run twice, so the TTL stays constant here.
        return int(self.job_monitoring_interval) + self.heartbeat_grace_s

    def handle_job_failure(self, job: RQJob, queue: rq.Queue, *args: Any, **kwargs: Any) -> None:
        if not self.is_horse:
            # A horse that died (OOM, timeout kill) left attempt/progress in Redis; this process's copy of
            # the job predates them, and saving it for the retry would roll them back.
            job.get_meta(refresh=True)
        super().handle_job_failure(job, queue, *args, **kwargs)

    def subscribe(self) -> None:
        """rq's command channel, polled every second instead of every 60 s: redis-py 8's
        PubSubWorkerThread.stop() joins without a timeout, so a warm shutdown would otherwise hang for up
        to a minute after the unsubscribe."""
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(
            sleep_time=1, daemon=True, exception_handler=self._pubsub_exception_handler
        )

    def setup_work_horse_signals(self) -> None:
        super().setup_work_horse_signals()
        # The horse runs in its own process group; without this it would outlive a SIGKILLed worker and
        # keep running a job that a cleanup is about to hand to another worker.
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
            if os.getppid() != self.pid:  # the worker died before prctl took effect
                os._exit(1)


@dataclass(frozen=True)
class WorkerTiming:
    """How fast the job of a SIGKILLed worker is handed to another: its StartedJobRegistry entry expires
    heartbeat_grace_s to heartbeat_interval_s + heartbeat_grace_s after the kill, and a live worker notices
    at its next maintenance (every maintenance_interval_s; an idle one checks every poll_timeout_s, a busy
    one when its job ends). Smaller is faster recovery for more Redis traffic; the grace must cover a
    stalled heartbeat (a Redis failover, a paused VM) or a live job would be run twice."""

    heartbeat_interval_s: int
    heartbeat_grace_s: int
    maintenance_interval_s: int
    poll_timeout_s: int


def run_worker(
    redis_url: str,
    name: str = "onepose-mapping",
    burst: bool = False,
    *,
    timing: WorkerTiming,
    allowed_modules: Sequence[str],
    worker_name: str | None = None,
    logging_level: str | None = "INFO",
) -> bool:
    """Run an RQ worker on queue `name` until stopped (SIGTERM: finish the current job first, then exit),
    or until the queue is empty with `burst`. Returns whether any job ran.

    Jobs may only come from packages under `allowed_modules` (ServiceConfig.job_modules of this process).
    """
    worker = _Worker(
        [name],
        name=worker_name,
        connection=redis.Redis.from_url(redis_url),
        serializer=JSONSerializer,
        job_class=_GuardedJob,
        job_monitoring_interval=timing.heartbeat_interval_s,
        maintenance_interval=timing.maintenance_interval_s,
        worker_ttl=timing.poll_timeout_s + 15,  # rq blocks on Redis for worker_ttl - 15 s when idle
        heartbeat_grace_s=timing.heartbeat_grace_s,
        allowed_modules=tuple(allowed_modules),
    )
    return worker.work(burst=burst, logging_level=logging_level)


def queue_from_url(url: str, allowed_modules: Sequence[str], job_timeout_s: int = 3600) -> JobQueue:
    """'' or 'inprocess' -> InProcessQueue; 'redis://...' / 'rediss://...' -> RQQueue; both accept only jobs
    under `allowed_modules` and fail an attempt that runs past job_timeout_s."""
    if url in ("", "inprocess"):
        return InProcessQueue(allowed_modules=allowed_modules, job_timeout_s=job_timeout_s)
    if url.startswith(("redis://", "rediss://", "unix://")):
        return RQQueue(url, job_timeout_s=job_timeout_s, allowed_modules=allowed_modules)
    raise ValueError(f"unsupported job queue URL {url!r} (use 'inprocess' or redis://host:port/db)")
