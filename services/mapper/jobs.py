"""The mapping job, run by the in-process queue or by RQ workers on other machines."""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable

from onepose.core.bundle import bundle_to_bytes
from onepose.features.extractors import FeatureConfig
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan

from ..common import catalog
from ..common.config import ServiceConfig
from ..common.storage import store_from_url

log = logging.getLogger("onepose.mapper.jobs")


def map_object(
    progress: Callable[[str, float, str], None],
    store_url: str,
    object_id: str,
    version: int,
    scan_version: int,
    feature: str,
    pair_matcher: str = "",
) -> dict:
    """Build `version` of an object from the scan stored with `scan_version`, then publish it.

    Safe to run again after a crash: the bundle key is overwritten atomically and the manifest is
    only updated once the bundle is complete.
    """
    # the S3 endpoint of the process running the job (the mapper, or a worker elsewhere), not the submitter's
    store = store_from_url(store_url, ServiceConfig().s3_endpoint)
    record = catalog.read_record(store, object_id)
    record.status = catalog.ObjectStatus.MAPPING
    catalog.write_record(store, record)
    progress("download", 0.0, f"fetching scan v{scan_version}")
    scan_dir = catalog.download_scan(store, object_id, scan_version)
    t0 = time.perf_counter()
    try:
        seq = read_scan(scan_dir)
        config = MappingConfig(
            features=FeatureConfig(feature),
            pair_matcher=PairMatcherConfig(pair_matcher) if pair_matcher else None,
        )
        bundle = build_bundle(seq, config, lambda stage, f: progress(stage, 0.05 + 0.9 * f, stage))
        stats = {**bundle.mapping_stats, "frames": len(seq), "mapping_seconds": time.perf_counter() - t0}
        progress("publishing", 0.97, f"{stats['points']} points")
        catalog.publish(store, object_id, version, bundle_to_bytes(bundle), stats)
    except Exception as e:
        record = catalog.read_record(store, object_id)
        record.status, record.error = (
            (catalog.ObjectStatus.READY if record.version else catalog.ObjectStatus.FAILED),
            f"mapping v{version} failed: {e}",
        )
        catalog.write_record(store, record)
        raise
    finally:
        shutil.rmtree(scan_dir, ignore_errors=True)
    log.info("published", extra={"fields": {"object_id": object_id, "version": version, **stats}})
    progress("done", 1.0, f"published v{version}")
    return {"object_id": object_id, "version": version, "points": stats["points"]}
