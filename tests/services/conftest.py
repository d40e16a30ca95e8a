"""Real redis-server and moto_server processes on 127.0.0.1 for the service integration tests.

A missing binary skips the tests that need it, except under CI (CI=true), where it fails them.
"""

import contextlib
import os
import shutil
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from services.common.storage import LocalStore, S3Store
from tests.helpers.net import free_port

_FAKE_AWS = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def _find_binary(name: str, install: str) -> str:
    path = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    if path is None:
        message = f"{name} not found on PATH or next to {sys.executable} (install it: {install})"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(message)
        pytest.skip(message)
    return path


@contextlib.contextmanager
def _serve(cmd: list[str], log: Path, ready: Callable[[], bool], timeout_s: float = 20.0) -> Iterator[None]:
    """Run `cmd` until the fixture ends; returns once `ready()` holds."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        while not ready():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{cmd[0]} did not start (exit {proc.poll()}):\n{log.read_text()[-2000:]}")
            time.sleep(0.1)
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def unused_port() -> int:
    """A local port nothing listens on (a dead endpoint)."""
    return free_port()


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    """The Redis that .ci/run started (ONEPOSE_TEST_REDIS_URL), else one of our own."""
    import redis

    if os.environ.get("ONEPOSE_TEST_REDIS_URL"):
        yield os.environ["ONEPOSE_TEST_REDIS_URL"]
        return
    binary = _find_binary("redis-server", "apt-get install redis-server")
    port = free_port()
    url = f"redis://127.0.0.1:{port}/0"
    client = redis.Redis.from_url(url, socket_timeout=1)

    def ready() -> bool:
        try:
            return bool(client.ping())
        except redis.exceptions.ConnectionError:
            return False

    cmd = [binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"]
    with _serve(cmd, tmp_path_factory.mktemp("redis") / "redis.log", ready):
        yield url
    client.close()


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory) -> Iterator[str]:
    """The S3 test server that .ci/run started (ONEPOSE_TEST_S3_ENDPOINT), else one of our own."""
    if os.environ.get("ONEPOSE_TEST_S3_ENDPOINT"):
        with pytest.MonkeyPatch.context() as mp:
            for k, v in _FAKE_AWS.items():
                mp.setenv(k, v)
            yield os.environ["ONEPOSE_TEST_S3_ENDPOINT"]
        return
    binary = _find_binary("moto_server", "pip install 'moto[server]'")
    port = free_port()
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        try:
            with urllib.request.urlopen(url, timeout=1) as r:
                return r.status == 200
        except OSError:
            return False

    with pytest.MonkeyPatch.context() as mp:  # fake credentials, so nothing can reach real AWS by accident
        for k, v in _FAKE_AWS.items():
            mp.setenv(k, v)
        cmd = [binary, "-H", "127.0.0.1", "-p", str(port)]
        with _serve(cmd, tmp_path_factory.mktemp("moto") / "moto.log", ready):
            yield url


@pytest.fixture
def s3_bucket(s3_endpoint) -> str:
    """A fresh, empty bucket per test."""
    bucket = f"test-{uuid.uuid4().hex[:16]}"
    S3Store(bucket, endpoint_url=s3_endpoint, create_bucket=True)
    return bucket


@pytest.fixture
def s3_store(s3_endpoint, s3_bucket) -> S3Store:
    return S3Store(s3_bucket, endpoint_url=s3_endpoint)


@pytest.fixture
def local_store(tmp_path) -> LocalStore:
    return LocalStore(tmp_path / "store")
