import threading

import pytest

from services.common.cache import CacheStats, LRUCache, VersionResolver
from services.common.storage import KeyNotFound, StoreUnavailable
from tests.helpers.wait import wait_until


def sized_cache(max_bytes: int, sizes: dict) -> tuple[LRUCache, list]:
    """A cache whose value for key k is a string of sizes[k] bytes; also returns the list of loaded keys."""
    loaded = []

    def load(key):
        loaded.append(key)
        return "x" * sizes[key]

    return LRUCache(max_bytes, load, len), loaded


def test_hits_and_misses():
    cache, loaded = sized_cache(100, {"a": 10, "b": 10})
    assert cache.get("a") == "x" * 10
    assert cache.get("a") == "x" * 10
    cache.get("b")
    assert loaded == ["a", "b"]
    assert cache.stats() == CacheStats(hits=1, misses=2, loads=2, evictions=0, bytes=20, entries=2)


def test_lru_eviction_by_bytes():
    cache, loaded = sized_cache(100, {"a": 40, "b": 40, "c": 40, "big": 101, "d": 61})
    cache.get("a")
    cache.get("b")
    cache.get("a")  # b is now the least recently used
    cache.get("c")  # 120 > 100: evicts b
    assert cache.stats().evictions == 1 and cache.stats().bytes == 80
    cache.get("a")
    assert loaded == ["a", "b", "c"]
    cache.get("b")  # reload, evicts c (a was used after c)
    assert loaded[-1] == "b"
    cache.get("a")
    assert loaded == ["a", "b", "c", "b"]
    # larger than the whole cache: returned, not kept, and nothing else is evicted for it
    assert len(cache.get("big")) == 101
    assert cache.stats().entries == 2 and cache.stats().bytes == 80
    cache.get("big")
    assert loaded.count("big") == 2
    cache.get("d")  # 61 + 80 > 100: evicts b, then a (oldest first) until it fits
    st = cache.stats()
    assert (st.entries, st.bytes, st.evictions) == (1, 61, 4)


def test_invalidate():
    cache, loaded = sized_cache(100, {"a": 10})
    cache.get("a")
    cache.invalidate("a")
    cache.invalidate("never-loaded")
    assert cache.stats().bytes == 0
    cache.get("a")
    assert loaded == ["a", "a"]


def test_single_flight_one_load_for_concurrent_misses():
    release = threading.Event()
    calls = []

    def load(key):
        calls.append(key)
        release.wait(5)
        return f"value-{key}"

    cache = LRUCache(1000, load, len)
    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get("k"))) for _ in range(10)]
    for t in threads:
        t.start()
    # all ten have asked (and missed: nothing is stored while the load is blocked) before it may finish
    wait_until(lambda: cache.stats().misses == 10, 10, "ten misses")
    release.set()
    for t in threads:
        t.join(5)
    assert calls == ["k"]
    assert results == ["value-k"] * 10
    st = cache.stats()
    assert (st.loads, st.misses, st.hits) == (1, 10, 0)


def test_different_keys_load_in_parallel():
    barrier = threading.Barrier(2, timeout=5)  # breaks (BrokenBarrierError) unless both loads overlap

    def load(key):
        barrier.wait()
        return key

    cache = LRUCache(1000, load, len)
    results = {}
    threads = [threading.Thread(target=lambda k=k: results.update({k: cache.get(k)})) for k in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert results == {"a": "a", "b": "b"}


def test_failing_load_propagates_to_all_waiters_and_is_not_cached():
    release = threading.Event()
    attempts = []

    def load(key):
        attempts.append(key)
        if len(attempts) == 1:
            release.wait(5)
            raise OSError("disk on fire")
        return "ok"

    cache = LRUCache(1000, load, len)
    errors = []

    def ask():
        try:
            cache.get("k")
        except OSError as e:
            errors.append(str(e))

    threads = [threading.Thread(target=ask) for _ in range(5)]
    for t in threads:
        t.start()
    wait_until(lambda: cache.stats().misses == 5, 10, "five callers on the blocked load")
    release.set()
    for t in threads:
        t.join(5)
    assert errors == ["disk on fire"] * 5
    assert cache.get("k") == "ok"  # the failure was not cached
    assert attempts == ["k", "k"]
    assert cache.stats().entries == 1


def test_invalidate_during_load_does_not_keep_the_stale_value():
    started, release = threading.Event(), threading.Event()

    def load(key):
        started.set()
        release.wait(5)
        return "old"

    cache = LRUCache(1000, load, len)
    t = threading.Thread(target=cache.get, args=("k",))
    t.start()
    started.wait(5)
    cache.invalidate("k")
    release.set()
    t.join(5)
    assert cache.stats().entries == 0


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_version_resolver_ttl():
    clock, versions, fetched = FakeClock(), {"cup": 1}, []

    def fetch(object_id):
        fetched.append(object_id)
        return versions[object_id]

    resolver = VersionResolver(fetch, ttl_s=2.0, clock=clock)
    assert resolver.current("cup") == 1
    versions["cup"] = 2
    clock.now += 1.9
    assert resolver.current("cup") == 1  # still fresh: no fetch
    assert fetched == ["cup"]
    clock.now += 0.2
    assert resolver.current("cup") == 2
    assert fetched == ["cup", "cup"]
    versions["cup"] = 3
    resolver.forget("cup")
    assert resolver.current("cup") == 3


def test_version_resolver_serves_last_known_while_storage_is_down():
    clock, state, fetched = FakeClock(), {"down": False}, []

    def fetch(object_id):
        fetched.append(object_id)
        if state["down"]:
            raise StoreUnavailable("storage down")
        return 7

    resolver = VersionResolver(fetch, ttl_s=2.0, clock=clock)
    assert resolver.current("cup") == 7
    state["down"] = True
    clock.now += 3
    assert resolver.current("cup") == 7  # stale but served
    assert resolver.current("cup") == 7  # and the outage is not re-probed before another ttl
    assert len(fetched) == 2
    clock.now += 3
    assert resolver.current("cup") == 7
    assert len(fetched) == 3
    with pytest.raises(StoreUnavailable):  # nothing known: nothing to fall back on
        resolver.current("never-seen")
    state["down"] = False
    assert resolver.current("never-seen") == 7  # the failure was not cached


def test_version_resolver_unknown_object():
    clock, exists = FakeClock(), {"cup": True}

    def fetch(object_id):
        if not exists.get(object_id):
            raise KeyNotFound(f"no such key: objects/{object_id}/manifest.json")
        return 1

    resolver = VersionResolver(fetch, ttl_s=2.0, clock=clock)
    with pytest.raises(KeyNotFound):
        resolver.current("ghost")
    assert resolver.current("cup") == 1
    exists["cup"] = False  # deleted
    clock.now += 3
    with pytest.raises(KeyNotFound):
        resolver.current("cup")
    with pytest.raises(KeyNotFound):  # forgotten, not served stale
        resolver.current("cup")


def test_version_resolver_single_flight():
    fetching, release, calls = threading.Event(), threading.Event(), []

    def fetch(object_id):
        calls.append(object_id)
        fetching.set()
        release.wait(5)
        return 4

    resolver = VersionResolver(fetch, ttl_s=60)
    results, asking = [], threading.Semaphore(0)

    def ask():
        asking.release()
        results.append(resolver.current("cup"))

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    fetching.wait(5)
    for _ in threads:  # every caller is on its way while the fetch is blocked
        assert asking.acquire(timeout=5)
    release.set()
    for t in threads:
        t.join(5)
    # one fetch however the callers interleave: the ones that came during it waited for it, any later one
    # found the version it stored
    assert calls == ["cup"] and results == [4] * 8


def test_version_resolver_refresh_does_not_block_when_a_version_is_known():
    clock, release, calls = FakeClock(), threading.Event(), []

    def fetch(object_id):
        calls.append(object_id)
        if len(calls) > 1:
            release.wait(5)
        return len(calls)

    resolver = VersionResolver(fetch, ttl_s=2.0, clock=clock)
    assert resolver.current("cup") == 1
    clock.now += 3
    refresher = threading.Thread(target=resolver.current, args=("cup",))
    refresher.start()
    wait_until(lambda: len(calls) == 2, 10, "the refresh to be in flight")
    # served the known version: had it waited for the blocked refresh, it would have got 2
    assert resolver.current("cup") == 1
    assert refresher.is_alive()  # and the refresh was still blocked meanwhile
    release.set()
    refresher.join(5)
    assert resolver.current("cup") == 2
