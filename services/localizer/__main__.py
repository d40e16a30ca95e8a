import sys

from ..common.config import ServiceConfig
from ..common.cpus import set_passive_waits
from ..common.processes import process_count

set_passive_waits()  # before the server's imports load torch and its OpenMP runtime
config = ServiceConfig()
if process_count(config) > 1:
    from ..common.processes import serve_processes
    from ..common.server import setup_logging

    setup_logging(config.log_level)
    sys.exit(serve_processes("localizer", config, config.localizer_addr))

from .server import main  # noqa: E402

main()
