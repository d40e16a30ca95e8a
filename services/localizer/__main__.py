from ..common.cpus import set_passive_waits

set_passive_waits()  # before the server's imports load torch and its OpenMP runtime

from .server import main  # noqa: E402

main()
