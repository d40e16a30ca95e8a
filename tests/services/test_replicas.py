"""Two localizer replicas over one store, as deployed (each with its own bundle cache and shared engines):
both serve the published version, both move to a new version within the version TTL, both stop serving a
deleted object; on the file store and on the S3 test server."""

from __future__ import annotations

from dataclasses import replace

import grpc
import numpy as np
import pytest

from onepose.core.bundle import bundle_to_bytes
from services.client.client import OnePoseClient, make_frame
from services.common import catalog
from services.common.api import pb
from services.common.storage import LocalStore, S3Store
from services.localizer.server import create_server as create_localizer
from tests.helpers.bundles import make_bundle
from tests.helpers.net import free_port
from tests.helpers.services import TOKEN, base_config, publish_object
from tests.helpers.wait import wait_until


def frame() -> pb.Frame:
    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    return make_frame(image, np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]), "0")


@pytest.fixture(params=["file", "s3"])
def store_and_url(request, tmp_path):
    if request.param == "file":
        return LocalStore(tmp_path / "store"), "file://" + str(tmp_path / "store"), None
    endpoint, bucket = request.getfixturevalue("s3_endpoint"), request.getfixturevalue("s3_bucket")
    return S3Store(bucket, endpoint_url=endpoint), f"s3://{bucket}", endpoint


def served_version(client: OnePoseClient, object_id: str) -> int | str:
    try:
        return client.localize(object_id, frame(), timeout=30).result.object_version
    except grpc.RpcError as e:
        return e.code().name


def test_two_localizers_follow_publishes_and_deletes(store_and_url):
    store, url, endpoint = store_and_url
    bundle = make_bundle(0)
    publish_object(store, "mug", bundle_to_bytes(bundle), bundle.box, version=1)
    config = replace(base_config(url), version_ttl_s=0.3, s3_endpoint=endpoint or "")
    servers, clients = [], []
    try:
        for _ in range(2):
            server, _service = create_localizer(config, "127.0.0.1:0")
            server.start()
            servers.append(server)
            clients.append(OnePoseClient(f"127.0.0.1:{free_port()}", f"127.0.0.1:{server.port}", token=TOKEN))
        assert [served_version(c, "mug") for c in clients] == [1, 1]
        publish_object(store, "mug", bundle_to_bytes(make_bundle(1)), bundle.box, version=2)
        wait_until(lambda: [served_version(c, "mug") for c in clients] == [2, 2], 20, "both replicas on v2")
        store.delete_prefix(catalog.object_prefix("mug"))
        wait_until(
            lambda: [served_version(c, "mug") for c in clients] == ["NOT_FOUND", "NOT_FOUND"],
            20,
            "both replicas to forget the deleted object",
        )
    finally:
        for client in clients:
            client.close()
        for server in servers:
            server.stop(grace_s=1)
