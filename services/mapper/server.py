"""Build and run the mapper server from a ServiceConfig."""

from __future__ import annotations

import logging

from ..common.config import ServiceConfig
from ..common.jobs import queue_from_url
from ..common.server import GrpcServer, setup_logging, start_metrics
from ..common.storage import store_from_url
from .service import MapperService, add_to_server

log = logging.getLogger("onepose.mapper")


def create_server(config: ServiceConfig, address: str | None = None) -> tuple[GrpcServer, MapperService]:
    service = MapperService(config, store_from_url(config.store), queue_from_url(config.queue))
    server = GrpcServer(config, address or config.mapper_addr, ["onepose.v1.Mapper"], service.ready)
    add_to_server(service, server.server)
    return server, service


def main() -> None:
    config = ServiceConfig()
    setup_logging(config.log_level)
    start_metrics(config.metrics_port)
    server, service = create_server(config)
    server.start()
    log.info("mapper serving", extra={"fields": {"port": server.port, **config.describe()}})
    server.wait_for_signal()
    service.queue.close()
