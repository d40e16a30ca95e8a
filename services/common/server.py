"""What both gRPC servers share: bearer-token auth, health + reflection, limits, metrics, logs, shutdown."""

from __future__ import annotations

import hmac
import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable
from concurrent import futures
from dataclasses import asdict

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import Counter, Gauge, Histogram, start_http_server

from onepose.core.timings import StageTimings

from .config import ServiceConfig

HEALTH_PREFIX = "/grpc.health.v1.Health/"

RPC_TOTAL = Counter("onepose_rpc_total", "Finished RPCs", ["service", "method", "code"])
STAGE_SECONDS = Histogram(
    "onepose_stage_seconds",
    "Per-stage latency",
    ["stage"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
)
ACTIVE_STREAMS = Gauge("onepose_active_streams", "Open StreamPoses streams")
FRAMES_SKIPPED = Counter("onepose_frames_skipped_total", "Frames dropped because a newer one arrived")
CACHE_EVENTS = Counter(
    "onepose_bundle_cache_total", "Bundle cache lookups and the loads (misses) they caused", ["event"]
)
CACHE_BYTES = Gauge("onepose_bundle_cache_bytes", "Bytes of bundles held by the cache")
QUEUE_DEPTH = Gauge("onepose_mapping_queue_depth", "Mapping jobs waiting")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def setup_logging(level: str) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger("onepose")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


class BearerAuth(grpc.ServerInterceptor):
    """Requires `authorization: Bearer <token>` on every RPC except the health service."""

    def __init__(self, tokens: Iterable[str]):
        self.tokens = [t.encode() for t in tokens]

    def authorized(self, metadata: Iterable[tuple[str, str]]) -> bool:
        value = dict(metadata or ()).get("authorization", "")
        if not value.startswith("Bearer "):
            return False
        given = value[len("Bearer ") :].strip().encode()
        return any(hmac.compare_digest(given, t) for t in self.tokens)

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if (
            not self.tokens
            or handler is None
            or details.method.startswith(HEALTH_PREFIX)
            or self.authorized(details.invocation_metadata)
        ):
            return handler
        return _denied(handler, f"missing or invalid bearer token for {details.method}")


def _denied(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    def abort(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    kinds = {
        "unary_unary": grpc.unary_unary_rpc_method_handler,
        "unary_stream": grpc.unary_stream_rpc_method_handler,
        "stream_unary": grpc.stream_unary_rpc_method_handler,
        "stream_stream": grpc.stream_stream_rpc_method_handler,
    }
    kind = next(k for k in kinds if getattr(handler, k) is not None)
    return kinds[kind](
        abort,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )


class GrpcServer:
    """A grpc.Server with auth, health (readiness from `ready()`), reflection and graceful shutdown."""

    def __init__(
        self, config: ServiceConfig, address: str, service_names: list[str], ready: Callable[[], bool]
    ):
        self.config = config
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="rpc"),
            interceptors=[BearerAuth(config.auth_tokens)],
            options=[
                ("grpc.max_receive_message_length", config.max_message_bytes),
                ("grpc.max_send_message_length", config.max_message_bytes),
                # long-lived streams pin to one server: make clients reconnect (and rebalance) now and then
                ("grpc.max_connection_age_ms", 30 * 60 * 1000),
                ("grpc.max_connection_age_grace_ms", int(config.grace_s * 1000)),
            ],
        )
        self.health = health.HealthServicer(
            experimental_non_blocking=True, experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=2)
        )
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        self.service_names = service_names
        reflection.enable_server_reflection(
            [*service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], self.server
        )
        self.port = self.server.add_insecure_port(address)
        self.ready = ready
        self._stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch_readiness, daemon=True, name="readiness")

    def start(self) -> GrpcServer:
        self.server.start()
        self._set_health()
        self._monitor.start()
        return self

    def _set_health(self) -> None:
        try:
            ok = self.ready()
        except Exception:  # noqa: BLE001 - any failure means not ready
            ok = False
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ["", *self.service_names]:
            self.health.set(name, status)

    def _watch_readiness(self, period_s: float = 2.0) -> None:
        while not self._stop.wait(period_s):
            self._set_health()

    def stop(self, grace_s: float | None = None) -> None:
        """Report NOT_SERVING, refuse new RPCs, let running ones (streams included)
        finish within the grace."""
        self._stop.set()
        self.health.enter_graceful_shutdown()
        self.server.stop(self.config.grace_s if grace_s is None else grace_s).wait()

    def wait_for_signal(self) -> None:
        done = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: done.set())
        while not done.wait(1.0):
            pass
        self.stop()


def serve(name: str, create: Callable[[ServiceConfig], tuple[GrpcServer, object]]):
    """Run a server built by `create` from the environment's config until SIGTERM/SIGINT;
    returns its service."""
    config = ServiceConfig()
    setup_logging(config.log_level)
    start_metrics(config.metrics_port)
    server, service = create(config)
    server.start()
    logging.getLogger(f"onepose.{name}").info(
        f"{name} serving", extra={"fields": {"port": server.port, **config.describe()}}
    )
    server.wait_for_signal()
    return service


def start_metrics(port: int) -> None:
    if port:
        start_http_server(port)


def observe_stages(timings: StageTimings) -> None:
    """Every stage of every frame, 0 for those that did not run (as the responses report them)."""
    for stage, ms in asdict(timings).items():
        STAGE_SECONDS.labels(stage).observe((ms or 0.0) / 1000)


def elapsed_ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000
