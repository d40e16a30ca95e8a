"""Service configuration, from environment variables only. Every variable is listed here, with its default."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields

MiB = 1024 * 1024


def _env(name: str, default: str) -> str:
    return os.environ.get(name, default)


@dataclass(frozen=True)
class ServiceConfig:
    # storage: file:///abs/path (embedded default) or s3://bucket/prefix (endpoint: ONEPOSE_S3_ENDPOINT)
    store: str = field(
        default_factory=lambda: _env("ONEPOSE_STORE", "file://" + os.path.abspath("outputs/store"))
    )
    # job queue: inprocess (embedded default: jobs run in the mapper process) or redis://host:port/db (RQ workers)
    queue: str = field(default_factory=lambda: _env("ONEPOSE_QUEUE", "inprocess"))
    # comma-separated bearer tokens; empty disables authentication (local use only)
    auth_tokens: tuple[str, ...] = field(
        default_factory=lambda: tuple(
            t.strip() for t in _env("ONEPOSE_AUTH_TOKENS", "").split(",") if t.strip()
        )
    )
    mapper_addr: str = field(default_factory=lambda: _env("ONEPOSE_MAPPER_ADDR", "0.0.0.0:50051"))
    localizer_addr: str = field(default_factory=lambda: _env("ONEPOSE_LOCALIZER_ADDR", "0.0.0.0:50052"))
    metrics_port: int = field(
        default_factory=lambda: int(_env("ONEPOSE_METRICS_PORT", "0"))
    )  # 0: no metrics endpoint
    cache_bytes: int = field(default_factory=lambda: int(_env("ONEPOSE_CACHE_BYTES", str(2048 * MiB))))
    max_message_bytes: int = field(
        default_factory=lambda: int(_env("ONEPOSE_MAX_MESSAGE_BYTES", str(8 * MiB)))
    )
    max_frame_side: int = field(default_factory=lambda: int(_env("ONEPOSE_MAX_FRAME_SIDE", "4096")))
    max_streams: int = field(default_factory=lambda: int(_env("ONEPOSE_MAX_STREAMS", "16")))
    max_stream_objects: int = field(default_factory=lambda: int(_env("ONEPOSE_MAX_STREAM_OBJECTS", "4")))
    max_scan_frames: int = field(default_factory=lambda: int(_env("ONEPOSE_MAX_SCAN_FRAMES", "2000")))
    max_scan_bytes: int = field(default_factory=lambda: int(_env("ONEPOSE_MAX_SCAN_BYTES", str(2048 * MiB))))
    version_ttl_s: float = field(default_factory=lambda: float(_env("ONEPOSE_VERSION_TTL_S", "2.0")))
    workers: int = field(default_factory=lambda: int(_env("ONEPOSE_GRPC_WORKERS", "32")))
    grace_s: float = field(default_factory=lambda: float(_env("ONEPOSE_SHUTDOWN_GRACE_S", "20")))
    # mapping pair matcher override (lighterglue | lightglue | nn); empty: the feature's default
    mapping_pair_matcher: str = field(default_factory=lambda: _env("ONEPOSE_MAPPING_PAIR_MATCHER", ""))
    job_retries: int = field(default_factory=lambda: int(_env("ONEPOSE_JOB_RETRIES", "2")))
    log_level: str = field(default_factory=lambda: _env("ONEPOSE_LOG_LEVEL", "INFO"))

    def describe(self) -> dict:
        """The configuration for logs, tokens redacted."""
        return {
            f.name: (
                "<redacted>" if f.name == "auth_tokens" and getattr(self, f.name) else getattr(self, f.name)
            )
            for f in fields(self)
        }
