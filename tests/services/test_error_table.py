"""README's error table is what the services answer: every row is driven against live servers on loopback,
and every scenario here has its row."""

from __future__ import annotations

import re
import struct
import zlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import grpc
import numpy as np
import pytest

from onepose.core.bundle import bundle_to_bytes
from services.client.client import OnePoseClient, make_frame
from services.common import catalog
from services.common.api import pb
from tests.helpers.bundles import make_bundle
from tests.helpers.services import Services, base_config, publish_object

README = Path(__file__).resolve().parents[2] / "README.md"
W, H = 128, 96


def table_rows() -> list[tuple[str, str, str]]:
    text = README.read_text()
    block = text.split("<!-- error-table -->")[1].split("<!-- /error-table -->")[0]
    rows = [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in block.splitlines()]
    return [tuple(row) for row in rows if len(row) == 3 and row[0] not in ("situation", "---")]


def frame(image: bytes | None = None, fx: float = 100.0) -> pb.Frame:
    if image is None:
        noise = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
        image = cv2.imencode(".jpg", noise)[1].tobytes()
    K = np.array([[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1.0]])
    return make_frame(image, K, "f0", size=(W, H))


def localize(s: Services, object_id: str = "obj-a", f: pb.Frame | None = None, **options):
    request = pb.LocalizeRequest(
        object_id=object_id, frame=f or frame(), options=pb.LocalizeOptions(**options)
    )
    return s.client.localizer.Localize(request, metadata=s.client.metadata, timeout=30)


def upload(s: Services, object_id: str):
    box = pb.Box3D(min=[-1, -1, -1], max=[1, 1, 1])
    requests = iter([pb.UploadScanRequest(header=pb.ScanHeader(object_id=object_id, box=box))])
    return s.client.mapper.UploadScan(requests, metadata=s.client.metadata, timeout=30)


def png_header(side: int) -> bytes:
    """A PNG whose header claims side x side pixels (the pixels never come)."""
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))


def no_token(s: Services):
    with OnePoseClient(f"127.0.0.1:{s.mapper.port}", f"127.0.0.1:{s.localizer.port}", token="wrong") as c:
        c.get_object("obj-a")


def damaged(s: Services):
    s.mapper_service.store.put(catalog.manifest_key("broken"), b"{not json")
    s.client.get_object("broken")


def unreachable(s: Services):
    """A bucket that does not exist on the S3 test server (a misconfigured or removed store)."""
    missing = Services(replace(base_config("s3://no-such-bucket-errors"), s3_endpoint=s.s3_endpoint))
    try:
        upload(missing, "new-obj")
    finally:
        missing.stop()


SCENARIOS: dict[str, Callable[[Services], object]] = {
    "no bearer token, or a wrong one": no_token,
    "malformed object id": lambda s: s.client.get_object("../../etc"),
    "unknown object": lambda s: localize(s, "no-such-object"),
    "object without a published version (still mapping)": lambda s: localize(s, "pending"),
    "image that is neither JPEG nor PNG": lambda s: localize(s, f=frame(b"GIF89a" + bytes(64))),
    "image whose header is over ONEPOSE_MAX_FRAME_SIDE": lambda s: localize(s, f=frame(png_header(20000))),
    "enum value the proto does not define": lambda s: localize(s, box_source=99),
    "intrinsics no camera has": lambda s: localize(s, f=frame(fx=1e300)),
    "message over ONEPOSE_MAX_MESSAGE_BYTES": lambda s: localize(s, f=frame(bytes(9 * 1024 * 1024))),
    "new upload of an existing id without replace": lambda s: upload(s, "obj-a"),
    "empty job id": lambda s: s.client.mapper.WatchJob(
        pb.WatchJobRequest(job_id=""), metadata=s.client.metadata, timeout=30
    ).next(),
    "unknown job id": lambda s: s.client.mapper.WatchJob(
        pb.WatchJobRequest(job_id="no-such-job"), metadata=s.client.metadata, timeout=30
    ).next(),
    "damaged manifest": damaged,
    "store unreachable or missing": unreachable,
}


@pytest.fixture(scope="module")
def services(tmp_path_factory, s3_endpoint):
    s = Services(base_config("file://" + str(tmp_path_factory.mktemp("errors") / "store")))
    s.s3_endpoint = s3_endpoint
    bundle = make_bundle()
    publish_object(s.mapper_service.store, "obj-a", bundle_to_bytes(bundle), bundle.box)
    pending = catalog.read_record(s.mapper_service.store, "obj-a")
    pending.object_id, pending.version, pending.versions = "pending", 0, []
    pending.status, pending.pending_version = catalog.ObjectStatus.MAPPING, 1
    catalog.write_record(s.mapper_service.store, pending)
    yield s
    s.stop()


def test_every_scenario_has_a_row_and_every_row_a_scenario():
    assert sorted(row[0] for row in table_rows()) == sorted(SCENARIOS)


@pytest.mark.parametrize(
    ("situation", "rpc", "status"), table_rows(), ids=lambda v: re.sub(r"\W+", "-", v)[:40]
)
def test_the_services_answer_as_the_table_says(services, situation, rpc, status):
    with pytest.raises(grpc.RpcError) as e:
        SCENARIOS[situation](services)
    assert e.value.code().name == status, (situation, rpc, e.value.code(), (e.value.details() or "")[:200])
    assert services.client.get_object("obj-a").version == 1  # and the server keeps serving
