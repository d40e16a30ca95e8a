"""In-memory caches for the stateless localizer: loaded bundles by size (LRU)
and published versions by age (TTL).

Both are thread-safe (the gRPC server is a thread pool) and single-flight: concurrent misses on one key
share a single load, so a burst of requests for a cold object reads it from storage once.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, TypeVar

from services.common.storage import KeyNotFound, StoreUnavailable

T = TypeVar("T")


@dataclass(frozen=True)
class CacheStats:
    hits: int  # get() served from memory
    misses: int  # get() that found no entry (including callers that waited for another's load)
    loads: int  # calls to `load` (misses minus the ones that joined an in-flight load)
    evictions: int  # entries dropped to stay within max_bytes
    bytes: int  # total size of the entries kept
    entries: int


class LRUCache(Generic[T]):
    """Up to `max_bytes` of values (sizes from `size_of`), least recently used evicted first."""

    def __init__(self, max_bytes: int, load: Callable[[Hashable], T], size_of: Callable[[T], int]):
        if max_bytes < 0:
            raise ValueError("max_bytes must be >= 0")
        self.max_bytes = max_bytes
        self._load = load
        self._size_of = size_of
        self._lock = threading.Lock()
        self._entries: OrderedDict[Hashable, tuple[T, int]] = OrderedDict()  # oldest first
        self._inflight: dict[Hashable, Future[T]] = {}
        self._bytes = 0
        self._hits = self._misses = self._loads = self._evictions = 0

    def get(self, key: Hashable) -> T:
        """The cached value, else load it (once, however many threads ask) and keep it if it fits."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                self._hits += 1
                return entry[0]
            self._misses += 1
            flight = self._inflight.get(key)
            leader = flight is None
            if leader:
                flight = self._inflight[key] = Future()
                self._loads += 1
        if not leader:
            return flight.result()  # the leader's value, or its exception re-raised here
        try:
            value = self._load(key)
            size = int(self._size_of(value))
        except BaseException as e:  # waiters must never hang, whatever the leader hit
            with self._lock:
                self._finish_flight(key, flight)
            flight.set_exception(e)
            raise
        with self._lock:
            # invalidate() during the load drops the flight: the value is returned but not kept
            if self._finish_flight(key, flight) and size <= self.max_bytes:
                self._entries[key] = (value, size)
                self._bytes += size
                while self._bytes > self.max_bytes:
                    _, (_, old_size) = self._entries.popitem(last=False)
                    self._bytes -= old_size
                    self._evictions += 1
        flight.set_result(value)
        return value

    def _finish_flight(self, key: Hashable, flight: Future[T]) -> bool:
        """Drop `flight` if it is still the current one for `key` (lock held); whether it was."""
        if self._inflight.get(key) is flight:
            del self._inflight[key]
            return True
        return False

    def __contains__(self, key: Hashable) -> bool:
        """Whether `get(key)` would answer without loading (counts no hit)."""
        with self._lock:
            return key in self._entries

    def invalidate(self, key: Hashable) -> None:
        """Forget `key`; a load in flight still answers its callers but is not kept."""
        with self._lock:
            entry = self._entries.pop(key, None)
            if entry is not None:
                self._bytes -= entry[1]
            self._inflight.pop(key, None)

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(
                hits=self._hits,
                misses=self._misses,
                loads=self._loads,
                evictions=self._evictions,
                bytes=self._bytes,
                entries=len(self._entries),
            )


@dataclass
class _Known:
    version: int
    checked_at: float


class VersionResolver:
    """Current published version per object id, looked up through `fetch(object_id) -> int` (reads a small
    manifest from storage) at most once per `ttl_s` per id, single-flight.

    When fetch raises StoreUnavailable and a version was known, the last known one is returned (the
    localizer keeps serving cached objects while storage is down) and the next attempt waits another
    `ttl_s`, so an outage costs one slow fetch per id per ttl, not one per request. When none was known,
    the error is re-raised. KeyNotFound propagates (unknown or deleted object) and forgets the id.
    While a refresh is in flight, other callers get the known version instead of waiting for it.
    """

    def __init__(
        self, fetch: Callable[[str], int], ttl_s: float = 2.0, clock: Callable[[], float] = time.monotonic
    ):
        self._fetch = fetch
        self.ttl_s = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._known: dict[str, _Known] = {}
        self._inflight: dict[str, Future[int]] = {}

    def fresh(self, object_id: str) -> int | None:
        """The known version when `current` would answer it without a fetch, else None."""
        with self._lock:
            known = self._known.get(object_id)
            if known is not None and self._clock() - known.checked_at < self.ttl_s:
                return known.version
            return None

    def current(self, object_id: str) -> int:
        with self._lock:
            known = self._known.get(object_id)
            if known is not None and self._clock() - known.checked_at < self.ttl_s:
                return known.version
            flight = self._inflight.get(object_id)
            leader = flight is None
            if leader:
                flight = self._inflight[object_id] = Future()
        if not leader:
            return known.version if known is not None else flight.result()
        try:
            version = int(self._fetch(object_id))
        except StoreUnavailable as e:
            if known is None:
                self._fail(object_id, flight, e)
                raise
            version = known.version
        except KeyNotFound as e:
            self._fail(object_id, flight, e, forget=True)
            raise
        except BaseException as e:
            self._fail(object_id, flight, e)
            raise
        with self._lock:
            if self._inflight.get(object_id) is flight:  # not forgotten meanwhile
                del self._inflight[object_id]
                self._known[object_id] = _Known(version, self._clock())
        flight.set_result(version)
        return version

    def _fail(self, object_id: str, flight: Future[int], error: BaseException, forget: bool = False) -> None:
        with self._lock:
            if self._inflight.get(object_id) is flight:
                del self._inflight[object_id]
            if forget:
                self._known.pop(object_id, None)
        flight.set_exception(error)

    def forget(self, object_id: str) -> None:
        """Drop what is known about `object_id`; the next current() fetches."""
        with self._lock:
            self._known.pop(object_id, None)
            self._inflight.pop(object_id, None)
