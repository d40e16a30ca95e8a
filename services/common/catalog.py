"""Where objects live in object storage, and how versions are published atomically.

    objects/<id>/manifest.json                  the object's record; written LAST when publishing
    objects/<id>/v000001/scan/scan.json         the uploaded scan in the library's scan layout
    objects/<id>/v000001/scan/images/<n>.jpg
    objects/<id>/v000001/bundle.safetensors     the built bundle

A reader resolves the published version from the manifest and then reads that version's bundle, which
was completely written before the manifest pointed to it: no reader ever sees a half-written version.
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path

from .errors import NotReady
from .storage import KeyNotFound, ObjectStore

OBJECT_ID = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


class ObjectStatus(StrEnum):
    """An object's lifecycle; the values are stored in manifests."""

    UPLOADING = "uploading"
    QUEUED = "queued"
    MAPPING = "mapping"
    READY = "ready"  # a published version exists
    FAILED = "failed"  # the latest mapping failed; an earlier version may still be published


def validate_object_id(object_id: str) -> str:
    if not OBJECT_ID.fullmatch(object_id or ""):
        raise ValueError(
            f"invalid object id {object_id!r}: "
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


def read_record(store: ObjectStore, object_id: str) -> ObjectRecord:
    """KeyNotFound when the object does not exist."""
    return ObjectRecord(**json.loads(store.get(manifest_key(object_id))))


def write_record(store: ObjectStore, record: ObjectRecord) -> None:
    record.updated = time.time()
    store.put(manifest_key(record.object_id), json.dumps(asdict(record), sort_keys=True).encode())


def published_version(store: ObjectStore, object_id: str) -> int:
    """The version a localizer should serve; KeyNotFound for unknown objects,
    NotReady before the first version."""
    version = read_record(store, object_id).version
    if version == 0:
        raise NotReady(
            f"object {object_id!r} has no published version yet (still mapping, or mapping failed)"
        )
    return version


def list_records(store: ObjectStore, page_size: int, page_token: str = "") -> tuple[list[ObjectRecord], str]:
    """Objects sorted by id, `page_size` at a time; the token is the last id of the previous page."""
    ids = sorted({key.split("/")[1] for key in store.list("objects/") if key.endswith("/manifest.json")})
    ids = [i for i in ids if i > page_token][: page_size + 1]
    records = []
    for object_id in ids[:page_size]:
        try:
            records.append(read_record(store, object_id))
        except KeyNotFound:  # deleted between list and read
            continue
    return records, (ids[page_size - 1] if len(ids) > page_size else "")


def publish(
    store: ObjectStore, object_id: str, version: int, bundle_bytes: bytes, stats: dict
) -> ObjectRecord:
    """Bundle first, manifest last."""
    store.put(bundle_key(object_id, version), bundle_bytes)
    record = read_record(store, object_id)
    record.version = max(record.version, version)
    record.versions = sorted({*record.versions, version})
    if record.pending_version == version:
        record.pending_version = 0
    record.status, record.error = ObjectStatus.READY, ""
    record.stats = {**stats, "bundle_bytes": len(bundle_bytes)}
    write_record(store, record)
    return record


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
