"""Handler cost of one streamed frame in the localizer, in-process (no gRPC, no threads).

    python bench/stream_frame_cost.py [--frames 2000] [--out bench/results/stream_frame_cost]

The localizer's own work per StreamPoses frame, as `LocalizerService._localize` does it for a frame that has
arrived (header checks, intrinsics, device pose, the tracker, the response): for an anchored frame of a still
phone (a device pose, the object already anchored: no decoding, no image work) and for a frame tracked by
optical flow (no device pose). The demo object is rendered and mapped once under outputs/bench-stream-frame.
What gRPC and the stream's threads add is measured by bench/loadtest.py --frames ar. Run alone on the machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import machine_info, publish_object, write_results

from onepose.core.bundle import load_bundle, save_bundle
from onepose.evaluation.viz import markdown_table
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo
from services.client.client import make_frame
from services.common.api import pb
from services.common.config import ServiceConfig
from services.common.storage import LocalStore
from services.localizer.service import LocalizerService, PendingFrame, StreamMode


def demo_case(root: Path):
    """(scan, query, bundle) of the demo object, rendered and mapped once."""
    if not (root / "bundle.safetensors").is_file():
        render_demo(root / "data", seed=0)
        save_bundle(
            build_bundle(read_scan(root / "data" / "scan"), MappingConfig()), root / "bundle.safetensors"
        )
    return (
        read_scan(root / "data" / "scan"),
        read_scan(root / "data" / "query"),
        load_bundle(root / "bundle.safetensors"),
    )


def frame_costs(service: LocalizerService, frame: pb.Frame, mode: StreamMode, frames: int) -> list[float]:
    """ms per frame of one stream sending `frame` again and again (the first 10 warm the stream up)."""
    engines: dict = {}
    out = []
    for n in range(frames + 10):
        message = pb.Frame()
        message.CopyFrom(frame)
        message.frame_id, message.timestamp = f"f{n}", n / 30
        t0 = time.perf_counter()
        service._localize(engines, ["demo"], "avg-nn", pb.BOX_SOURCE_FRAME, PendingFrame(message, t0), mode)
        out.append((time.perf_counter() - t0) * 1000)
    return out[10:]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--root", type=Path, default=Path("outputs/bench-stream-frame"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/stream_frame_cost"))
    args = parser.parse_args()
    scan, query, bundle = demo_case(args.root)
    store = LocalStore(Path(tempfile.mkdtemp(prefix="onepose-frame-cost-")))
    publish_object(store, "demo", scan, bundle)
    service = LocalizerService(ServiceConfig(), store)
    image, K, box = query.load_image(0), query.K[0], query.boxes2d[0]
    still_phone = make_frame(image, K, "f", box=box, device_pose=np.linalg.inv(query.T_cam_obj[0]))
    cases = {
        "anchored (device pose, still phone)": (still_phone, StreamMode(True, True, 60.0)),
        "tracked by flow (no device pose)": (make_frame(image, K, "f", box=box), StreamMode(True, False)),
    }
    rows, data = [], {"frames": args.frames, "cases": {}}
    for name, (frame, mode) in cases.items():
        frames = args.frames if mode.anchoring else args.frames // 10
        ms = frame_costs(service, frame, mode, frames)
        p50, p90, p99 = (float(np.percentile(ms, q)) for q in (50, 90, 99))
        rows.append({"frame": name, "frames": frames, "ms p50": p50, "ms p90": p90, "ms p99": p99})
        data["cases"][name] = {"ms": ms}
        print(rows[-1], flush=True)
    machine = machine_info()
    data["machine"] = machine
    body = markdown_table(rows, list(rows[0]))
    write_results(args.out, "results", "Handler cost of one streamed frame (in-process)", body, data, machine)
    print(body)


if __name__ == "__main__":
    main()
