"""The mapper and localizer gRPC servers in-process on 127.0.0.1, a client for them, and published objects."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.client.client import OnePoseClient, pose_matrix
from services.common import catalog
from services.common.config import ServiceConfig
from services.common.server import RPC_TOTAL
from services.localizer.server import create_server as create_localizer
from services.mapper.server import create_server as create_mapper

TOKEN = "test-token"


def publish_object(store, object_id: str, bundle: bytes, box, version: int = 1) -> None:
    """Writes `bundle` as the published `version` of `object_id`, as a finished mapping job leaves it."""
    record = catalog.ObjectRecord(
        object_id=object_id,
        name=object_id,
        feature="xfeat",
        box_min=box.min.tolist(),
        box_max=box.max.tolist(),
    )
    record.pending_version = version
    catalog.write_record(store, record)
    catalog.publish(store, object_id, version, bundle, {"points": 1})


def base_config(store_url: str, **overrides) -> ServiceConfig:
    """Embedded queue, one test token, no metrics server, fast mapping and a short version TTL."""
    return replace(
        ServiceConfig(),
        store=store_url,
        queue="inprocess",
        auth_tokens=(TOKEN,),
        metrics_port=0,
        mapping_pair_matcher="nn",
        version_ttl_s=0.5,
        **overrides,
    )


class Services:
    """Both servers started on free ports, and a client holding the test token."""

    def __init__(self, config: ServiceConfig):
        self.config = config
        self.mapper, self.mapper_service = create_mapper(config, "127.0.0.1:0")
        self.localizer, self.localizer_service = create_localizer(config, "127.0.0.1:0")
        self.mapper.start()
        self.localizer.start()
        self.client = OnePoseClient(
            f"127.0.0.1:{self.mapper.port}", f"127.0.0.1:{self.localizer.port}", token=TOKEN
        )

    def stop(self) -> None:
        self.client.close()
        self.mapper_service.stop_reconciling()
        self.localizer.stop(grace_s=1)
        self.mapper.stop(grace_s=1)


def pose_error_cm(response_pose, T_gt) -> float:
    """Distance between the translation of a response's pose and of `T_gt`, in cm."""
    return float(np.linalg.norm(pose_matrix(response_pose)[:3, 3] - T_gt[:3, 3]) * 100)


def start_mapper_process(store_url: str, port: int, **env: str) -> subprocess.Popen:
    """`python -m services.mapper` in its own process group (as a replica is deployed) on the embedded queue,
    serving `store_url` on 127.0.0.1:port; `env` adds or overrides ONEPOSE_* variables."""
    settings = {
        "ONEPOSE_STORE": store_url,
        "ONEPOSE_QUEUE": "inprocess",
        "ONEPOSE_MAPPER_ADDR": f"127.0.0.1:{port}",
        "ONEPOSE_AUTH_TOKENS": TOKEN,
        "ONEPOSE_MAPPING_PAIR_MATCHER": "nn",
        "TQDM_DISABLE": "1",
        **env,
    }
    return subprocess.Popen(
        [sys.executable, "-m", "services.mapper"],
        cwd=Path(__file__).resolve().parents[2],
        env={**os.environ, **settings},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def finished_rpcs(method: str) -> dict[str, float]:
    """{status code name: count} of the RPCs `method` ("Service/Method", without the package) that servers
    in this process have finished, from the `onepose_rpc_total` metric."""
    service, name = method.split("/")
    counts: dict[str, float] = {}
    for metric in RPC_TOTAL.collect():
        for sample in metric.samples:
            labels = sample.labels
            ours = labels["method"] == name and labels["service"].endswith(service)
            if sample.name.endswith("_total") and ours:
                counts[labels["code"]] = counts.get(labels["code"], 0) + sample.value
    return counts
