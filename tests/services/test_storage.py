import os
import socket
import threading
import time

import pytest

from services.common.storage import (
    KeyNotFound,
    LocalStore,
    S3Store,
    StoreError,
    StoreUnavailable,
    store_from_url,
    validate_key,
)


@pytest.fixture(params=["local", "s3"])
def store(request):
    return request.getfixturevalue(f"{request.param}_store")


def test_round_trip_and_overwrite(store):
    store.put("objects/cup/v1/bundle.safetensors", b"one")
    assert store.get("objects/cup/v1/bundle.safetensors") == b"one"
    assert store.exists("objects/cup/v1/bundle.safetensors")
    store.put("objects/cup/v1/bundle.safetensors", b"")
    assert store.get("objects/cup/v1/bundle.safetensors") == b""
    payload = os.urandom(3 * 2**20)
    store.put("objects/cup/v1/bundle.safetensors", payload)
    assert store.get("objects/cup/v1/bundle.safetensors") == payload


def test_missing_key(store):
    assert not store.exists("nope/x")
    with pytest.raises(KeyNotFound, match="nope/x"):
        store.get("nope/x")
    store.put("dir/file", b"x")
    with pytest.raises(KeyNotFound):
        store.get("dir")  # a "directory" is not an object


def test_list_and_delete_prefix(store):
    keys = ["a/1", "a/2/x", "a/2/y", "ab/1", "b"]
    for k in reversed(keys):
        store.put(k, k.encode())
    assert store.list("") == keys
    assert store.list("a/") == ["a/1", "a/2/x", "a/2/y"]
    assert store.list("a") == ["a/1", "a/2/x", "a/2/y", "ab/1"]  # a plain string prefix, as in S3
    assert store.list("a/2/x") == ["a/2/x"]
    assert store.list("zzz/") == []
    assert store.delete_prefix("a/2/") == 2
    assert store.list("") == ["a/1", "ab/1", "b"]
    assert store.delete_prefix("nothing/") == 0
    assert store.delete_prefix("") == 3
    assert store.list("") == []


@pytest.mark.parametrize(
    "key",
    ["", "/abs", "../x", "a/../../x", "a/./b", "a//b", "a/", "a\\b", "sp ace", "ü", "x" * 513, "a?b", "~"],
)
def test_invalid_keys_are_refused(store, key):
    with pytest.raises(ValueError):
        validate_key(key)
    with pytest.raises(ValueError):
        store.put(key, b"x")
    with pytest.raises(ValueError):
        store.get(key)


def test_valid_keys():
    for key in ["a", "a/b.c", "A-Z_0-9/.hidden", "x" * 512, "v1/..x", "a.."]:
        assert validate_key(key) == key


def test_ping(store):
    store.ping()


def test_local_store_stays_inside_root(tmp_path):
    store = LocalStore(tmp_path / "root")
    (tmp_path / "secret").write_bytes(b"s")
    with pytest.raises(ValueError):
        store.get("../secret")
    with pytest.raises(ValueError):
        store.list("../")
    store.put("a/b", b"x")
    store.delete_prefix("a/")
    assert list((tmp_path / "root").iterdir()) == []  # emptied directories are pruned, root kept


def test_local_put_is_atomic(local_store):
    """A reader polling during repeated large overwrites only ever sees one complete version."""
    versions = [bytes([i]) * (4 * 2**20) for i in range(4)]
    local_store.put("big", versions[0])
    stop = threading.Event()
    seen, bad = set(), []

    def reader():
        while not stop.is_set():
            data = local_store.get("big")
            if data in versions:
                seen.add(data[0])
            else:
                bad.append(len(data))

    t = threading.Thread(target=reader)
    t.start()
    try:
        for i in range(24):
            local_store.put("big", versions[i % len(versions)])
    finally:
        stop.set()
        t.join(10)
    assert not bad, f"partial reads of sizes {bad[:5]}"
    assert len(seen) > 1
    assert local_store.list("") == ["big"]  # no temp files left behind
    assert (local_store.root / "big").stat().st_mode & 0o777 == 0o644


def test_local_key_conflict_is_a_store_error(local_store):
    local_store.put("a", b"file")
    with pytest.raises(StoreError):
        local_store.put("a/b", b"under a file")


def test_s3_prefix_isolates_stores(s3_endpoint, s3_bucket):
    one = S3Store(s3_bucket, prefix="tenant-1", endpoint_url=s3_endpoint)
    two = S3Store(s3_bucket, prefix="/tenant-2/", endpoint_url=s3_endpoint)
    one.put("k", b"1")
    two.put("k", b"2")
    assert (one.get("k"), two.get("k")) == (b"1", b"2")
    assert one.list("") == ["k"]
    assert one.delete_prefix("") == 1
    assert two.list("") == ["k"]
    assert S3Store(s3_bucket, endpoint_url=s3_endpoint).list("") == ["tenant-2/k"]


def test_s3_missing_bucket(s3_endpoint):
    store = S3Store("no-such-bucket-here", endpoint_url=s3_endpoint, retries=0)
    with pytest.raises(StoreUnavailable):
        store.ping()
    with pytest.raises(StoreError) as e:
        store.get("k")
    assert not isinstance(e.value, KeyNotFound)  # a missing bucket is not a missing object


def test_s3_dead_endpoint_is_unavailable_quickly(s3_endpoint, unused_port):
    store = S3Store("b", endpoint_url=f"http://127.0.0.1:{unused_port}")  # default timeouts and retries
    for call in (store.ping, lambda: store.get("k"), lambda: store.put("k", b"x"), lambda: store.list("")):
        start = time.monotonic()
        with pytest.raises(StoreUnavailable):
            call()
        assert time.monotonic() - start < 5


def test_s3_hung_endpoint_times_out(s3_endpoint):
    """A server that accepts connections but never answers: a read timeout, reported as unavailable."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(8)
        url = f"http://127.0.0.1:{server.getsockname()[1]}"
        store = S3Store("b", endpoint_url=url, connect_timeout=0.5, read_timeout=0.5, retries=0)
        start = time.monotonic()
        with pytest.raises(StoreUnavailable):
            store.get("k")
        assert time.monotonic() - start < 5


def test_store_from_url(tmp_path, s3_endpoint, s3_bucket):
    assert isinstance(store_from_url(f"file://{tmp_path}/a"), LocalStore)
    local = store_from_url(str(tmp_path / "b"))
    assert isinstance(local, LocalStore) and local.root == (tmp_path / "b").resolve()
    s3 = store_from_url(f"s3://{s3_bucket}/some/prefix", s3_endpoint)
    assert isinstance(s3, S3Store) and s3.prefix == "some/prefix/"
    s3.put("k", b"v")
    assert S3Store(s3_bucket, endpoint_url=s3_endpoint).list("") == ["some/prefix/k"]
    for bad in ["s3:///nobucket", "http://x/y", "file://host/path", ""]:
        with pytest.raises(ValueError):
            store_from_url(bad)
