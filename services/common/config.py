"""Every environment variable the services and the client read, with its default and meaning.

`ServiceConfig()` and `ClientConfig()` read the environment when built; the code that needs a setting gets it
from one of them, and nothing else in services/ reads an ONEPOSE_* variable (a test checks). An empty
value counts as unset. `python -m services.common.config --markdown` prints the settings table of README.md.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

from onepose.core.memory import DEFAULT_KEEP_MB

MiB = 1024 * 1024
_JOB_MODULES = "services."


def _setting(
    env: str,
    default: str,
    meaning: str,
    parse: Callable[[str], Any] = str,
    computed: Callable[[], str] | None = None,
) -> Any:
    """A field read from $env when the config is built, converted by `parse`. Unset or empty: `default`, or
    `computed()` where the default depends on the process (its cwd); `default` is what the table shows."""

    def read() -> Any:
        return parse(os.environ.get(env) or (computed() if computed else default))

    return field(default_factory=read, metadata={"env": env, "default": default, "meaning": meaning})


def _csv(value: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in value.split(",") if p.strip())


@dataclass(frozen=True)
class ServiceConfig:
    store: str = _setting(
        "ONEPOSE_STORE",
        "file://$PWD/outputs/store",
        "bundle store: `file:///abs/path` (embedded) or `s3://bucket/prefix`",
        computed=lambda: "file://" + os.path.abspath("outputs/store"),
    )
    s3_endpoint: str = _setting(
        "ONEPOSE_S3_ENDPOINT", "", "S3 endpoint URL of an `s3://` store (MinIO, ...); empty: AWS"
    )
    queue: str = _setting(
        "ONEPOSE_QUEUE",
        "inprocess",
        "job queue: `inprocess` (jobs run in the mapper process) or `redis://host:port/db` (RQ workers)",
    )
    job_modules: tuple[str, ...] = _setting(
        "ONEPOSE_JOB_MODULES",
        _JOB_MODULES,
        "comma-separated package prefixes job functions may come from (checked on submit and in the worker)",
        lambda v: _csv(v) or _csv(_JOB_MODULES),
    )
    auth_tokens: tuple[str, ...] = _setting(
        "ONEPOSE_AUTH_TOKENS",
        "",
        "comma-separated bearer tokens; empty disables authentication (local use only)",
        _csv,
    )
    mapper_addr: str = _setting("ONEPOSE_MAPPER_ADDR", "0.0.0.0:50051", "mapper gRPC listen address")
    localizer_addr: str = _setting("ONEPOSE_LOCALIZER_ADDR", "0.0.0.0:50052", "localizer gRPC listen address")
    metrics_port: int = _setting(
        "ONEPOSE_METRICS_PORT", "0", "Prometheus metrics port; 0: no metrics endpoint", int
    )
    cache_bytes: int = _setting(
        "ONEPOSE_CACHE_BYTES", str(2048 * MiB), "localizer bundle cache size in bytes (2 GiB)", int
    )
    max_message_bytes: int = _setting(
        "ONEPOSE_MAX_MESSAGE_BYTES", str(8 * MiB), "largest gRPC message in bytes (8 MiB)", int
    )
    max_frame_side: int = _setting(
        "ONEPOSE_MAX_FRAME_SIDE", "4096", "largest accepted image side in pixels", int
    )
    max_streams: int = _setting("ONEPOSE_MAX_STREAMS", "16", "concurrent pose streams per localizer", int)
    max_stream_objects: int = _setting("ONEPOSE_MAX_STREAM_OBJECTS", "4", "objects tracked per stream", int)
    max_scan_frames: int = _setting("ONEPOSE_MAX_SCAN_FRAMES", "2000", "frames per uploaded scan", int)
    max_scan_bytes: int = _setting(
        "ONEPOSE_MAX_SCAN_BYTES", str(2048 * MiB), "bytes per uploaded scan (2 GiB)", int
    )
    version_ttl_s: float = _setting(
        "ONEPOSE_VERSION_TTL_S",
        "2.0",
        "seconds a localizer trusts its view of an object's published version",
        float,
    )
    localizer_processes: int = _setting(
        "ONEPOSE_LOCALIZER_PROCESSES",
        "1",
        "localizer processes serving its one address (SO_REUSEPORT: the kernel spreads connections, a stream "
        "stays on its connection's process), the CPUs shared out between them: per-frame work of anchored "
        "streams is bound by each process's interpreter lock; 0: one per available CPU. Stream limits apply "
        "per process",
        int,
    )
    workers: int = _setting(
        "ONEPOSE_GRPC_WORKERS",
        "32",
        "gRPC threads for unary RPCs and health (mapper: open streams get threads of their own on top; "
        "localizer: its frame pool has this many threads more than the open-stream limit)",
        int,
    )
    torch_threads: int = _setting(
        "ONEPOSE_TORCH_THREADS",
        "0",
        "torch intra-op threads per process; 0: the CPUs the process may use (affinity, cgroup quota)",
        int,
    )
    xfeat_runtime: str = _setting(
        "ONEPOSE_XFEAT_RUNTIME",
        "auto",
        "what runs XFeat's network: `torch`, `onnxruntime` (the `onnx` extra, which the services extra "
        "pulls; outputs within 2e-4 of torch's, estimated LM-O frames 74.6 -> 54.7 ms p50 at the same "
        "accuracy, bench/results/xfeat_runtime) or `auto`: onnxruntime where installed, else torch",
    )
    malloc_keep_mb: int = _setting(
        "ONEPOSE_MALLOC_KEEP_MB",
        str(DEFAULT_KEEP_MB),
        "freed memory (MB per malloc arena) a process keeps instead of returning it to the kernel: a tenth "
        "of the page faults per estimated frame (bench/results/allocator; frame time unchanged there); 0: "
        "glibc's defaults",
        int,
    )
    mapping_nice: int = _setting(
        "ONEPOSE_MAPPING_NICE",
        "10",
        "how much lower the priority of mapper and worker processes is (nice), so that localization "
        "sharing their CPUs keeps its latency; 0: unchanged",
        int,
    )
    max_engines: int = _setting(
        "ONEPOSE_MAX_ENGINES",
        "32",
        "localizer: shared (object, version, matcher) localizers and detectors kept ready, least recently "
        "used dropped first",
        int,
    )
    estimate_slots: int = _setting(
        "ONEPOSE_ESTIMATE_SLOTS",
        "0",
        "localizer: estimator and detector runs at once, shared by every stream and call, the rest wait in "
        "line (concurrent runs on few cores slow each other down more than they gain); 0: the available "
        "CPUs over the torch threads, at least 1",
        int,
    )
    stream_catch_up_frames: int = _setting(
        "ONEPOSE_STREAM_CATCH_UP_FRAMES",
        "8",
        "localizer: frames a tracking stream received while busy that are then followed by optical flow "
        "only (each answered), so the track survives a slow estimate; older ones are skipped. 0: only "
        "the latest frame is processed",
        int,
    )
    verify_workers: int = _setting(
        "ONEPOSE_VERIFY_WORKERS",
        "1",
        "localizer: background estimator checks of anchored objects (AR streams) that run at once; a stream "
        "whose check finds them busy tries again on its next frame (a flow check instead where one suits), "
        "so under load objects are checked less often",
        int,
    )
    flow_check_workers: int = _setting(
        "ONEPOSE_FLOW_CHECK_WORKERS",
        "2",
        "localizer: background flow checks of anchored objects (a few ms each) that run at once, apart from "
        "the estimator checks of ONEPOSE_VERIFY_WORKERS so that they do not wait behind those (each takes "
        "two streams' claims, one checking while the other's image is on its way: 32 x 30 streams got "
        "1.7-1.8 of the 2 checks a second they ask for, against 1.2 with one claim a worker, "
        "bench/results/loadtest_ar_claims); 0: they share those workers",
        int,
    )
    keyframe_workers: int = _setting(
        "ONEPOSE_KEYFRAME_WORKERS",
        "1",
        "localizer: background keyframe checks of tracking streams that run at once (the estimator in the "
        "tracked pose's box while the stream's frames go on by optical flow; the estimate is carried to the "
        "frame where it is ready); a stream whose check finds them busy tries on later frames, and makes "
        "it on its frame once overdue. 0: every check runs on its frame (the stream waits for it)",
        int,
    )
    locate_workers: int = _setting(
        "ONEPOSE_LOCATE_WORKERS",
        "0",
        "localizer: objects of live AR streams located at once in the background (an object neither "
        "anchored nor tracked by image: the estimator, and the detector's scan without a box), each taking "
        "two streams' claims; the frames are answered at once without a pose meanwhile, and the track found "
        "is followed by optical flow from the located frame. 0 (the default): located on the frame, the "
        "stream's frames skipped while it waits for the estimator. With 1, 32 x 30 AR streams started at "
        "once skipped 0.1-0.8 % of their frames instead of 10-11 % and kept p99 46-62 ms instead of 102-184, "
        "but got their first pose later (p50 2.2-3.9 s against 2.0-2.1, the last 5.2-7.2 s against "
        "4.8-6.0): the estimates ran slower next to the frames answered (bench/results/loadtest_ar_locate)",
        int,
    )
    search_workers: int = _setting(
        "ONEPOSE_SEARCH_WORKERS",
        "0",
        "localizer: background searches of tracking streams that lost their object (the estimator in the "
        "predicted box, then the detector) that run at once, in streams whose frames the flow follows; a "
        "search looks at the stream's newest frame once it holds an estimator slot, the stream's frames are "
        "answered lost meanwhile, and the track found is followed by optical flow to the "
        "frame where it is ready; a stream whose search finds them busy asks again on its next frame. 0 (the "
        "default: on the load test it kept fewer frames' poses, bench/results/loadtest_video_search): every "
        "search runs on its frame (the stream waits for it, and then goes on from its newest frame)",
        int,
    )
    default_matcher: str = _setting(
        "ONEPOSE_DEFAULT_MATCHER",
        "avg-nn",
        "localizer: the 2D-3D matcher of the calls and streams that name none (`LocalizeOptions.matcher`). "
        "`gats+avg-nn` is the most accurate per frame (LM-O 5cm5deg 0.325 against 0.295, tracked "
        "still-camera videos 0.955 against 0.927) at about twice an estimate's time "
        "(bench/results/matcher_union, bench/results/track_matchers); under load a replica answers fewer "
        "frames with it (8 x 15 video streams: 5.6 against 10.3-12.0 fps per stream, "
        "bench/results/loadtest_video_matchers); `avg-nn>gats+avg-nn` escalates to it only where Avg + NN's "
        "pose is weak: Avg + NN's load, no wrong tracked run on the tracker videos",
    )
    lost_scan_ms: float = _setting(
        "ONEPOSE_LOST_SCAN_MS",
        "60",
        "localizer: detector time a tracking stream that lost its object spends per frame on average, once "
        "a round of the detector's levels (one per frame) found nothing: each lost frame adds this to the "
        "stream's budget, and the next level scans once the budget pays for what one scan of a level cost on "
        "average (its last scans): the scans come evenly spaced "
        "(bench/results/detection/reacquisition_budget)",
        float,
    )
    verify_nice: int = _setting(
        "ONEPOSE_VERIFY_NICE",
        "10",
        "localizer: how much lower the scheduling priority of the background-check threads is (Linux, per "
        "thread), so that checks take the CPU that frames leave; 0: unchanged",
        int,
    )
    max_open_streams: int = _setting(
        "ONEPOSE_MAX_OPEN_STREAMS",
        "64",
        "streaming RPCs a server holds open at once (on the mapper each holds a thread); more are refused "
        "with RESOURCE_EXHAUSTED",
        int,
    )
    stream_idle_timeout_s: float = _setting(
        "ONEPOSE_STREAM_IDLE_TIMEOUT_S",
        "30",
        "seconds a client stream may send nothing before the server ends it with DEADLINE_EXCEEDED",
        float,
    )
    grace_s: float = _setting(
        "ONEPOSE_SHUTDOWN_GRACE_S", "20", "seconds in-flight RPCs get to finish after SIGTERM", float
    )
    mapping_pair_matcher: str = _setting(
        "ONEPOSE_MAPPING_PAIR_MATCHER",
        "",
        "mapping pair matcher override (`lighterglue`, `lightglue`, `nn`); empty: mutual NN for XFeat, "
        "the feature's own otherwise",
    )
    job_retries: int = _setting("ONEPOSE_JOB_RETRIES", "2", "retries of a failed mapping job", int)
    job_timeout_s: int = _setting(
        "ONEPOSE_JOB_TIMEOUT_S",
        "3600",
        "seconds a mapping attempt may run before it fails (the object keeps its published version and "
        "records why)",
        int,
    )
    reconcile_interval_s: float = _setting(
        "ONEPOSE_RECONCILE_INTERVAL_S",
        "60",
        "seconds between the mapper's checks that every queued or mapping object has a live job (else it is "
        "queued again or failed with a reason); 0: only at start-up",
        float,
    )
    sweep_interval_s: float = _setting(
        "ONEPOSE_SWEEP_INTERVAL_S",
        "600",
        "seconds between the mapper's sweeps of stored files that no record references (each lists every "
        "stored key, so a large fleet on S3 wants it rarer than reconciling); run within reconcile rounds",
        float,
    )
    upload_stale_s: float = _setting(
        "ONEPOSE_UPLOAD_STALE_S",
        "600",
        "seconds after which an upload that never finished (its mapper died mid-upload) is released",
        float,
    )
    log_level: str = _setting("ONEPOSE_LOG_LEVEL", "INFO", "log level (JSON logs)")
    # RQ worker timings (see jobs.WorkerTiming): how fast the job of a killed worker goes to another one
    worker_heartbeat_s: int = _setting(
        "ONEPOSE_WORKER_HEARTBEAT_S", "10", "seconds between a mapping worker's heartbeats", int
    )
    worker_heartbeat_grace_s: int = _setting(
        "ONEPOSE_WORKER_HEARTBEAT_GRACE_S",
        "20",
        "seconds past a missed heartbeat before the worker's job counts as abandoned",
        int,
    )
    worker_maintenance_s: int = _setting(
        "ONEPOSE_WORKER_MAINTENANCE_S", "30", "seconds between a worker's checks for abandoned jobs", int
    )
    worker_poll_s: int = _setting(
        "ONEPOSE_WORKER_POLL_S", "20", "seconds an idle worker waits on Redis per poll", int
    )

    def describe(self) -> dict:
        """The configuration for logs, tokens redacted."""
        return {
            f.name: (
                "<redacted>" if f.name == "auth_tokens" and getattr(self, f.name) else getattr(self, f.name)
            )
            for f in fields(self)
        }


@dataclass(frozen=True)
class ClientConfig:
    """Defaults of the `python -m services.client` options."""

    mapper: str = _setting("ONEPOSE_MAPPER", "127.0.0.1:50051", "client: mapper address (`--mapper`)")
    localizer: str = _setting(
        "ONEPOSE_LOCALIZER", "127.0.0.1:50052", "client: localizer address (`--localizer`)"
    )
    token: str = _setting("ONEPOSE_TOKEN", "", "client: bearer token (`--token`); empty: none")


def env_of(**values: Any) -> dict[str, str]:
    """The environment variables that set these ServiceConfig fields (by field name) to `values`, for a
    child process."""
    env = {f.name: f.metadata["env"] for f in fields(ServiceConfig)}
    return {
        env[name]: ",".join(value) if isinstance(value, tuple) else str(value)
        for name, value in values.items()
    }


def settings_table() -> str:
    """The Markdown table of every setting (README.md holds it verbatim)."""
    rows = ["| variable | default | meaning |", "|---|---|---|"]
    for cls in (ServiceConfig, ClientConfig):
        for f in fields(cls):
            default = f"`{f.metadata['default']}`" if f.metadata["default"] else "(empty)"
            rows.append(f"| `{f.metadata['env']}` | {default} | {f.metadata['meaning']} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.common.config")
    parser.add_argument(
        "--markdown", action="store_true", help="print the settings table instead of the current values"
    )
    if parser.parse_args(argv).markdown:
        print(settings_table(), end="")
    else:
        client = ClientConfig()
        client_values = {**vars(client), "token": "<redacted>" if client.token else ""}
        print(json.dumps({"services": ServiceConfig().describe(), "client": client_values}, indent=1))


if __name__ == "__main__":
    main()
