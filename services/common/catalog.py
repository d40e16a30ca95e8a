"""Where objects live in object storage, and how versions are published atomically.

    objects/<id>/manifest.json                  the object's record; written LAST when publishing
    objects/<id>/v000001/scan/scan.json         the uploaded scan in the library's scan layout
    objects/<id>/v000001/scan/registered.json   what registration made of a scan without a box or poses
    objects/<id>/v000001/scan/images/<n>.jpg
    objects/<id>/v000001/bundle.safetensors     the built bundle

A reader resolves the published version from the manifest and then reads that version's bundle, which
was completely written before the manifest pointed to it: no reader ever sees a half-written version.
"""

from __future__ import annotations

import itertools
import json
import logging
import random
import re
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path

from onepose.core.sequence import Box3D

from .errors import AlreadyExists, ConcurrentChange, CorruptRecord, NotReady
from .messages import echo
from .storage import KeyNotFound, ObjectStore, PreconditionFailed

log = logging.getLogger("onepose.catalog")

OBJECT_ID = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


class ObjectStatus(StrEnum):
    """An object's lifecycle; the values are stored in manifests."""

    UPLOADING = "uploading"
    QUEUED = "queued"
    MAPPING = "mapping"
    READY = "ready"  # a published version exists
    FAILED = "failed"  # the latest mapping failed; an earlier version may still be published


def validate_object_id(object_id: str, field: str = "object_id") -> str:
    """`object_id` if valid, else ValueError naming the request field it came from."""
    if not OBJECT_ID.fullmatch(object_id or ""):
        problem = "is empty" if not object_id else f"{echo(object_id)} is not valid"
        raise ValueError(
            f"invalid object id: {field} {problem}; "
            "use 1-64 characters [a-z0-9_-], starting with a letter or digit"
        )
    return object_id


def object_prefix(object_id: str) -> str:
    return f"objects/{validate_object_id(object_id)}/"


def manifest_key(object_id: str) -> str:
    return object_prefix(object_id) + "manifest.json"


def version_prefix(object_id: str, version: int) -> str:
    return object_prefix(object_id) + f"v{version:06d}/"


def scan_prefix(object_id: str, version: int) -> str:
    return version_prefix(object_id, version) + "scan/"


def bundle_key(object_id: str, version: int) -> str:
    return version_prefix(object_id, version) + "bundle.safetensors"


@dataclass
class ObjectRecord:
    object_id: str
    name: str
    feature: str
    box_min: list[float] = field(default_factory=list)  # 3D box in the object frame, metres
    box_max: list[float] = field(default_factory=list)
    version: int = 0  # published version, 0 when none
    pending_version: int = 0  # version being uploaded or mapped, 0 when none
    status: ObjectStatus = ObjectStatus.UPLOADING
    error: str = ""
    stats: dict = field(default_factory=dict)  # of the published version
    versions: list[int] = field(default_factory=list)  # published versions, oldest first
    job_id: str = ""
    updated: float = field(default_factory=time.time)

    def __post_init__(self) -> None:
        self.status = ObjectStatus(self.status)  # manifests store the plain value

    def next_version(self) -> int:
        return max([self.version, self.pending_version, *self.versions]) + 1


UPDATE_ATTEMPTS = 8


def read_record(store: ObjectStore, object_id: str) -> ObjectRecord:
    """KeyNotFound when the object does not exist, CorruptRecord when its manifest is damaged."""
    return read_record_tagged(store, object_id)[0]


def read_record_tagged(store: ObjectStore, object_id: str) -> tuple[ObjectRecord, str]:
    """The record and its store tag, for a write_record(..., if_match=tag) that fails if it changed."""
    try:
        data, tag = store.get_with_tag(manifest_key(object_id))
    except KeyNotFound:
        raise KeyNotFound(f"object {object_id!r} not found") from None  # the id, never the storage key
    try:
        fields = json.loads(data)
        if not isinstance(fields, dict):
            raise ValueError(f"a JSON {type(fields).__name__}, not an object")
        record = ObjectRecord(**fields)
        if record.object_id != object_id:
            raise ValueError("it names another object")
    except (ValueError, TypeError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise CorruptRecord(f"object {object_id!r}: its stored record is corrupt ({e})") from e
    return record, tag


def write_record(
    store: ObjectStore, record: ObjectRecord, *, create: bool = False, if_match: str | None = None
) -> str:
    """Write the manifest; returns its new tag. `create`: only if the object does not exist yet
    (else AlreadyExists); `if_match`: only if it is unchanged since read with that tag (else
    ConcurrentChange). Without either (tests, tools), unconditionally."""
    record.updated = time.time()
    data = json.dumps(asdict(record), sort_keys=True).encode()
    try:
        return store.put(manifest_key(record.object_id), data, if_none_match=create, if_match=if_match)
    except PreconditionFailed:
        if create:
            raise AlreadyExists(
                f"object {record.object_id!r} exists (created by a concurrent request); "
                "set replace to upload a new version"
            ) from None
        raise ConcurrentChange(
            f"object {record.object_id!r} was changed or deleted by another request at the same time; "
            "this request was not applied, retry it"
        ) from None


def update_record(store: ObjectStore, object_id: str, change: Callable[[ObjectRecord], None]) -> ObjectRecord:
    """Read the record, apply `change`, write it back if nobody changed it meanwhile; on a conflict read
    and apply again (a few times, with jittered backoff), so concurrent updates all take effect."""
    for attempt in itertools.count(1):
        record, tag = read_record_tagged(store, object_id)
        change(record)
        try:
            write_record(store, record, if_match=tag)
            return record
        except ConcurrentChange:
            if attempt == UPDATE_ATTEMPTS:
                raise
            time.sleep(random.uniform(0, 0.01 * 2**attempt))


def published_version(store: ObjectStore, object_id: str) -> int:
    """The version a localizer should serve; KeyNotFound for unknown objects,
    NotReady before the first version."""
    version = read_record(store, object_id).version
    if version == 0:
        raise NotReady(
            f"object {object_id!r} has no published version yet (still mapping, or mapping failed)"
        )
    return version


def list_records(
    store: ObjectStore, page_size: int, page_token: str = ""
) -> tuple[list[ObjectRecord], list[str], str]:
    """Objects sorted by id, `page_size` ids at a time: (records, ids whose record is corrupt, token).
    A corrupt record is skipped (and logged), not fatal to the listing; the token is the last id of the page.
    """
    ids = sorted({key.split("/")[1] for key in store.list("objects/") if key.endswith("/manifest.json")})
    ids = [i for i in ids if i > page_token][: page_size + 1]
    records, corrupt = [], []
    for object_id in ids[:page_size]:
        try:
            records.append(read_record(store, object_id))
        except KeyNotFound:  # deleted between list and read
            continue
        except CorruptRecord as e:
            log.warning("listing skips a corrupt record: %s", e)
            corrupt.append(object_id)
    return records, corrupt, (ids[page_size - 1] if len(ids) > page_size else "")


def publish(
    store: ObjectStore,
    object_id: str,
    version: int,
    bundle_bytes: bytes,
    stats: dict,
    box: Box3D | None = None,
) -> ObjectRecord:
    """Bundle first, manifest last. box: the version's box (a found one, for scans registered without one)."""
    store.put(bundle_key(object_id, version), bundle_bytes)

    def published(record: ObjectRecord) -> None:
        record.version = max(record.version, version)
        record.versions = sorted({*record.versions, version})
        if record.pending_version == version:
            record.pending_version = 0
        record.status, record.error = ObjectStatus.READY, ""
        record.stats = {**stats, "bundle_bytes": len(bundle_bytes)}
        if box is not None:
            record.box_min, record.box_max = box.min.tolist(), box.max.tolist()

    return update_record(store, object_id, published)


VERSION_DIR = re.compile(r"v(\d{6})")


def sweep_orphans(store: ObjectStore) -> list[str]:
    """Delete stored files that no record references, returning their keys: the files of objects without a
    record (a delete whose second step never ran), and of versions older than the newest one a record names
    that are neither published nor pending (a job that wrote its bundle but could not record it, a failed
    upload's frames left by a crash).

    Safe next to running requests: keys are listed BEFORE their record is read, and an upload or remap
    names its version in the record before writing a file there, so every listed file of a live version is
    seen as referenced. Only listed keys are deleted, one by one, never a whole prefix, and only versions
    below the newest referenced one, which no new claim can take again.
    """
    keys = [k for k in store.list("objects/") if not k.endswith("/manifest.json")]
    by_object: dict[str, list[str]] = {}
    for key in keys:
        by_object.setdefault(key.split("/")[1], []).append(key)
    swept = []
    for object_id, object_keys in sorted(by_object.items()):
        try:
            record = read_record(store, object_id)
            referenced = {*record.versions, record.version, record.pending_version} - {0}
            newest = max(referenced, default=0)
        except KeyNotFound:
            referenced, newest = set(), None  # no record: nothing of it is referenced
        except CorruptRecord:
            continue  # its data stays until the record is mended or deleted
        for key in object_keys:
            match = VERSION_DIR.fullmatch(key.split("/")[2])
            version = int(match[1]) if match else None
            orphan = newest is None or (
                version is not None and version not in referenced and version < newest
            )
            if orphan:
                store.delete_prefix(key)
                swept.append(key)
    if swept:
        log.info("swept %d unreferenced files", len(swept))
    return swept


def delete_object(store: ObjectStore, object_id: str) -> None:
    """Manifest first, so the object disappears for readers before its data does."""
    store.delete_prefix(manifest_key(object_id))
    store.delete_prefix(object_prefix(object_id))


def download_scan(store: ObjectStore, object_id: str, version: int, into: Path | None = None) -> Path:
    """Copy a stored scan into a local directory (default: a new temporary one) for the mapping library."""
    prefix = scan_prefix(object_id, version)
    target = Path(into or tempfile.mkdtemp(prefix=f"scan-{object_id}-"))
    keys = store.list(prefix)
    if prefix + "scan.json" not in keys:
        raise KeyNotFound(f"object {object_id!r} version {version}: stored scan is incomplete (no scan.json)")
    for key in keys:
        path = target / key[len(prefix) :]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(store.get(key))
    return target
