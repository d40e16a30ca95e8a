"""Load test of a local localizer on 127.0.0.1: streams x fps held, latency percentiles, per-frame cost split.

    python bench/loadtest.py --out bench/results/loadtest [--configs 1x5 2x5 4x5 ...] [--duration 20]
    python bench/loadtest.py --frames video --out bench/results/loadtest_video \
        --configs 1x15 2x15 4x15 8x15 16x15 1x30 4x30 8x30 4x15:estimate
    python bench/loadtest.py --frames ar --out bench/results/loadtest_ar --configs 8x30 16x30 32x30 48x30
    python bench/loadtest.py --frames video --out bench/results/loadtest_video_processes --configs 4x15 8x15 \
        --processes 1 2

--frames demo (default): the demo object's query frames (PNG, with the renderer's 2D boxes: every frame a
  different viewpoint, so most are estimated). video: tracked streams of a rendered hand-held video
  (JPEG, quality 90, no boxes: the localizer detects, then tracks; each stream loops over the video).
  ar: AR-session streams, each a still phone (one JPEG frame with its device pose, stamped with the send
  time): after three frames the object is anchored and frames need no image work, and checks run on the
  localizer's background check workers (ONEPOSE_FLOW_CHECK_WORKERS, ONEPOSE_VERIFY_WORKERS).
  --ar-images on-demand: a frame carries its image only when the last result asked for it
  (PoseResult.needs_image), as a bandwidth-minded AR client sends; mixed: every other stream does, the
  others send every image (a fleet of both kinds of client: do both get their checks?).

Renders and maps the demo object once (library), publishes it into a local store, starts the localizer
as a separate process (`python -m services.localizer`), then runs `services.client.loadtest` for each
STREAMSxFPS configuration (STREAMSxFPS:estimate: every frame estimated, no tracking), once per localizer
process count of --processes. Every stream has a connection of its own, as phones do, and all start at once
(--ramp S: one after another, evenly over S seconds); "p99 after 2 s" leaves out the frames of each stream's
first 2 s (locating the object). Answered poses are scored against the frames' true poses (5cm5deg over
answered frames; a frame answered without a pose counts as wrong; "of sent": right poses among the frames
sent, and those answered within 100 ms, what a live client can use); the localizer's CPU (cores busy) and
RSS are read from /proc. Prints a markdown table and writes OUT/results.json with the machine info.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import numpy as np
from common import REPO, cpu_seconds, machine_info, proc_stat, publish_object, write_results
from grpc_health.v1 import health_pb2, health_pb2_grpc

from onepose.evaluation.viz import markdown_table
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo
from onepose.synthetic.video import VideoConfig, render_video_case
from services.client.client import OnePoseClient, make_frame, sequence_frames
from services.client.loadtest import SETTLED_S, TIMELY_MS, loadtest
from services.common.api import pb
from services.common.storage import LocalStore


def server_pids(pid: int) -> list[int]:
    """The server and its child processes (a localizer of several processes)."""
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int(proc_stat(int(entry.name))[1]) == pid:
                    children.append(int(entry.name))
            except (OSError, IndexError):  # it ended meanwhile
                pass
    return [pid, *children]


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1])
    return total / 1024


def wait_serving(address: str, timeout_s: float = 120) -> None:
    deadline = time.time() + timeout_s
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.time() < deadline:
            try:
                if (
                    stub.Check(health_pb2.HealthCheckRequest(), timeout=2).status
                    == health_pb2.HealthCheckResponse.SERVING
                ):
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.5)
    raise TimeoutError(f"localizer at {address} did not become SERVING")


ON_DEMAND_SHARE = {"always": 0.0, "on-demand": 1.0, "mixed": 0.5}  # --ar-images: streams sending on demand


def fmt_pair(a: float | None, b: float | None) -> str:
    return " / ".join("-" if v is None else f"{v:.1f}" for v in (a, b))


def table_row(spec: str, processes: int, r: dict) -> dict:
    s = r["server_stage_ms_p50"]
    sent = max(1, r["sent"])
    return {
        "streams x fps": spec,
        "localizer processes": processes,
        "held fps/stream": r["achieved_fps_per_stream"],
        "p50 ms": r["latency_ms"]["p50"],
        "p95 ms": r["latency_ms"]["p95"],
        "p99 ms": r["latency_ms"]["p99"],
        f"p99 ms after {SETTLED_S:g} s": r["settled_latency_ms"]["p99"],
        "p99 ms, device-pose frames": r["image_free_latency_ms"]["p99"],
        "first pose s p50 / max": fmt_pair(r["first_pose_s"]["p50"], r["first_pose_s"]["max"]),
        "steady from s": r["steady"]["since_s"],
        "steady p50 / p99 ms": fmt_pair(r["steady"]["latency_ms"]["p50"], r["steady"]["latency_ms"]["p99"]),
        "steady skipped / images %": fmt_pair(
            100 * r["steady"]["skipped"] / max(1, r["steady"]["sent"]),
            100 * r["steady"]["images_sent"] / max(1, r["steady"]["sent"]),
        ),
        "skipped %": 100 * r["skipped"] / sent,
        "images sent %": 100 * r["images_sent"] / sent,
        "lost %": 100 * r["lost"] / sent,
        "5cm5deg": (r["accuracy"] or {}).get("5cm5deg"),
        "5cm5deg of sent": (r["accuracy"] or {}).get("5cm5deg_of_sent"),
        f"5cm5deg of sent within {TIMELY_MS} ms": (r["accuracy"] or {}).get(
            f"5cm5deg_of_sent_within_{TIMELY_MS}ms"
        ),
        **{
            f"{kind} streams: images/s, anchored share": fmt_pair(
                g["images_sent_per_s_per_stream"], g["anchored_share"] and 100 * g["anchored_share"]
            )
            + " %"
            for kind, g in r["by_images"].items()
            if len(r["by_images"]) > 1
        },
        "server p50 ms": r["server_total_ms"]["p50"],
        "server p99 ms": r["server_total_ms"]["p99"],
        "sources": ", ".join(f"{k} {v}" for k, v in sorted(r["sources"].items())),
        "errors": sum(r["errors"].values()),
        "decode": s["decode"],
        "wait": s["wait"],
        "features": s["features"],
        "matching": s["matching"],
        "pnp": s["pnp"],
        "flow": s["flow"],
        "transport+queue": r["transport_ms_p50"],
        "server CPU cores": r["server_cpu_cores"],
        "load generator CPU cores": r["client_cpu_cores"],
        "server RSS MB": r["server_rss_mb"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/loadtest"))
    parser.add_argument(
        "--configs", nargs="*", default=["1x2", "1x5", "1x10", "2x5", "4x5"], help="STREAMSxFPS"
    )
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument(
        "--ramp",
        type=float,
        default=0.0,
        help="start the streams evenly over this many s, each then running --duration (0: all at once)",
    )
    parser.add_argument("--port", type=int, default=50952)
    parser.add_argument(
        "--verify-interval", type=float, default=0.0, help="AR streams' check interval in s (0: the server's)"
    )
    parser.add_argument("--frames", choices=["demo", "video", "ar"], default="demo")
    parser.add_argument(
        "--ar-images",
        choices=list(ON_DEMAND_SHARE),
        default="always",
        help="ar: every frame carries its image, or only those a result asked for (needs_image), or half the "
        "streams each",
    )
    parser.add_argument(
        "--processes",
        nargs="*",
        type=int,
        default=[1],
        help="localizer processes (ONEPOSE_LOCALIZER_PROCESSES): every config runs once per count",
    )
    parser.add_argument(
        "--server-env",
        nargs="*",
        default=[],
        metavar="ONEPOSE_X=V",
        help="settings of the localizer under test, e.g. ONEPOSE_STREAM_CATCH_UP_FRAMES=0",
    )
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="onepose-loadtest-"))
    if args.frames == "video":
        video = VideoConfig(frames=150, cut_at=None)
        scan_dir, query_dir = render_video_case(work / "data", "box", 0, video)
    else:
        scan_dir, query_dir = render_demo(work / "data", seed=0)
    scan, query = read_scan(scan_dir), read_scan(query_dir)
    store = LocalStore(work / "store")
    publish_object(store, "demo-object", scan, build_bundle(scan, MappingConfig()))

    address = f"127.0.0.1:{args.port}"
    max_streams = max(16, *(int(spec.split("x")[0]) for spec in args.configs))
    env = {
        **os.environ,
        "ONEPOSE_STORE": f"file://{work / 'store'}",
        "ONEPOSE_LOCALIZER_ADDR": address,
        "ONEPOSE_AUTH_TOKENS": "bench",
        "ONEPOSE_LOG_LEVEL": "WARNING",
        # every configured stream is admitted: the limits are what is measured, not the stream caps
        "ONEPOSE_MAX_STREAMS": str(max_streams),
        "ONEPOSE_MAX_OPEN_STREAMS": str(max_streams),
        **dict(setting.split("=", 1) for setting in args.server_env),
    }
    box_source = pb.BOX_SOURCE_FRAME
    frames = list(sequence_frames(query, with_pose=False))
    truth = list(query.T_cam_obj)  # of each frame: answered poses are scored against it
    if args.frames == "video":
        box_source = pb.BOX_SOURCE_UNSPECIFIED
        frames = [make_frame(query.load_image(i), query.K[i], f"v{i}") for i in range(len(query))]
    if args.frames == "ar":
        T_world_cam = np.linalg.inv(query.T_cam_obj[0])  # the world: the object's frame
        frames = [
            make_frame(query.load_image(0), query.K[0], "ar", box=query.boxes2d[0], device_pose=T_world_cam)
        ]
        truth = truth[:1]
    rows, results = [], []
    for processes in args.processes:
        server_env = {**env, "ONEPOSE_LOCALIZER_PROCESSES": str(processes)}
        server = subprocess.Popen([sys.executable, "-m", "services.localizer"], cwd=REPO, env=server_env)
        try:
            wait_serving(address)
            with OnePoseClient(None, address, token="bench") as client:
                loadtest(
                    client, "demo-object", frames, 1, 2, 3, box_source=box_source
                )  # warm-up: cache load, allocator
                for spec in args.configs:
                    shape, _, how = spec.partition(":")
                    streams, fps = (float(v) for v in shape.split("x"))
                    pids = server_pids(server.pid)
                    cpu_before, t_before = cpu_seconds(pids), time.perf_counter()
                    client_cpu_before = time.process_time()
                    r = loadtest(
                        client,
                        "demo-object",
                        frames,
                        int(streams),
                        fps,
                        args.duration,
                        box_source=box_source,
                        disable_tracking=how == "estimate",
                        truth=truth,
                        verify_interval_s=args.verify_interval,
                        on_demand_share=ON_DEMAND_SHARE[args.ar_images],
                        ramp_s=args.ramp,
                    )
                    r["mode"] = how or "tracking"
                    wall = time.perf_counter() - t_before
                    r["server_cpu_cores"] = (cpu_seconds(pids) - cpu_before) / wall
                    r["client_cpu_cores"] = (time.process_time() - client_cpu_before) / wall
                    r["localizer_processes"] = processes
                    r["server_rss_mb"] = rss_mb(pids)
                    results.append(r)
                    rows.append(table_row(spec, processes, r))
                    print(markdown_table(rows[-1:], list(rows[-1])), flush=True)
        finally:
            server.terminate()
            server.wait(timeout=60)
    table = markdown_table(rows, list(rows[0]))
    machine = machine_info()
    write_results(
        args.out,
        "results",
        f"Localizer load test (loopback, {env.get('ONEPOSE_DEFAULT_MATCHER') or 'avg-nn'}, "
        + {
            "demo": "640x480 PNG frames with the renderer's 2D boxes)",
            "video": "tracked streams of a 150-frame hand-held video, 640x480 JPEG, no boxes)",
            "ar": "AR-session streams: one 640x480 JPEG frame with its device pose, a still phone)",
        }[args.frames],
        table,
        {"machine": machine, "duration_s": args.duration, "ramp_s": args.ramp, "runs": results},
        machine,
        "Stage columns are server p50 ms per frame; "
        "transport+queue = client p50 round trip - server p50 total. "
        + (
            f"The streams start one after another over {args.ramp:g} s; "
            if args.ramp
            else "All streams start at once, so each first waits for an estimate behind the others' (first "
            "pose); "
        )
        + "steady columns are over the frames sent once every stream had its first pose.",
    )
    print(table)


if __name__ == "__main__":
    main()
