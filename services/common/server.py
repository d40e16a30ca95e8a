"""What both gRPC servers share: bearer-token auth, health + reflection, limits, metrics, logs, shutdown.

The mapper runs grpc's thread-per-RPC server (`GrpcServer`). The localizer runs its asyncio server
(`AsyncGrpcServer`): dozens of phone streams at 30 fps each hand the server a message several hundred times a
second, and with a thread per stream reading ahead (its frames handed to the stream's handler thread) the
localizer stalled at that rate on 2 cores: AR-session load at 32 x 30 held 13-15 fps per stream at a p99 of
1.7-2.5 s, against 23-26 fps and 0.14-0.25 s on the asyncio server (`bench/loadtest.py --frames ar`, run
alternately). `bench/transport.py` measures the transport alone. The interceptors wrap sync and async
handlers alike.
"""

from __future__ import annotations

import asyncio
import hmac
import inspect
import json
import logging
import signal
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from concurrent import futures
from contextlib import asynccontextmanager, contextmanager
from dataclasses import fields
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import Counter, Gauge, Histogram, start_http_server

from onepose.core.timings import StageTimings

from .config import ServiceConfig
from .cpus import configure_cpus
from .errors import StreamEnded, StreamIdle

HEALTH_PREFIX = "/grpc.health.v1.Health/"
LIVENESS = ""  # health service name: the process serves RPCs (SERVING from start until shutdown)
READINESS = "readiness"  # ... and can serve new objects: the store is reachable (so are the service names)
IDLE_READER_THREAD = "stream-idle-reader"

RPC_TOTAL = Counter("onepose_rpc_total", "Finished RPCs", ["service", "method", "code"])
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10)
STAGE_SECONDS = Histogram("onepose_stage_seconds", "Per-stage latency", ["stage"], buckets=LATENCY_BUCKETS)
# a stream's checks on the replica's check workers (keyframe estimates, searches for a lost object, anchored
# objects' checks) answer no frame of their own, so their time is on no frame's stages
BACKGROUND_SECONDS = Histogram(
    "onepose_background_seconds",
    "Background checks of streams on the check workers, start to end (a search's wait for an estimator slot "
    "included), by kind of check",
    ["kind"],
    buckets=LATENCY_BUCKETS,
)
BACKGROUND_STAGE_SECONDS = Histogram(
    "onepose_background_stage_seconds",
    "Per-stage latency of the background checks that report stages (their estimates)",
    ["kind", "stage"],
    buckets=LATENCY_BUCKETS,
)
# gauges of a multi-process localizer (services.common.processes) are summed over its live processes
ACTIVE_STREAMS = Gauge("onepose_active_streams", "Open StreamPoses streams", multiprocess_mode="livesum")
FRAMES_SKIPPED = Counter("onepose_frames_skipped_total", "Frames dropped because a newer one arrived")
CACHE_EVENTS = Counter(
    "onepose_bundle_cache_total", "Bundle cache lookups and the loads (misses) they caused", ["event"]
)
CACHE_BYTES = Gauge(
    "onepose_bundle_cache_bytes", "Bytes of bundles held by the cache", multiprocess_mode="livesum"
)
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
        return self.wrap(continuation(details), details)

    def wrap(self, handler: grpc.RpcMethodHandler | None, details) -> grpc.RpcMethodHandler | None:
        if (
            not self.tokens
            or handler is None
            or details.method.startswith(HEALTH_PREFIX)
            or self.authorized(details.invocation_metadata)
        ):
            return handler
        return _denied(handler, f"missing or invalid bearer token for {details.method}")


_HANDLER_KINDS = {
    "unary_unary": grpc.unary_unary_rpc_method_handler,
    "unary_stream": grpc.unary_stream_rpc_method_handler,
    "stream_unary": grpc.stream_unary_rpc_method_handler,
    "stream_stream": grpc.stream_stream_rpc_method_handler,
}


def _behavior(handler: grpc.RpcMethodHandler) -> Callable:
    return next(getattr(handler, k) for k in _HANDLER_KINDS if getattr(handler, k) is not None)


def _with_behavior(handler: grpc.RpcMethodHandler, behavior: Callable) -> grpc.RpcMethodHandler:
    """`handler` of the same kind and (de)serializers, running `behavior` instead."""
    kind = next(k for k in _HANDLER_KINDS if getattr(handler, k) is not None)
    return _HANDLER_KINDS[kind](
        behavior,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )


def _is_async(behavior: Callable) -> bool:
    return inspect.iscoroutinefunction(behavior) or inspect.isasyncgenfunction(behavior)


def _denied(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    if _is_async(_behavior(handler)):

        async def abort_async(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        return _with_behavior(handler, abort_async)

    def abort(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    return _with_behavior(handler, abort)


class AioInterceptor(grpc.aio.ServerInterceptor):
    """One of this module's interceptors on an asyncio server: the same `wrap`, which handles the sync
    handlers (run on the server's thread pool) and the async ones alike."""

    def __init__(self, interceptor: BearerAuth | RpcMetrics | StreamGuard):
        self.interceptor = interceptor

    async def intercept_service(self, continuation, details):
        return self.interceptor.wrap(await continuation(details), details)


async def idle_limited(requests: AsyncIterator, idle_timeout_s: float) -> AsyncIterator:
    """The requests of an async handler's client stream; StreamIdle when none arrives within the timeout."""
    iterator = aiter(requests)
    while True:
        try:
            request = await asyncio.wait_for(anext(iterator), idle_timeout_s)
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise StreamIdle(idle_timeout_s) from None
        yield request


class IdleLimitedRequests:
    """The requests of a client stream, read ahead (one at a time) by a helper thread so that waiting for the
    next one can time out: the sync gRPC request iterator waits without a deadline, and a client that opens a
    stream and then sends nothing would hold its server thread for ever. `__next__` raises StreamIdle when
    nothing arrives within `idle_timeout_s`; the end of the stream and errors (a cancelling client's
    grpc.RpcError) pass through unchanged."""

    def __init__(self, requests: Iterator, idle_timeout_s: float, context: grpc.ServicerContext):
        self._requests = requests
        self._idle_timeout_s = idle_timeout_s
        self._cond = threading.Condition()
        self._next: tuple[str, Any] | None = None  # ("request", message), ("end", None) or ("error", exc)
        self._closed = False
        if not context.add_callback(self._close):  # the RPC already ended
            self._close()
        threading.Thread(target=self._read, daemon=True, name=IDLE_READER_THREAD).start()

    def _read(self) -> None:
        try:
            for request in self._requests:
                if not self._hand_over(("request", request)):
                    return
            self._hand_over(("end", None))
        except Exception as e:  # noqa: BLE001 - raised to the handler by __next__
            self._hand_over(("error", e))

    def _hand_over(self, item: tuple[str, Any]) -> bool:
        """Waits until the handler took the previous request; False when the RPC ended with one untaken."""
        with self._cond:
            self._cond.wait_for(lambda: self._next is None or self._closed)
            if self._next is not None:
                return False
            self._next = item
            self._cond.notify_all()
            return True

    def _close(self) -> None:
        """The RPC ended: a reader waiting for the handler to take a request stops, and a handler waiting for
        the next request gets StreamEnded once it has taken what was already read."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __iter__(self) -> IdleLimitedRequests:
        return self

    def __next__(self) -> Any:
        with self._cond:
            if not self._cond.wait_for(lambda: self._next is not None or self._closed, self._idle_timeout_s):
                raise StreamIdle(self._idle_timeout_s)
            if self._next is None:  # the call ended and the reader, which stops then, holds nothing more
                raise StreamEnded("the call ended (cancelled or past its deadline) before the stream did")
            kind, value = self._next
            if kind == "request":
                self._next = None
                self._cond.notify_all()
                return value
        if kind == "end":
            raise StopIteration
        raise value


def _final_code(context: grpc.ServicerContext, failed: bool) -> grpc.StatusCode:
    """The status an RPC ended with: the one the handler set or aborted with; CANCELLED when the client went
    away first; UNKNOWN when the handler raised without one (that is what gRPC answers)."""
    code = context.code()
    if code is not None:
        return code
    cancelled = context.cancelled() if hasattr(context, "cancelled") else not context.is_active()
    if cancelled:
        return grpc.StatusCode.CANCELLED
    return grpc.StatusCode.UNKNOWN if failed else grpc.StatusCode.OK


class RpcMetrics(grpc.ServerInterceptor):
    """Counts every finished RPC by service, method and status code (`onepose_rpc_total`), the refused ones
    (auth, stream limit) included: it runs outside the other interceptors."""

    def intercept_service(self, continuation, details):
        return self.wrap(continuation(details), details)

    def wrap(self, handler: grpc.RpcMethodHandler | None, details) -> grpc.RpcMethodHandler | None:
        if handler is None:
            return None
        service, _, method = details.method.lstrip("/").partition("/")
        behavior = _behavior(handler)

        def count(context: grpc.ServicerContext, failed: bool) -> None:
            RPC_TOTAL.labels(service, method, _final_code(context, failed).name).inc()

        if inspect.isasyncgenfunction(behavior):

            async def counted(request, context):
                failed = True
                try:
                    async for response in behavior(request, context):
                        yield response
                    failed = False
                finally:
                    count(context, failed)

        elif inspect.iscoroutinefunction(behavior):

            async def counted(request, context):
                failed = True
                try:
                    response = await behavior(request, context)
                    failed = False
                    return response
                finally:
                    count(context, failed)

        elif handler.response_streaming:

            def counted(request, context):
                failed = True
                try:
                    yield from behavior(request, context)
                    failed = False
                finally:
                    count(context, failed)

        else:

            def counted(request, context):
                failed = True
                try:
                    response = behavior(request, context)
                    failed = False
                    return response
                finally:
                    count(context, failed)

        return _with_behavior(handler, counted)


class StreamGuard(grpc.ServerInterceptor):
    """Keeps streaming RPCs from taking the threads that unary RPCs and health need.

    At most `limit` streaming RPCs (any method but health's, whose Watch holds no thread) run at once; the
    server's thread pool has `limit` threads more than its unary workers, so beyond the limit a new stream
    is refused with RESOURCE_EXHAUSTED instead of queueing everything behind it. A client stream that sends
    nothing for `idle_timeout_s` ends with DEADLINE_EXCEEDED and frees its slot: its requests are read
    through IdleLimitedRequests, except for the `self_limited` methods, which read ahead on a thread of their
    own anyway and apply the same timeout there (one thread handing each message on instead of two).
    """

    def __init__(self, limit: int, idle_timeout_s: float, self_limited: Iterable[str] = ()):
        self.limit = limit
        self.idle_timeout_s = idle_timeout_s
        self.self_limited = frozenset(self_limited)
        self._open = 0
        self._lock = threading.Lock()

    @property
    def open_streams(self) -> int:
        return self._open

    def intercept_service(self, continuation, details):
        return self.wrap(continuation(details), details)

    def wrap(self, handler: grpc.RpcMethodHandler | None, details) -> grpc.RpcMethodHandler | None:
        if (
            handler is None
            or details.method.startswith(HEALTH_PREFIX)
            or not (handler.request_streaming or handler.response_streaming)
        ):
            return handler
        behavior = _behavior(handler)
        idle_limited_here = handler.request_streaming and details.method not in self.self_limited

        def requests_of(request, context):
            if idle_limited_here:
                return IdleLimitedRequests(request, self.idle_timeout_s, context)
            return request

        if inspect.isasyncgenfunction(behavior):

            async def guarded(request, context):
                async with self._async_slot(context):
                    requests = idle_limited(request, self.idle_timeout_s) if idle_limited_here else request
                    async for response in behavior(requests, context):
                        yield response

        elif inspect.iscoroutinefunction(behavior):

            async def guarded(request, context):
                async with self._async_slot(context):
                    requests = idle_limited(request, self.idle_timeout_s) if idle_limited_here else request
                    return await behavior(requests, context)

        elif handler.response_streaming:

            def guarded(request, context):
                with self._slot(context):
                    yield from behavior(requests_of(request, context), context)

        else:

            def guarded(request, context):
                with self._slot(context):
                    return behavior(requests_of(request, context), context)

        return _with_behavior(handler, guarded)

    def _admit(self) -> bool:
        with self._lock:
            admitted = self._open < self.limit
            if admitted:
                self._open += 1
        return admitted

    def _release(self) -> None:
        with self._lock:
            self._open -= 1

    def _refusal(self) -> str:
        return f"the server is at its limit of {self.limit} open streams; retry later"

    @contextmanager
    def _slot(self, context: grpc.ServicerContext):
        if not self._admit():
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, self._refusal())
        try:
            yield
        except StreamIdle as e:  # handlers without services.common.errors.grpc_errors (reflection)
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(e))
        finally:
            self._release()

    @asynccontextmanager
    async def _async_slot(self, context: grpc.aio.ServicerContext):
        if not self._admit():
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, self._refusal())
        try:
            yield
        except StreamIdle as e:
            await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(e))
        finally:
            self._release()


def server_options(config: ServiceConfig) -> list[tuple[str, Any]]:
    return [
        ("grpc.max_receive_message_length", config.max_message_bytes),
        ("grpc.max_send_message_length", config.max_message_bytes),
        # (gRPC's default on Linux) the processes of one localizer replica share its port
        ("grpc.so_reuseport", 1),
        # long-lived streams pin to one server: make clients reconnect (and rebalance) now and then
        ("grpc.max_connection_age_ms", 30 * 60 * 1000),
        ("grpc.max_connection_age_grace_ms", int(config.grace_s * 1000)),
        # ping every connection each minute: streams of a client that vanished without closing its
        # connection end (and free their slots) within 20 s of a missed ping
        ("grpc.keepalive_time_ms", 60 * 1000),
        ("grpc.keepalive_timeout_ms", 20 * 1000),
        # accept client keepalive pings down to every 10 s instead of closing the connection
        ("grpc.http2.min_ping_interval_without_data_ms", 10 * 1000),
    ]


class GrpcServer:
    """A grpc.Server with auth, stream limits, health (liveness; readiness from `ready()`), reflection and
    graceful shutdown."""

    def __init__(
        self,
        config: ServiceConfig,
        address: str,
        service_names: list[str],
        ready: Callable[[], bool],
        idle_limited_by_handler: Iterable[str] = (),
    ):
        """idle_limited_by_handler: full names of streaming methods that end idle client streams themselves
        (StreamGuard)."""
        self.config = config
        self.streams = StreamGuard(
            config.max_open_streams, config.stream_idle_timeout_s, idle_limited_by_handler
        )
        self.service_names = service_names
        self.ready = ready
        self._stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch_readiness, daemon=True, name="readiness")
        self.server = self._build_server(address)

    def _build_server(self, address: str):
        server = grpc.server(
            # every admitted stream holds a thread: the `workers` stay free for unary RPCs and health
            futures.ThreadPoolExecutor(
                max_workers=self.config.workers + self.config.max_open_streams, thread_name_prefix="rpc"
            ),
            # auth before the stream guard: a stream refused for its token takes no stream slot
            interceptors=[RpcMetrics(), BearerAuth(self.config.auth_tokens), self.streams],
            options=server_options(self.config),
        )
        self.health = health.HealthServicer(
            experimental_non_blocking=True, experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=2)
        )
        self._add_health_and_reflection(server)
        self.port = server.add_insecure_port(address)
        return server

    def _add_health_and_reflection(self, server) -> None:
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        reflection.enable_server_reflection(
            [*self.service_names, health.SERVICE_NAME, reflection.SERVICE_NAME], server
        )

    @property
    def open_streams(self) -> int:
        return self.streams.open_streams

    def start(self) -> GrpcServer:
        self.server.start()
        self._set_health(LIVENESS, health_pb2.HealthCheckResponse.SERVING)
        self._set_readiness()
        self._monitor.start()
        return self

    def _set_health(self, name: str, status) -> None:
        self.health.set(name, status)

    def _set_readiness(self) -> None:
        """Readiness follows `ready()` (the store); liveness does not: cached objects still localize."""
        try:
            ok = self.ready()
        except Exception:  # noqa: BLE001 - any failure means not ready
            ok = False
        status = health_pb2.HealthCheckResponse.SERVING if ok else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in [READINESS, *self.service_names]:
            self._set_health(name, status)

    def _watch_readiness(self, period_s: float = 2.0) -> None:
        while not self._stop.wait(period_s):
            self._set_readiness()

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


class AsyncGrpcServer(GrpcServer):
    """The same server on grpc's asyncio server, whose event loop runs on a thread of its own; its handlers
    are async (the service moves their work off the loop). A stream costs no thread while it waits for
    messages."""

    def _build_server(self, address: str):
        self.loop = asyncio.new_event_loop()
        self._loop_thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="grpc-aio")
        self._loop_thread.start()
        return self._on_loop(self._build_on_loop(address))

    async def _build_on_loop(self, address: str):
        server = grpc.aio.server(
            interceptors=[
                AioInterceptor(i) for i in (RpcMetrics(), BearerAuth(self.config.auth_tokens), self.streams)
            ],
            options=server_options(self.config),
        )
        self.health = health.aio.HealthServicer()
        self._add_health_and_reflection(server)
        self.port = server.add_insecure_port(address)
        return server

    def _on_loop(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result()

    def start(self) -> AsyncGrpcServer:
        self._on_loop(self.server.start())
        self._set_health(LIVENESS, health_pb2.HealthCheckResponse.SERVING)
        self._set_readiness()
        self._monitor.start()
        return self

    def _set_health(self, name: str, status) -> None:
        self._on_loop(self.health.set(name, status))

    def stop(self, grace_s: float | None = None) -> None:
        self._stop.set()
        self._on_loop(self.health.enter_graceful_shutdown())
        self._on_loop(self.server.stop(self.config.grace_s if grace_s is None else grace_s))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._loop_thread.join(timeout=5)


def serve(name: str, create: Callable[[ServiceConfig], tuple[GrpcServer, object]]):
    """Run a server built by `create` from the environment's config until SIGTERM/SIGINT;
    returns its service."""
    config = ServiceConfig()
    setup_logging(config.log_level)
    configure_cpus(config, name)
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


_STAGE_HISTOGRAMS = {f.name: STAGE_SECONDS.labels(f.name) for f in fields(StageTimings)}  # labels() is slow


def observe_stages(timings: StageTimings) -> None:
    """Every stage of every frame, 0 for those that did not run (as the responses report them)."""
    for stage, histogram in _STAGE_HISTOGRAMS.items():
        histogram.observe((getattr(timings, stage) or 0.0) / 1000)


def observe_background(kind: str, seconds: float, timings: StageTimings | None) -> None:
    """One background check: its time, and the stages that ran in it when it reports them."""
    BACKGROUND_SECONDS.labels(kind).observe(seconds)
    for stage in fields(StageTimings) if timings is not None else ():
        ms = getattr(timings, stage.name)
        if ms is not None:
            BACKGROUND_STAGE_SECONDS.labels(kind, stage.name).observe(ms / 1000)


def elapsed_ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000
