"""What a pose stream's transport costs on this machine, without any pose work: gRPC's thread-per-RPC server
against its asyncio server, for N streams x F fps of small AR-session messages (a frame without its image,
answered with a pose), on 127.0.0.1.

    python bench/transport.py --out bench/results/transport [--configs 32x30 64x30] [--duration 15]

Servers (each in a process of its own, answering every frame with a fixed pose):
- threads-direct: grpc.server; the handler reads its requests itself (no read-ahead: a busy stream could not
  skip the frames that queued meanwhile);
- threads-read-ahead: grpc.server; each stream reads ahead on a thread of its own and hands frames to its
  handler through a condition variable (the localizer's design before it moved to asyncio);
- asyncio: grpc.aio.server; the localizer's own StreamInbox reads ahead in a task on the event loop.

The clients are the load test's (`services.client.loadtest.run_stream`, one connection per stream, one asyncio
loop). Prints a markdown table and writes OUT/results.json with the machine info.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import threading
import time
from collections import deque
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
from common import REPO, cpu_seconds, machine_info, write_results

from onepose.evaluation.viz import markdown_table
from services.client.loadtest import StreamPlan, run_stream
from services.common.api import pb, pb_grpc

SERVERS = ("threads-direct", "threads-read-ahead", "asyncio")


def answer(frame: pb.Frame) -> pb.StreamPosesResponse:
    pose = pb.Pose(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1], translation=[0, 0, 1])
    result = pb.PoseResult(status=pb.POSE_STATUS_OK, source=pb.POSE_SOURCE_ANCHORED, pose=pose)
    return pb.StreamPosesResponse(frame_id=frame.frame_id, status=pb.POSE_STATUS_OK, results=[result])


class DirectServicer(pb_grpc.LocalizerServicer):
    def StreamPoses(self, requests, context):
        for request in requests:
            if request.WhichOneof("item") == "frame":
                yield answer(request.frame)


class ReadAheadServicer(pb_grpc.LocalizerServicer):
    def StreamPoses(self, requests, context):
        cond, pending, state = threading.Condition(), deque(), {"closed": False}

        def read():
            for request in requests:
                with cond:
                    pending.append(request)
                    cond.notify()
            with cond:
                state["closed"] = True
                cond.notify()

        threading.Thread(target=read, daemon=True).start()
        while True:
            with cond:
                cond.wait_for(lambda: pending or state["closed"], 1.0)
                batch, closed = list(pending), state["closed"]
                pending.clear()
            for request in batch:
                if request.WhichOneof("item") == "frame":
                    yield answer(request.frame)
            if closed and not batch:
                return


class AsyncServicer(pb_grpc.LocalizerServicer):
    async def StreamPoses(self, requests, context):
        from services.localizer.service import StreamInbox

        inbox = StreamInbox(requests, idle_timeout_s=60, keep=4)
        try:
            await inbox.config()
            while True:
                _, pending, closed = await inbox.take()
                for frame in pending:
                    yield answer(frame.frame)
                if closed:
                    return
        finally:
            inbox.close()


def serve(kind: str, port: int) -> None:
    if kind == "asyncio":

        async def run():
            server = grpc.aio.server()
            pb_grpc.add_LocalizerServicer_to_server(AsyncServicer(), server)
            server.add_insecure_port(f"127.0.0.1:{port}")
            await server.start()
            await server.wait_for_termination()

        asyncio.run(run())
        return
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=200))
    servicer = DirectServicer() if kind == "threads-direct" else ReadAheadServicer()
    pb_grpc.add_LocalizerServicer_to_server(servicer, server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


async def one_stream(port: int, plan: StreamPlan, name: str):
    options = [("grpc.use_local_subchannel_pool", 1)]
    async with grpc.aio.insecure_channel(f"127.0.0.1:{port}", options=options) as channel:
        return await run_stream(pb_grpc.LocalizerStub(channel), (), plan, name)


def measure(port: int, streams: int, fps: float, duration_s: float) -> dict:
    frame = pb.Frame(intrinsics=pb.Intrinsics(fx=500, fy=500, cx=320, cy=240), width=640, height=480)
    plan = StreamPlan("x", [frame], fps, duration_s, pb.StreamConfig(object_ids=["x"]))

    async def run():
        return await asyncio.gather(*(one_stream(port, plan, f"s{k}") for k in range(streams)))

    stats = asyncio.run(run())
    latencies = [v for s in stats for v in s.latencies_ms]
    settled = [v for s in stats for v in s.settled_latencies_ms]
    return {
        "held_fps_per_stream": len(latencies) / streams / duration_s,
        "p50_ms": float(np.percentile(latencies, 50)),
        "p99_ms": float(np.percentile(latencies, 99)),
        "p99_after_2s_ms": float(np.percentile(settled, 99)),
        "max_after_2s_ms": float(np.max(settled)),
        "errors": sum(sum(s.errors.values()) for s in stats),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path)
    parser.add_argument("--configs", nargs="*", default=["32x30", "64x30"], help="STREAMSxFPS")
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--port", type=int, default=50941)
    parser.add_argument("--servers", nargs="*", default=list(SERVERS), choices=SERVERS)
    parser.add_argument("--serve", choices=SERVERS, help=argparse.SUPPRESS)  # the server process itself
    args = parser.parse_args()
    if args.serve:
        serve(args.serve, args.port)
        return
    rows = []
    for kind in args.servers:
        command = [sys.executable, __file__, "--serve", kind, "--port", str(args.port)]
        server = subprocess.Popen(command, cwd=REPO, stderr=subprocess.DEVNULL)
        try:
            with grpc.insecure_channel(f"127.0.0.1:{args.port}") as channel:
                grpc.channel_ready_future(channel).result(timeout=120)
            for spec in args.configs:
                streams, fps = (float(v) for v in spec.split("x"))
                cpu_before, t_before = cpu_seconds([server.pid]), time.perf_counter()
                row = measure(args.port, int(streams), fps, args.duration)
                row["server_cpu_cores"] = (cpu_seconds([server.pid]) - cpu_before) / (
                    time.perf_counter() - t_before
                )
                rows.append({"server": kind, "streams x fps": spec, **row})
                print(rows[-1], flush=True)
        finally:
            server.terminate()
            server.wait()
    table = markdown_table(rows, list(rows[0]))
    print(table)
    if args.out:
        title = "Pose-stream transport alone (loopback, frames without images answered with a fixed pose)"
        write_results(args.out, "results", title, table, {"machine": machine_info(), "rows": rows})


if __name__ == "__main__":
    main()
