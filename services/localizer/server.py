"""Build and run the localizer server from a ServiceConfig."""

from __future__ import annotations

import logging

from ..common.config import ServiceConfig
from ..common.server import GrpcServer, setup_logging, start_metrics
from ..common.storage import store_from_url
from .service import LocalizerService, add_to_server

log = logging.getLogger("onepose.localizer")


def create_server(config: ServiceConfig, address: str | None = None) -> tuple[GrpcServer, LocalizerService]:
    service = LocalizerService(config, store_from_url(config.store))
    server = GrpcServer(config, address or config.localizer_addr, ["onepose.v1.Localizer"], service.ready)
    add_to_server(service, server.server)
    return server, service


def main() -> None:
    config = ServiceConfig()
    setup_logging(config.log_level)
    start_metrics(config.metrics_port)
    server, _ = create_server(config)
    server.start()
    log.info("localizer serving", extra={"fields": {"port": server.port, **config.describe()}})
    server.wait_for_signal()
