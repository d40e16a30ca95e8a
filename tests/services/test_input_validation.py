"""What the services refuse, and what their refusals show (issue 13, items 4, 9 and 10).

- Image sizes come from the JPEG/PNG header before anything is decoded: a small file claiming a huge image is
  refused at once, without the decoder's allocation (item 4).
- Status messages name the object id (shortened) and the problem, never a storage key or a server path, and
  stay short however long the input (item 9).
- Unknown enum values, implausible intrinsics, duplicate frame ids and empty or malformed ids are
  INVALID_ARGUMENT naming the field (item 10).

Real servers on 127.0.0.1 (in-process, or in a child process where its peak memory is measured).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import grpc
import numpy as np
import pytest

from onepose.core import sequence
from onepose.core.bundle import bundle_to_bytes
from onepose.core.sequence import Box3D, DataError, decode_image, encoded_image_size
from services.client.client import OnePoseClient, make_frame
from services.common import catalog
from services.common.api import pb
from services.common.messages import MAX_MESSAGE_CHARS, public_message, redact
from tests.helpers.bundles import make_bundle
from tests.helpers.services import TOKEN, Services, base_config, publish_object
from tests.helpers.wait import wait_until

REPO = Path(__file__).resolve().parents[2]
W, H = 64, 48  # the test frames' size
LONG = "a" * 100_000
BOX = Box3D(-np.ones(3), np.ones(3))


# ------------------------------------------------------------------------------------------------ images


def encode(ext: str, image: np.ndarray, *params: int) -> bytes:
    ok, data = cv2.imencode(ext, image, list(params))
    assert ok
    return data.tobytes()


def noise(h: int, w: int, channels: int = 3, dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(h * 7919 + w)
    hi = np.iinfo(dtype).max
    shape = (h, w) if channels == 1 else (h, w, channels)
    return rng.integers(0, hi, shape, endpoint=True).astype(dtype)


def jpeg_segments(data: bytes) -> list[tuple[int, int]]:
    """(offset of the marker byte, marker) of the segments before the first scan of a JPEG cv2 wrote."""
    out, i = [], 2
    while data[i] == 0xFF and data[i + 1] != 0xDA:
        out.append((i + 1, data[i + 1]))
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return out


def with_jpeg_size(data: bytes, width: int, height: int) -> bytes:
    """`data` with its frame header claiming width x height (the scan data stays that of the tiny image)."""
    out = bytearray(data)
    at = next(i for i, marker in jpeg_segments(data) if marker == 0xC0)
    out[at + 4 : at + 6] = height.to_bytes(2, "big")
    out[at + 6 : at + 8] = width.to_bytes(2, "big")
    return bytes(out)


def insert_after_soi(data: bytes, segment: bytes) -> bytes:
    return data[:2] + segment + data[2:]


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    return len(payload).to_bytes(4, "big") + kind + payload + zlib.crc32(kind + payload).to_bytes(4, "big")


def zero_png(side: int) -> bytes:
    """A valid side x side 8-bit grayscale PNG of zeros: side=20000 is ~390 KB that decodes to 400 MB."""
    ihdr = side.to_bytes(4, "big") * 2 + bytes([8, 0, 0, 0, 0])
    z = zlib.compressobj(9)
    row = bytes(side + 1)  # filter byte + pixels
    idat = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    return (
        b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")
    )


@pytest.fixture(scope="module")
def bombs() -> dict[str, bytes]:
    """Small files that claim huge images, as in the issue: a valid PNG and a JPEG whose header lies."""
    return {
        "png-20000": zero_png(20000),
        "jpeg-30000": with_jpeg_size(encode(".jpg", noise(16, 16)), 30000, 30000),
    }


def decoded_size(data: bytes) -> tuple[int, int]:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    assert image is not None
    return image.shape[1], image.shape[0]


EXIF = b"\xff\xe1" + (2 + 14).to_bytes(2, "big") + b"Exif\x00\x00II*\x00\x08\x00\x00\x00"
COMMENT = b"\xff\xfe\x00\x07hello"


@pytest.mark.parametrize(
    "data",
    [
        pytest.param(encode(".png", noise(H, W)), id="png-rgb"),
        pytest.param(encode(".png", noise(37, 1, channels=1)), id="png-gray-1-wide"),
        pytest.param(encode(".png", noise(5, 4097, channels=1, dtype=np.uint16)), id="png-gray16"),
        pytest.param(encode(".png", noise(30, 20, channels=4)), id="png-rgba"),
        pytest.param(encode(".png", noise(1, 1)), id="png-1x1"),
        pytest.param(encode(".jpg", noise(H, W)), id="jpeg-baseline"),
        pytest.param(encode(".jpg", noise(33, 65, channels=1)), id="jpeg-gray"),
        pytest.param(encode(".jpg", noise(40, 70), cv2.IMWRITE_JPEG_PROGRESSIVE, 1), id="jpeg-progressive"),
        pytest.param(encode(".jpg", noise(40, 70), cv2.IMWRITE_JPEG_OPTIMIZE, 1), id="jpeg-optimized"),
        pytest.param(insert_after_soi(encode(".jpg", noise(H, W)), EXIF + COMMENT), id="jpeg-exif-comment"),
        pytest.param(
            insert_after_soi(encode(".jpg", noise(H, W)), b"\xff\xff\xff" + COMMENT), id="jpeg-fill"
        ),
    ],
)
def test_header_size_is_the_decoded_size(data):
    assert encoded_image_size(data) == decoded_size(data)


def test_header_size_of_the_bombs(bombs):
    assert encoded_image_size(bombs["png-20000"]) == (20000, 20000)
    assert encoded_image_size(bombs["jpeg-30000"]) == (30000, 30000)


def not_images() -> list:
    jpeg, png = encode(".jpg", noise(H, W)), encode(".png", noise(H, W))
    sof = next(i for i, marker in jpeg_segments(jpeg) if marker == 0xC0)
    dnl = bytearray(jpeg)
    dnl[sof + 4 : sof + 6] = b"\x00\x00"  # height 0: to be defined by a DNL marker after the first scan
    before_sof = jpeg[: sof - 1]
    sos = jpeg.index(b"\xff\xda")
    return [
        pytest.param(b"", id="empty"),
        pytest.param(b"junk", id="junk"),
        pytest.param(b"\x89PNG not really", id="png-signature-only"),
        pytest.param(png[:20], id="png-truncated-ihdr"),
        pytest.param(png[:8] + png_chunk(b"tEXt", b"a\x00b") + png[8:], id="png-ihdr-not-first"),
        pytest.param(b"\xff\xd8 broken jpeg", id="jpeg-broken"),
        pytest.param(b"\xff\xd8\xff\xd9", id="jpeg-soi-eoi"),
        pytest.param(before_sof, id="jpeg-truncated-before-sof"),
        pytest.param(jpeg[:2] + jpeg[sos:], id="jpeg-scan-before-sof"),
        pytest.param(bytes(dnl), id="jpeg-dnl-height"),
        pytest.param(jpeg[:2] + b"garbage" + jpeg[2:], id="jpeg-garbage-between-markers"),
        pytest.param(encode(".bmp", noise(H, W)), id="bmp"),
        pytest.param(encode(".tiff", noise(H, W)), id="tiff"),
        pytest.param(b"GIF89a" + bytes(20), id="gif"),
    ]


@pytest.mark.parametrize("data", not_images())
def test_header_parser_refuses_what_it_cannot_read(data):
    with pytest.raises(DataError, match="cannot be decoded"):
        encoded_image_size(data, "frame x")


def test_every_truncated_header_is_a_data_error():
    for data in (insert_after_soi(encode(".jpg", noise(H, W)), EXIF), encode(".png", noise(H, W))):
        for n in range(len(data)):
            try:
                size = encoded_image_size(data[:n])
            except DataError:
                continue
            assert size == (W, H)  # only once the whole header is there


def test_decode_image_checks_the_header_before_decoding(bombs, monkeypatch):
    monkeypatch.setattr(sequence.cv2, "imdecode", lambda *a: pytest.fail("decoded an oversized image"))
    for data in bombs.values():
        with pytest.raises(DataError, match="limit per side"):
            decode_image(data, "frame x", max_side=4096)


# ------------------------------------------------------------------------------------------------ frames


def K_of(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def query_frame(frame_id: str = "q0", image: bytes | None = None, **K) -> pb.Frame:
    data = image if image is not None else encode(".jpg", noise(H, W))
    return make_frame(data, K_of(**K), frame_id, size=(W, H))


def scan_frame(n: int, frame_id: str | None = None, image: bytes | None = None, **K) -> pb.Frame:
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 2.0 + 0.1 * n]
    data = image if image is not None else encode(".jpg", noise(H, W))
    return make_frame(data, K_of(**K), f"s{n}" if frame_id is None else frame_id, size=(W, H), pose=pose)


def scan_header(object_id: str = "new-obj", **fields) -> pb.ScanHeader:
    return pb.ScanHeader(object_id=object_id, box=pb.Box3D(min=[-1, -1, -1], max=[1, 1, 1]), **fields)


def upload(client: OnePoseClient, header: pb.ScanHeader, frames, timeout: float | None = None):
    def requests():
        yield pb.UploadScanRequest(header=header)
        for f in frames:
            yield pb.UploadScanRequest(frame=f)

    return client.mapper.UploadScan(requests(), metadata=client.metadata, timeout=timeout)


def localize(client: OnePoseClient, object_id: str, frame: pb.Frame, timeout=None, **options):
    request = pb.LocalizeRequest(object_id=object_id, frame=frame, options=pb.LocalizeOptions(**options))
    return client.localizer.Localize(request, metadata=client.metadata, timeout=timeout)


def stream(client: OnePoseClient, object_ids, frames, timeout=None, **options):
    def requests():
        config = pb.StreamConfig(object_ids=object_ids, options=pb.LocalizeOptions(**options))
        yield pb.StreamPosesRequest(config=config)
        for f in frames:
            yield pb.StreamPosesRequest(frame=f)

    return list(client.localizer.StreamPoses(requests(), metadata=client.metadata, timeout=timeout))


def rpc_error(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value


def assert_refused(call, code: grpc.StatusCode, *texts: str) -> str:
    error = rpc_error(call)
    details = error.details() or ""
    assert error.code() == code, (error.code(), details[:300])
    for text in texts:
        assert text in details, details
    assert len(details) <= MAX_MESSAGE_CHARS
    return details


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    """Both servers on a fresh store holding one published (random, well-formed) object 'obj-a'."""
    s = Services(base_config("file://" + str(tmp_path_factory.mktemp("validation") / "store")))
    publish_object(s.mapper_service.store, "obj-a", bundle_to_bytes(make_bundle()), BOX)
    yield s
    s.stop()


# --------------------------------------------------------------------------------------- item 4: bombs


BOMB_RPCS = ["localize", "stream", "upload"]


def send_bomb(client: OnePoseClient, rpc: str, image: bytes, timeout: float | None = None):
    if rpc == "localize":
        return localize(client, "obj-a", query_frame(image=image), timeout=timeout)
    if rpc == "stream":
        return stream(client, ["obj-a"], [query_frame(image=image)], timeout=timeout)
    return upload(client, scan_header("bomb"), [scan_frame(0), scan_frame(1, image=image)], timeout=timeout)


@pytest.mark.parametrize("rpc", BOMB_RPCS)
def test_huge_images_refused_without_decoding(services, bombs, rpc, monkeypatch):
    """The frame declares a small size; its bytes claim 20000 or 30000 px a side."""
    decoded: list[int] = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(buf, flags))
    for name, image in bombs.items():
        assert_refused(
            lambda image=image: send_bomb(services.client, rpc, image, timeout=60),
            grpc.StatusCode.INVALID_ARGUMENT,
            "over the 4096 px limit per side",
        )
        assert len(image) not in decoded, f"{name} was decoded before its size was checked"
    assert services.mapper_service.store.list(catalog.object_prefix("bomb")) == []


def vm_peak_bytes(pid: int) -> int:
    """Peak resident memory (VmHWM) of a process."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    pytest.skip("no VmHWM in /proc (not Linux)")


SERVE = """
import sys
from onepose.core.bundle import bundle_to_bytes
from onepose.core.sequence import Box3D
import numpy as np
from tests.helpers.bundles import make_bundle
from tests.helpers.services import Services, base_config, publish_object

s = Services(base_config(sys.argv[1]))
box = Box3D(-np.ones(3), np.ones(3))
publish_object(s.mapper_service.store, "obj-a", bundle_to_bytes(make_bundle()), box)
print(s.mapper.port, s.localizer.port, flush=True)
sys.stdin.read()  # until the test closes our stdin
s.stop()
"""


def test_huge_images_cost_the_server_no_memory(tmp_path, bombs):
    """Peak resident memory of a server process across every bomb on every RPC: the decode of one would
    add 1.2 to 5.4 GB; the refusals must add less than 200 MB (request buffers), each within seconds."""
    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc")
    child = subprocess.Popen(
        [sys.executable, "-c", SERVE, "file://" + str(tmp_path / "store")],
        cwd=REPO,
        env={**os.environ, "TQDM_DISABLE": "1"},
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        ports = child.stdout.readline().split()
        assert len(ports) == 2, f"the server process did not start (exit {child.poll()})"
        mapper_port, localizer_port = map(int, ports)
        client = OnePoseClient(f"127.0.0.1:{mapper_port}", f"127.0.0.1:{localizer_port}", token=TOKEN)
        # warm up every RPC with a small, valid but refused frame, so their first-call costs are not counted
        for rpc in BOMB_RPCS:
            assert_refused(
                lambda rpc=rpc: send_bomb(client, rpc, encode(".jpg", noise(H + 1, W))),
                grpc.StatusCode.INVALID_ARGUMENT,
                "declares",
            )
        before = vm_peak_bytes(child.pid)
        for rpc in BOMB_RPCS:
            for image in bombs.values():
                t0 = time.monotonic()
                assert_refused(
                    lambda image=image, rpc=rpc: send_bomb(client, rpc, image, timeout=30),
                    grpc.StatusCode.INVALID_ARGUMENT,
                    "limit per side",
                )
                # generous: the decode it replaces took 7 to 12 s; this bounds a hang, it is no benchmark
                assert time.monotonic() - t0 < 5
        grown = vm_peak_bytes(child.pid) - before
        assert grown < 200 * 2**20, f"peak resident memory grew by {grown / 2**20:.0f} MB"
        client.close()
    finally:
        child.stdin.close()
        try:
            child.wait(30)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


# --------------------------------------------------------------------------- item 9: what messages show


def assert_no_internals(details: str, services: Services) -> None:
    root = str(services.mapper_service.store.root)
    for leak in ("objects/", "manifest", "no such key", ".safetensors", root, tempfile.gettempdir() + "/"):
        assert leak not in details, (leak, details)


def test_not_found_names_the_object_not_its_storage(services):
    client = services.client
    calls = [
        lambda: client.get_object("nope"),
        lambda: client.delete_object("nope"),
        lambda: client.remap_object("nope"),
        lambda: localize(client, "nope", query_frame()),
        lambda: stream(client, ["nope"], [query_frame()]),
    ]
    for call in calls:
        details = assert_refused(call, grpc.StatusCode.NOT_FOUND, "'nope'")
        assert_no_internals(details, services)


def test_bundle_missing_from_the_store_is_not_found_without_its_key(services):
    store = services.mapper_service.store
    publish_object(store, "no-bundle", bundle_to_bytes(make_bundle()), BOX)
    store.delete_prefix(catalog.bundle_key("no-bundle", 1))
    details = assert_refused(
        lambda: localize(services.client, "no-bundle", query_frame()), grpc.StatusCode.NOT_FOUND, "no-bundle"
    )
    assert_no_internals(details, services)


def long_input_calls(client: OnePoseClient) -> list:
    """(RPC, field, call) with a 100,000-character value in the field."""
    mapper, md = client.mapper, client.metadata
    return [
        ("GetObject", "object_id", lambda: client.get_object(LONG)),
        ("DeleteObject", "object_id", lambda: client.delete_object(LONG)),
        ("RemapObject", "object_id", lambda: client.remap_object(LONG)),
        (
            "RemapObject",
            "feature",
            lambda: mapper.RemapObject(pb.RemapObjectRequest(object_id="obj-a", feature=LONG), metadata=md),
        ),
        (
            "ListObjects",
            "page_token",
            lambda: mapper.ListObjects(pb.ListObjectsRequest(page_token=LONG), metadata=md),
        ),
        ("WatchJob", "job_id", lambda: list(client.watch_job(LONG))),
        ("UploadScan", "header.object_id", lambda: upload(client, scan_header(LONG), [scan_frame(0)])),
        ("UploadScan", "header.name", lambda: upload(client, scan_header(name=LONG), [scan_frame(0)])),
        ("UploadScan", "header.feature", lambda: upload(client, scan_header(feature=LONG), [scan_frame(0)])),
        ("UploadScan", "frame_id", lambda: upload(client, scan_header(), [scan_frame(0, frame_id=LONG)])),
        ("Localize", "object_id", lambda: localize(client, LONG, query_frame())),
        ("Localize", "frame_id", lambda: localize(client, "obj-a", query_frame(LONG))),
        ("Localize", "options.matcher", lambda: localize(client, "obj-a", query_frame(), matcher=LONG)),
        ("StreamPoses", "config.object_ids", lambda: stream(client, [LONG], [query_frame()])),
        ("StreamPoses", "config.options.matcher", lambda: stream(client, ["obj-a"], [], matcher=LONG)),
        ("StreamPoses", "frame_id", lambda: stream(client, ["obj-a"], [query_frame(LONG)])),
    ]


def test_long_input_is_refused_and_never_echoed_whole(services):
    """The whole value in the message made the status exceed the client's metadata limit: the client saw
    RESOURCE_EXHAUSTED "Stream removed" instead of INVALID_ARGUMENT."""
    for rpc, field, call in long_input_calls(services.client):
        error = rpc_error(call)
        details = error.details() or ""
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT, (rpc, field, error.code(), details[:200])
        assert field in details, (rpc, field, details)
        assert "(100000 characters)" in details and len(details) < 400, (rpc, field, details)
    assert services.mapper_service.store.list(catalog.object_prefix("new-obj")) == []


def test_failed_mapping_job_reports_no_server_path(services):
    """A stored scan that cannot be read: the job's message and the object's error name the file of the
    scan, not where the mapper downloaded it, nor the store's root or keys."""
    store, client = services.mapper_service.store, services.client
    publish_object(store, "broken-scan", bundle_to_bytes(make_bundle()), BOX)
    store.put(catalog.scan_prefix("broken-scan", 1) + "scan.json", b"{ not json")
    job = client.remap_object("broken-scan").job_id
    final = client.wait_for_job(job, progress=False, timeout=120)
    assert final.state == pb.JOB_STATE_FAILED
    assert "scan.json" in final.message and "not valid JSON" in final.message, final.message
    assert_no_internals(final.message, services)
    info = wait_until(
        lambda: (i := client.get_object("broken-scan")).error and i, timeout_s=30, what="the object's error"
    )
    assert "scan.json" in info.error and "not valid JSON" in info.error, info.error
    assert_no_internals(info.error, services)


def test_public_message_hides_paths_and_keys_and_is_bounded():
    assert redact("DataError: /tmp/scan-x-123/images/000001.jpg: image file is missing") == (
        "DataError: .../000001.jpg: image file is missing"
    )
    assert "objects/" not in redact("no such key: 'objects/x/manifest.json'")
    assert redact("invalid object id: object_id '../../etc' is not valid") == (
        "invalid object id: object_id '../../etc' is not valid"
    )
    assert (
        redact("see http://127.0.0.1:9000/bucket and a/b/c") == "see http://127.0.0.1:9000/bucket and a/b/c"
    )
    assert len(public_message("x" * 100_000)) == MAX_MESSAGE_CHARS


# ----------------------------------------------------------------------- item 10: accepted no longer


def test_unknown_box_source_is_refused(services):
    client = services.client
    assert_refused(
        lambda: localize(client, "obj-a", query_frame(), box_source=99),
        grpc.StatusCode.INVALID_ARGUMENT,
        "options.box_source",
        "99",
    )
    assert_refused(
        lambda: stream(client, ["obj-a"], [query_frame()], box_source=99),
        grpc.StatusCode.INVALID_ARGUMENT,
        "config.options.box_source",
    )
    assert_refused(
        lambda: stream(client, ["obj-a"], [query_frame()], box_source=-1),
        grpc.StatusCode.INVALID_ARGUMENT,
        "box_source",
    )


IMPLAUSIBLE = [
    pytest.param({"fx": 1e300}, "intrinsics.fx", id="fx-1e300"),
    pytest.param({"fy": 1e300}, "intrinsics.fy", id="fy-1e300"),
    pytest.param({"fx": 0.5, "fy": 0.5}, "intrinsics.fx", id="focal-below-a-pixel"),
    pytest.param({"fx": 60.0, "fy": 1000.0}, "apart", id="aspect-17x"),
    pytest.param({"cx": -1e9}, "intrinsics.cx", id="cx-minus-1e9"),
    pytest.param({"cy": 1e9}, "intrinsics.cy", id="cy-1e9"),
    pytest.param({"cx": 3.5 * W}, "intrinsics.cx", id="cx-beyond-a-width-outside"),
]


@pytest.mark.parametrize("K,field", IMPLAUSIBLE)
def test_implausible_intrinsics_are_refused(services, K, field):
    client = services.client
    assert_refused(
        lambda: localize(client, "obj-a", query_frame(**K)), grpc.StatusCode.INVALID_ARGUMENT, field
    )
    assert_refused(
        lambda: stream(client, ["obj-a"], [query_frame(**K)]), grpc.StatusCode.INVALID_ARGUMENT, field
    )
    assert_refused(
        lambda: upload(client, scan_header("bad-k"), [scan_frame(0), scan_frame(1, **K)]),
        grpc.StatusCode.INVALID_ARGUMENT,
        field,
    )
    assert services.mapper_service.store.list(catalog.object_prefix("bad-k")) == []


@pytest.mark.parametrize(
    "K",
    [
        pytest.param({}, id="nominal"),
        pytest.param({"fx": 0.1 * W, "fy": 0.1 * W}, id="wide-angle"),
        pytest.param({"fx": 40 * W, "fy": 40 * W}, id="telephoto"),
        pytest.param({"cx": -0.5 * W, "cy": 1.5 * H}, id="principal-point-outside"),
    ],
)
def test_plausible_intrinsics_are_accepted(services, K):
    response = localize(services.client, "obj-a", query_frame(**K))
    assert response.frame_id == "q0" and response.result.object_id == "obj-a"


def test_duplicate_frame_ids_in_a_scan_are_refused(services):
    frames = [scan_frame(0, "a"), scan_frame(1, "b"), scan_frame(2, "a"), scan_frame(3, "c")]
    assert_refused(
        lambda: upload(services.client, scan_header("dup"), frames),
        grpc.StatusCode.INVALID_ARGUMENT,
        "frame 2 ('a')",
        "duplicate frame_id",
        "frame 0",
    )
    assert services.mapper_service.store.list(catalog.object_prefix("dup")) == []


def test_empty_and_malformed_ids_are_invalid_not_missing(services):
    client, mapper, md = services.client, services.client.mapper, services.client.metadata
    cases = [
        (lambda: list(client.watch_job("")), "job_id is empty"),
        (lambda: list(client.watch_job("map-x/../y")), "job_id 'map-x/../y' is not valid"),
        (lambda: client.get_object(""), "object_id is empty"),
        (lambda: client.delete_object(""), "object_id is empty"),
        (lambda: mapper.RemapObject(pb.RemapObjectRequest(), metadata=md), "object_id is empty"),
        (lambda: localize(client, "", query_frame()), "object_id is empty"),
        (lambda: stream(client, ["obj-a", "Bad Id"], [query_frame()]), "config.object_ids 'Bad Id'"),
        (lambda: upload(client, scan_header(""), [scan_frame(0)]), "header.object_id is empty"),
        (lambda: mapper.ListObjects(pb.ListObjectsRequest(page_token="../x"), metadata=md), "page_token"),
    ]
    for call, text in cases:
        assert_refused(call, grpc.StatusCode.INVALID_ARGUMENT, text)
    # a well-formed id that names nothing is still NOT_FOUND
    assert_refused(
        lambda: list(client.watch_job("map-nothing-v1-00000000")),
        grpc.StatusCode.NOT_FOUND,
        "'map-nothing-v1-00000000'",
    )
