"""Service errors and their gRPC status codes; one place maps exceptions to statuses for every RPC."""

from __future__ import annotations

import functools
import inspect
import logging
from collections.abc import Callable

import grpc

from onepose.core.bundle import BundleError
from onepose.core.sequence import DataError

from .jobs import JobNotFound
from .storage import KeyNotFound, StoreUnavailable

log = logging.getLogger("onepose.services")


class LimitExceeded(Exception):
    """A configured limit (frames per scan, scan bytes, concurrent streams, ...)."""


class NotReady(Exception):
    """The object exists but cannot serve yet (no published version)."""


class AlreadyExists(Exception):
    pass


STATUS_OF: list[tuple[type[BaseException], grpc.StatusCode]] = [
    (KeyNotFound, grpc.StatusCode.NOT_FOUND),
    (JobNotFound, grpc.StatusCode.NOT_FOUND),
    (StoreUnavailable, grpc.StatusCode.UNAVAILABLE),
    (LimitExceeded, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (NotReady, grpc.StatusCode.FAILED_PRECONDITION),
    (AlreadyExists, grpc.StatusCode.ALREADY_EXISTS),
    (BundleError, grpc.StatusCode.DATA_LOSS),
    (DataError, grpc.StatusCode.INVALID_ARGUMENT),
    (ValueError, grpc.StatusCode.INVALID_ARGUMENT),
]


def status_of(error: BaseException) -> grpc.StatusCode | None:
    return next((code for kind, code in STATUS_OF if isinstance(error, kind)), None)


def grpc_errors(method: Callable) -> Callable:
    """Abort with the mapped status and the error's message; unexpected errors become INTERNAL
    (and are logged)."""

    def handle(error: Exception, context: grpc.ServicerContext):
        code = status_of(error)
        if code is None:
            log.exception("internal error in %s", method.__name__)
            context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(error).__name__}")
        log.info("rpc %s rejected: %s %s", method.__name__, code.name, error)
        context.abort(code, str(error))

    if inspect.isgeneratorfunction(method):

        @functools.wraps(method)
        def stream_wrapper(self, request, context):
            try:
                yield from method(self, request, context)
            except Exception as e:  # noqa: BLE001 - mapped to a status above
                if isinstance(e, grpc.RpcError) or context.code() is not None:
                    raise
                handle(e, context)

        return stream_wrapper

    @functools.wraps(method)
    def wrapper(self, request, context):
        try:
            return method(self, request, context)
        except Exception as e:  # noqa: BLE001
            if isinstance(e, grpc.RpcError) or context.code() is not None:
                raise
            handle(e, context)

    return wrapper
