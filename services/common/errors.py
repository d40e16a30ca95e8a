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
from .messages import public_message
from .storage import KeyNotFound, PreconditionFailed, StoreError, StoreUnavailable

log = logging.getLogger("onepose.services")


class LimitExceeded(Exception):
    """A configured limit (frames per scan, scan bytes, concurrent streams, ...)."""


class NotReady(Exception):
    """The object exists but cannot serve yet (no published version)."""


class AlreadyExists(Exception):
    pass


class ConcurrentChange(Exception):
    """Another request changed the same object at the same time; this one was not applied (retry)."""


class CorruptRecord(Exception):
    """An object's stored record cannot be read back: the store holds damaged data for it."""


class StreamIdle(Exception):
    """A client stream sent nothing for the configured idle timeout."""

    def __init__(self, idle_timeout_s: float):
        super().__init__(
            f"no message from the client within the idle timeout of {idle_timeout_s:g} s: "
            "the stream is closed; open a new one to go on"
        )


class StreamEnded(Exception):
    """The call ended (client cancel, expired deadline) while its handler was still reading requests."""


STATUS_OF: list[tuple[type[BaseException], grpc.StatusCode]] = [
    (KeyNotFound, grpc.StatusCode.NOT_FOUND),
    (JobNotFound, grpc.StatusCode.NOT_FOUND),
    (StoreUnavailable, grpc.StatusCode.UNAVAILABLE),
    (ConcurrentChange, grpc.StatusCode.ABORTED),
    (PreconditionFailed, grpc.StatusCode.ABORTED),
    (StoreError, grpc.StatusCode.UNAVAILABLE),  # any other failing write or read of the store (nothing lost)
    (CorruptRecord, grpc.StatusCode.DATA_LOSS),
    (LimitExceeded, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (NotReady, grpc.StatusCode.FAILED_PRECONDITION),
    (AlreadyExists, grpc.StatusCode.ALREADY_EXISTS),
    (StreamIdle, grpc.StatusCode.DEADLINE_EXCEEDED),
    (StreamEnded, grpc.StatusCode.CANCELLED),
    (BundleError, grpc.StatusCode.DATA_LOSS),
    (DataError, grpc.StatusCode.INVALID_ARGUMENT),
    (ValueError, grpc.StatusCode.INVALID_ARGUMENT),
]


def status_of(error: BaseException) -> grpc.StatusCode | None:
    return next((code for kind, code in STATUS_OF if isinstance(error, kind)), None)


def error_message(error: BaseException) -> str:
    """The message of `error` as a client may see it (messages.public_message: short, no path, no key)."""
    # str() of a KeyError is the repr of its argument
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return public_message(text)


def grpc_errors(method: Callable) -> Callable:
    """Abort with the mapped status and the error's message; unexpected errors become INTERNAL
    (and are logged). Wraps sync and async handlers, streaming or not."""

    def status(error: Exception) -> tuple[grpc.StatusCode, str]:
        code = status_of(error)
        if code is None:
            log.exception("internal error in %s", method.__name__)
            return grpc.StatusCode.INTERNAL, f"internal error: {type(error).__name__}"
        message = error_message(error)
        log.info("rpc %s rejected: %s %s", method.__name__, code.name, message)
        return code, message

    def passes(error: Exception, context) -> bool:
        """Already a status: gRPC's own error, or an abort of the handler's."""
        return isinstance(error, grpc.RpcError) or context.code() is not None

    if inspect.isasyncgenfunction(method):

        @functools.wraps(method)
        async def async_stream_wrapper(self, request, context):
            try:
                async for response in method(self, request, context):
                    yield response
            except Exception as e:  # noqa: BLE001 - mapped to a status above
                if passes(e, context):
                    raise
                await context.abort(*status(e))

        return async_stream_wrapper

    if inspect.iscoroutinefunction(method):

        @functools.wraps(method)
        async def async_wrapper(self, request, context):
            try:
                return await method(self, request, context)
            except Exception as e:  # noqa: BLE001
                if passes(e, context):
                    raise
                await context.abort(*status(e))

        return async_wrapper

    if inspect.isgeneratorfunction(method):

        @functools.wraps(method)
        def stream_wrapper(self, request, context):
            try:
                yield from method(self, request, context)
            except Exception as e:  # noqa: BLE001 - mapped to a status above
                if passes(e, context):
                    raise
                context.abort(*status(e))

        return stream_wrapper

    @functools.wraps(method)
    def wrapper(self, request, context):
        try:
            return method(self, request, context)
        except Exception as e:  # noqa: BLE001
            if passes(e, context):
                raise
            context.abort(*status(e))

    return wrapper
