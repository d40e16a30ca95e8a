"""Build and run the localizer server from a ServiceConfig."""

from __future__ import annotations

from ..common.config import ServiceConfig
from ..common.server import AsyncGrpcServer, serve
from ..common.storage import store_from_url
from .service import STREAM_POSES_METHOD, LocalizerService, add_to_server


def create_server(
    config: ServiceConfig, address: str | None = None
) -> tuple[AsyncGrpcServer, LocalizerService]:
    service = LocalizerService(config, store_from_url(config.store, config.s3_endpoint))
    server = AsyncGrpcServer(
        config,
        address or config.localizer_addr,
        ["onepose.v1.Localizer"],
        service.ready,
        idle_limited_by_handler=[STREAM_POSES_METHOD],
    )
    add_to_server(service, server.server)
    return server, service


def main() -> None:
    serve("localizer", create_server)
