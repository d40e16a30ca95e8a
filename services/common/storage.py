"""Object storage behind one small interface: a local directory (embedded) or S3 (distributed).

Keys are '/'-separated relative names restricted to a portable character set, so the same key means the
same object on a filesystem and in a bucket, and no key can reach outside a LocalStore's root.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol
from urllib.parse import urlparse

import boto3
import botocore.config
import botocore.exceptions

MAX_KEY_LEN = 512
_KEY_CHARS = re.compile(r"[A-Za-z0-9._/-]+")
# LocalStore's own files (in-progress writes, the lock directory) end with '~', a character no key may
# contain, so list() never sees them.
_TMP_SUFFIX = ".tmp~"
_LOCK_DIR = "locks~"
_LOCK_STRIPES = 64  # conditional writes of different keys rarely share a lock; the files never multiply


class StoreError(Exception):
    """Any storage failure."""


class KeyNotFound(StoreError):
    """The key does not exist."""


class StoreUnavailable(StoreError):
    """The backend cannot be reached or is failing (connection refused, timeouts, 5xx)."""


class PreconditionFailed(StoreError):
    """A conditional put lost: the key existed (if_none_match) or is absent or changed (if_match)."""


class ObjectStore(Protocol):
    def put(self, key: str, data: bytes, *, if_none_match: bool = False, if_match: str | None = None) -> str:
        """Store `data` atomically: a concurrent reader sees the old or the new bytes, never a mix.

        Conditional (compare-and-swap) forms: `if_none_match` creates the key only if it does not exist;
        `if_match` replaces it only if its tag (from get_with_tag) is still `if_match`. Otherwise
        PreconditionFailed, and nothing is written. Returns the new tag.
        """

    def get(self, key: str) -> bytes:
        """The bytes under `key`; KeyNotFound when absent."""

    def get_with_tag(self, key: str) -> tuple[bytes, str]:
        """The bytes under `key` and their tag, an opaque string that changes when the bytes do."""

    def exists(self, key: str) -> bool: ...

    def list(self, prefix: str) -> list[str]:
        """Sorted full keys starting with `prefix` (a plain string prefix, as in S3)."""

    def delete_prefix(self, prefix: str) -> int:
        """Delete every key starting with `prefix`; returns how many were deleted."""

    def ping(self) -> None:
        """Return when the backend is usable, else raise StoreUnavailable (for health checks)."""


def validate_key(key: str) -> str:
    """Return `key` unchanged if it is a valid object key, else raise ValueError.

    Empty, '.' and '..' segments are refused (this covers leading, trailing and doubled '/'): they would
    alias or escape paths on a filesystem while naming distinct objects in S3.
    """
    _check_name(key, what="key")
    if key.endswith("/"):
        raise ValueError(f"invalid key {key!r}: ends with '/'")
    return key


def validate_prefix(prefix: str) -> str:
    """Like validate_key, but '' (everything) and a trailing '/' are allowed."""
    if prefix:
        _check_name(prefix.removesuffix("/"), what="prefix")
    return prefix


def _check_name(name: str, what: str) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"invalid {what} {name!r}: empty")
    if len(name) > MAX_KEY_LEN:
        raise ValueError(f"invalid {what} {name[:40]!r}...: longer than {MAX_KEY_LEN} characters")
    if not _KEY_CHARS.fullmatch(name):
        raise ValueError(f"invalid {what} {name!r}: only A-Z a-z 0-9 . _ / - are allowed")
    if any(part in ("", ".", "..") for part in name.split("/")):
        raise ValueError(f"invalid {what} {name!r}: empty, '.' or '..' path segment")


class LocalStore:
    """Files under `root`, one per key (the embedded backend, and a shared-volume one)."""

    def __init__(self, root: Path | str):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / validate_key(key)

    def put(self, key: str, data: bytes, *, if_none_match: bool = False, if_match: str | None = None) -> str:
        if if_none_match and if_match is not None:
            raise ValueError("put: if_none_match and if_match exclude each other")
        path = self._path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=_TMP_SUFFIX)
            try:
                with os.fdopen(fd, "wb") as f:
                    os.fchmod(
                        f.fileno(), 0o644
                    )  # mkstemp's 0600 would hide it from other users of the volume
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                if if_none_match or if_match is not None:
                    self._put_conditionally(key, tmp, path, if_none_match, if_match)
                else:
                    os.replace(tmp, path)  # atomic on POSIX: readers see the old or the new file
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                raise
            _fsync_dir(path.parent)  # make the rename itself durable
        except OSError as e:
            # e.g. "a" exists as a file and "a/b" is put (allowed in S3, impossible on a filesystem)
            raise StoreError(f"cannot write {key!r} under {self.root}: {e}") from e
        return _tag(data)

    def _put_conditionally(
        self, key: str, tmp: str, path: Path, if_none_match: bool, if_match: str | None
    ) -> None:
        """Move the written `tmp` to `path` if the condition holds, under the key's lock, which every
        conditional writer of `key` takes (other processes sharing the volume included)."""
        with self._key_lock(key):
            if if_none_match:
                try:
                    os.link(tmp, path)  # atomic exclusive create, also against unconditional writers
                except FileExistsError:
                    raise PreconditionFailed(f"{key!r} already exists") from None
                os.unlink(tmp)
                return
            try:
                current = _tag(path.read_bytes())
            except FileNotFoundError:
                raise PreconditionFailed(f"{key!r} does not exist") from None
            if current != if_match:
                raise PreconditionFailed(f"{key!r} was changed by another writer")
            os.replace(tmp, path)

    @contextlib.contextmanager
    def _key_lock(self, key: str) -> Iterator[None]:
        stripe = int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "big") % _LOCK_STRIPES
        lock_dir = self.root / _LOCK_DIR
        lock_dir.mkdir(exist_ok=True)
        # flock, not lockf: it is held per open file, so it excludes threads of this process too
        with open(lock_dir / f"{stripe:02d}.lock~", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def get(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise KeyNotFound(f"no such key: {key!r}") from None
        except OSError as e:
            raise StoreError(f"cannot read {key!r} under {self.root}: {e}") from e

    def get_with_tag(self, key: str) -> tuple[bytes, str]:
        data = self.get(key)
        return data, _tag(data)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def list(self, prefix: str) -> list[str]:
        validate_prefix(prefix)
        # Only the directory that can hold matches is walked; the prefix may end mid-name ("obj" -> "obj1/x").
        base = self.root / prefix.rpartition("/")[0]
        if not base.is_dir():
            return []
        keys = []
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = [d for d in dirnames if not d.endswith("~")]  # the lock directory
            rel_dir = Path(dirpath).relative_to(self.root).as_posix()
            for name in filenames:
                key = name if rel_dir == "." else f"{rel_dir}/{name}"
                if key.startswith(prefix) and not name.endswith("~"):
                    keys.append(key)
        return sorted(keys)

    def delete_prefix(self, prefix: str) -> int:
        keys = self.list(prefix)
        for key in keys:
            try:
                (self.root / key).unlink()
            except FileNotFoundError:
                continue
            except OSError as e:  # e.g. a read-only volume
                raise StoreError(f"cannot delete {key!r} under {self.root}: {e}") from e
        self._prune_empty_dirs({(self.root / key).parent for key in keys})
        return len(keys)

    def _prune_empty_dirs(self, dirs: set[Path]) -> None:
        """Remove directories left empty by a delete, up to (not including) the root."""
        for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
            while d != self.root:
                try:
                    d.rmdir()
                except OSError:  # not empty (or already gone via a sibling): stop climbing
                    break
                d = d.parent

    def ping(self) -> None:
        if not (self.root.is_dir() and os.access(self.root, os.W_OK)):
            raise StoreUnavailable(f"store root {self.root} is missing or not writable")


def _tag(data: bytes) -> str:
    """LocalStore's tag: a digest of the bytes (like an S3 ETag of a single-part upload)."""
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class S3Store:
    """Objects in an S3 bucket (or an S3-compatible server such as MinIO), under an optional key prefix.

    Credentials come from boto3's usual chain (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_PROFILE ...).
    Timeouts and retries are small by default: callers (health checks, request paths) prefer a quick
    StoreUnavailable to a long hang.
    """

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        endpoint_url: str | None = None,
        create_bucket: bool = False,
        connect_timeout: float = 2.0,
        read_timeout: float = 10.0,
        retries: int = 2,
        region: str | None = None,
    ):
        self.bucket = bucket
        self.prefix = validate_prefix(prefix.strip("/") + "/") if prefix.strip("/") else ""
        config = botocore.config.Config(
            connect_timeout=connect_timeout,
            read_timeout=read_timeout,
            retries={"mode": "standard", "total_max_attempts": retries + 1},
            # custom endpoints (MinIO, moto, IPs) rarely resolve bucket subdomains
            s3={"addressing_style": "path" if endpoint_url else "auto"},
        )
        self._s3 = boto3.session.Session().client(
            "s3", endpoint_url=endpoint_url, region_name=region, config=config
        )
        if create_bucket:
            self._create_bucket()

    def _create_bucket(self) -> None:
        region = self._s3.meta.region_name
        extra = (
            {}
            if region in (None, "us-east-1")
            else {"CreateBucketConfiguration": {"LocationConstraint": region}}
        )
        with _s3_errors(f"bucket {self.bucket}"):
            try:
                self._s3.create_bucket(Bucket=self.bucket, **extra)
            except botocore.exceptions.ClientError as e:
                if _code(e) != "BucketAlreadyOwnedByYou":
                    raise

    def _key(self, key: str) -> str:
        return self.prefix + validate_key(key)

    def put(self, key: str, data: bytes, *, if_none_match: bool = False, if_match: str | None = None) -> str:
        if if_none_match and if_match is not None:
            raise ValueError("put: if_none_match and if_match exclude each other")
        # S3 conditional writes: the server checks the condition and writes in one step
        condition = (
            {"IfNoneMatch": "*"} if if_none_match else {} if if_match is None else {"IfMatch": if_match}
        )
        try:
            with _s3_errors(key):
                response = self._s3.put_object(Bucket=self.bucket, Key=self._key(key), Body=data, **condition)
        except KeyNotFound:  # If-Match on an absent key
            raise PreconditionFailed(f"{key!r} does not exist") from None
        return str(response["ETag"])

    def get(self, key: str) -> bytes:
        return self.get_with_tag(key)[0]

    def get_with_tag(self, key: str) -> tuple[bytes, str]:
        with _s3_errors(key):
            response = self._s3.get_object(Bucket=self.bucket, Key=self._key(key))
            with contextlib.closing(response["Body"]) as body:
                return body.read(), str(response["ETag"])

    def exists(self, key: str) -> bool:
        try:
            with _s3_errors(key):
                self._s3.head_object(Bucket=self.bucket, Key=self._key(key))
        except KeyNotFound:
            return False
        return True

    def _iter_keys(self, prefix: str) -> Iterator[str]:
        pages = self._s3.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=self.prefix + validate_prefix(prefix)
        )
        with _s3_errors(f"prefix {prefix!r}"):
            for page in pages:
                for obj in page.get("Contents", []):
                    yield obj["Key"][len(self.prefix) :]

    def list(self, prefix: str) -> list[str]:
        return sorted(self._iter_keys(prefix))

    def delete_prefix(self, prefix: str) -> int:
        keys = self.list(prefix)
        for i in range(0, len(keys), 1000):  # DeleteObjects takes at most 1000 keys
            batch = [{"Key": self.prefix + k} for k in keys[i : i + 1000]]
            with _s3_errors(f"prefix {prefix!r}"):
                response = self._s3.delete_objects(
                    Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True}
                )
            if response.get("Errors"):
                err = response["Errors"][0]
                raise StoreError(
                    f"delete of {err.get('Key')!r} failed: {err.get('Code')} {err.get('Message')}"
                )
        return len(keys)

    def ping(self) -> None:
        try:
            with _s3_errors(f"bucket {self.bucket}"):
                self._s3.head_bucket(Bucket=self.bucket)
        except StoreUnavailable:
            raise
        except StoreError as e:  # missing bucket, bad credentials: the store is unusable all the same
            raise StoreUnavailable(str(e)) from e


def _code(e: botocore.exceptions.ClientError) -> str:
    return str(e.response.get("Error", {}).get("Code", ""))


@contextlib.contextmanager
def _s3_errors(what: str) -> Iterator[None]:
    """Translate botocore exceptions into the StoreError family."""
    try:
        yield
    except botocore.exceptions.ClientError as e:
        code = _code(e)
        status = int(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
        if code in ("NoSuchKey", "404", "NotFound"):
            raise KeyNotFound(f"no such key: {what!r}") from e
        # 409 ConditionalRequestConflict: a concurrent conditional write of the same key is in progress
        if code in ("PreconditionFailed", "ConditionalRequestConflict"):
            raise PreconditionFailed(f"conditional write of {what!r} lost: {code}") from e
        if status >= 500 or code in ("SlowDown", "ServiceUnavailable", "InternalError", "RequestTimeout"):
            raise StoreUnavailable(f"S3 unavailable for {what}: {code} (HTTP {status})") from e
        raise StoreError(f"S3 error for {what}: {code} (HTTP {status}): {e}") from e
    except (botocore.exceptions.ConnectionError, botocore.exceptions.HTTPClientError) as e:
        # EndpointConnectionError, ConnectTimeoutError, ReadTimeoutError, ConnectionClosedError, ...
        raise StoreUnavailable(f"S3 unreachable for {what}: {e}") from e
    except botocore.exceptions.BotoCoreError as e:  # e.g. NoCredentialsError: a configuration problem
        raise StoreError(f"S3 error for {what}: {e}") from e


def store_from_url(url: str, s3_endpoint: str = "", **kw) -> ObjectStore:
    """'file:///abs/path' or a plain path -> LocalStore; 's3://bucket[/prefix]' -> S3Store at `s3_endpoint`
    (ServiceConfig.s3_endpoint; empty: AWS). `kw` goes to the store's constructor.
    """
    parsed = urlparse(url)
    if parsed.scheme == "s3":
        if not parsed.netloc:
            raise ValueError(f"no bucket in {url!r}")
        return S3Store(parsed.netloc, prefix=parsed.path, endpoint_url=s3_endpoint or None, **kw)
    if parsed.scheme == "file":
        if parsed.netloc not in ("", "localhost"):
            raise ValueError(f"file URLs must be file:///absolute/path, got {url!r}")
        return LocalStore(Path(parsed.path), **kw)
    if parsed.scheme == "" and url:
        return LocalStore(Path(url), **kw)
    raise ValueError(f"unsupported store URL {url!r} (use file:///path, a path, or s3://bucket/prefix)")
