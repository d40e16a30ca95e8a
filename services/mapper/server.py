"""Build and run the mapper server from a ServiceConfig."""

from __future__ import annotations

from ..common.config import ServiceConfig
from ..common.jobs import queue_from_url
from ..common.server import GrpcServer, serve
from ..common.storage import store_from_url
from .service import MapperService, add_to_server


def create_server(config: ServiceConfig, address: str | None = None) -> tuple[GrpcServer, MapperService]:
    store = store_from_url(config.store, config.s3_endpoint)
    service = MapperService(
        config, store, queue_from_url(config.queue, config.job_modules, config.job_timeout_s)
    )
    service.start_reconciling()
    server = GrpcServer(config, address or config.mapper_addr, ["onepose.v1.Mapper"], service.ready)
    add_to_server(service, server.server)
    return server, service


def main() -> None:
    service = serve("mapper", create_server)
    service.close()
