"""Load test of a running localizer: N concurrent StreamPoses streams at F fps for D seconds
(loopback only).

The streams run on one asyncio event loop (grpc.aio) instead of a thread or two per stream: the generator
shares the machine with the server under test on loopback, and threads contending for one interpreter lock
cost it most of a core at a few hundred frames per second."""

from __future__ import annotations

import asyncio
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import grpc
import numpy as np

from onepose.evaluation.metrics import cmdeg_success, pose_errors

from ..common.api import pb, pb_grpc
from .client import OnePoseClient, pose_matrix

SETTLED_S = 2.0  # a stream's first seconds locate the object (estimates queued behind every other stream's)
IMAGE_FREE_SOURCES = ("anchored", "predicted")  # poses from the device pose alone: no image work on the frame
TIMELY_MS = 100  # a pose that comes later than this is of little use to a live client (the p99 goal)
STAGES = ("decode", "wait", "features", "matching", "pnp", "flow", "total")  # server stages reported


@dataclass
class StreamStats:
    sent: int = 0
    images_sent: int = 0  # frames sent with their image (all unless images_on_demand)
    ok: int = 0
    not_found: int = 0
    skipped: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    latencies_by_source: dict[str, list[float]] = field(default_factory=dict)  # answered frames' pose source
    settled_latencies_ms: list[float] = field(default_factory=list)  # of frames sent SETTLED_S or more in
    answered: list[tuple[float, float]] = field(default_factory=list)  # (perf_counter when sent, latency ms)
    sent_at: list[tuple[float, bool]] = field(default_factory=list)  # (perf_counter, with image) per frame
    skipped_sent_at: list[float] = field(default_factory=list)  # perf_counter when each skipped one was sent
    started: float = 0.0  # perf_counter when its first frame was sent
    first_pose_s: float | None = None  # from the stream's first frame to the receipt of its first pose
    server_ms: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in STAGES})
    errors: Counter = field(default_factory=Counter)
    sources: Counter = field(default_factory=Counter)  # pose source of each answered frame
    # (frame index, pose or None, round trip ms or None) of each answered frame
    poses: list[tuple[int, np.ndarray | None, float | None]] = field(default_factory=list)
    images_on_demand: bool = False  # its plan's


@dataclass(frozen=True)
class StreamPlan:
    object_id: str
    frames: list[pb.Frame]
    fps: float
    duration_s: float
    config: pb.StreamConfig
    images_on_demand: bool = False  # AR frames carry their image only when the last result asked for it


async def run_stream(stub: pb_grpc.LocalizerStub, metadata, plan: StreamPlan, name: str) -> StreamStats:
    stats = StreamStats(images_on_demand=plan.images_on_demand)
    image_wanted = True  # until a result says otherwise
    # frame id -> (send time, index into frames, stream age)
    sent_at: dict[str, tuple[float, int, float]] = {}

    async def paced():
        yield pb.StreamPosesRequest(config=plan.config)
        start = stats.started = time.perf_counter()
        n = 0
        while time.perf_counter() - start < plan.duration_s:
            index = n % len(plan.frames)
            request = pb.StreamPosesRequest(frame=plan.frames[index])
            if plan.images_on_demand and not image_wanted:
                request.frame.ClearField("image")
            stats.images_sent += bool(request.frame.image)
            stats.sent_at.append((time.perf_counter(), bool(request.frame.image)))
            request.frame.frame_id = f"{name}-{n}"
            request.frame.timestamp = (
                time.time()
            )  # as a live camera stamps its frames (anchored checks go by it)
            sent_at[request.frame.frame_id] = (time.perf_counter(), index, time.perf_counter() - start)
            stats.sent += 1
            yield request
            n += 1
            await asyncio.sleep(max(0.0, start + n / plan.fps - time.perf_counter()))

    try:
        call = stub.StreamPoses(paced(), metadata=metadata, timeout=plan.duration_s + 120)
        async for response in call:
            t_sent, index, age = sent_at.pop(response.frame_id, (None, -1, 0.0))
            if response.status == pb.POSE_STATUS_SKIPPED:
                stats.skipped += 1
                if t_sent is not None:
                    stats.skipped_sent_at.append(t_sent)
                continue
            result = response.results[0]
            image_wanted = any(r.needs_image for r in response.results)
            source = pb.PoseSource.Name(result.source).removeprefix("POSE_SOURCE_").lower()
            if t_sent is not None:
                stats.latencies_ms.append((time.perf_counter() - t_sent) * 1000)
                stats.latencies_by_source.setdefault(source, []).append(stats.latencies_ms[-1])
                if age >= SETTLED_S:
                    stats.settled_latencies_ms.append(stats.latencies_ms[-1])
                stats.answered.append((t_sent, stats.latencies_ms[-1]))
            if result.status == pb.POSE_STATUS_OK and stats.first_pose_s is None:
                stats.first_pose_s = time.perf_counter() - stats.started
            stats.ok += result.status == pb.POSE_STATUS_OK
            stats.not_found += result.status == pb.POSE_STATUS_NOT_FOUND
            stats.poses.append(
                (
                    index,
                    pose_matrix(result.pose) if result.status == pb.POSE_STATUS_OK else None,
                    stats.latencies_ms[-1] if t_sent is not None else None,
                )
            )
            stats.sources[source] += 1
            t = response.timings
            for key in STAGES:
                stats.server_ms[key].append(getattr(t, f"{key}_ms"))
    except grpc.RpcError as e:
        stats.errors[e.code().name] += 1
    return stats


async def run_connected_stream(client: OnePoseClient, plan: StreamPlan, name: str) -> StreamStats:
    """One stream on a connection of its own, as each phone has: a server with several processes on one port
    (SO_REUSEPORT) spreads connections, not streams. gRPC shares a connection between channels to the same
    address unless each has its own subchannel pool."""
    options = [*client.channel_options, ("grpc.use_local_subchannel_pool", 1)]
    async with grpc.aio.insecure_channel(client.localizer_address, options=options) as channel:
        return await run_stream(pb_grpc.LocalizerStub(channel), client.metadata, plan, name)


def on_demand(k: int, share: float) -> bool:
    """Whether stream k of a fleet with this share of on-demand streams sends images on demand: spread
    evenly over the streams (and so over a ramp), not the first ones."""
    return math.floor((k + 1) * share + 1e-9) > math.floor(k * share + 1e-9)


async def run_streams(
    client: OnePoseClient, plan: StreamPlan, streams: int, ramp_s: float = 0.0, on_demand_share: float = 0.0
) -> list[StreamStats]:
    """ramp_s: the streams start one after another, evenly over this long (0: all at once); each runs its
    full duration from its own start. on_demand_share: of the streams, those that send images on demand."""

    async def started_later(k: int) -> StreamStats:
        await asyncio.sleep(ramp_s * k / streams)
        mine = replace(plan, images_on_demand=on_demand(k, on_demand_share))
        return await run_connected_stream(client, mine, f"s{k}")

    return await asyncio.gather(*(started_later(k) for k in range(streams)))


def loadtest(
    client: OnePoseClient,
    object_id: str,
    frames: list[pb.Frame],
    streams: int,
    fps: float,
    duration_s: float,
    matcher: str = "",  # empty: the replica's default (ONEPOSE_DEFAULT_MATCHER)
    box_source: int = pb.BOX_SOURCE_UNSPECIFIED,
    disable_tracking: bool = False,
    truth: list[np.ndarray] | None = None,
    verify_interval_s: float = 0.0,
    on_demand_share: float = 0.0,
    ramp_s: float = 0.0,
) -> dict:
    """truth: the true object-to-camera pose of each frame; the result then scores the answered frames'
    poses (a frame answered without a pose counts as wrong). on_demand_share: the share of the streams
    whose AR frames carry their image only when a result asked for it (a fleet of both kinds: the result's
    `by_images` compares them). ramp_s: the streams start evenly over this long instead of all at once, as
    phones arrive over time."""
    config = pb.StreamConfig(
        object_ids=[object_id],
        options=pb.LocalizeOptions(matcher=matcher, box_source=box_source),
        verify_interval_s=verify_interval_s,
        disable_tracking=disable_tracking,
    )
    t0 = time.perf_counter()
    results = asyncio.run(
        run_streams(
            client, StreamPlan(object_id, frames, fps, duration_s, config), streams, ramp_s, on_demand_share
        )
    )
    wall = time.perf_counter() - t0
    latencies = np.array([v for r in results for v in r.latencies_ms])
    settled = [v for r in results for v in r.settled_latencies_ms]
    # once every stream has its first pose, the replica serves a steady load: the streams' simultaneous
    # start (every one waiting for an estimate at once) is over
    located = [r.first_pose_s for r in results]
    all_located_at = (
        max(r.started + r.first_pose_s for r in results) if results and None not in located else None
    )
    since = math.inf if all_located_at is None else all_located_at
    steady = [v for r in results for t, v in r.answered if t >= since]
    steady_sent = [image for r in results for t, image in r.sent_at if t >= since]
    steady_skipped = sum(t >= since for r in results for t in r.skipped_sent_at)
    image_free = [v for r in results for k in IMAGE_FREE_SOURCES for v in r.latencies_by_source.get(k, [])]
    processed = sum(r.ok + r.not_found for r in results)

    def pct(values, q):
        return float(np.percentile(values, q)) if len(values) else None

    def images_group(group: list[StreamStats]) -> dict:
        """How one kind of stream fared: the checks its streams got show as anchored poses (checked within
        the last two intervals) against predicted ones."""
        by_device = sum(r.sources["anchored"] + r.sources["predicted"] for r in group)
        steady_group = [v for r in group for t, v in r.answered if t >= since]
        return {
            "streams": len(group),
            "images_sent_per_s_per_stream": sum(r.images_sent for r in group) / len(group) / duration_s,
            "anchored_share": sum(r.sources["anchored"] for r in group) / by_device if by_device else None,
            "steady_latency_ms": {"p50": pct(steady_group, 50), "p99": pct(steady_group, 99)},
        }

    server = {k: pct([v for r in results for v in r.server_ms[k]], 50) for k in STAGES}
    accuracy = None
    if truth is not None:
        answered = [(i, T, ms) for r in results for i, T, ms in r.poses if i >= 0]
        right = [cmdeg_success(*pose_errors(T, truth[i]), 5) for i, T, _ in answered]
        sent = max(1, sum(r.sent for r in results))
        # what a live client can use: right poses among the frames it sent, and those that came in time
        timely = [
            ok and ms is not None and ms <= TIMELY_MS for ok, (_, _, ms) in zip(right, answered, strict=True)
        ]
        accuracy = {
            "frames": len(answered),
            "5cm5deg": float(np.mean(right)) if right else None,
            "5cm5deg_of_sent": sum(right) / sent,
            f"5cm5deg_of_sent_within_{TIMELY_MS}ms": sum(timely) / sent,
        }
    totals = [v for r in results for v in r.server_ms["total"]]
    return {
        "streams": streams,
        "target_fps": fps,
        "duration_s": duration_s,
        "ramp_s": ramp_s,
        "wall_s": wall,
        "sent": sum(r.sent for r in results),
        "images_sent": sum(r.images_sent for r in results),
        "processed": processed,
        "poses": sum(r.ok for r in results),
        "skipped": sum(r.skipped for r in results),
        "lost": sum(r.not_found for r in results),
        "accuracy": accuracy,
        "errors": dict(sum((r.errors for r in results), Counter())),
        "sources": dict(sum((r.sources for r in results), Counter())),
        "achieved_fps_per_stream": processed / streams / duration_s if streams else 0.0,
        "achieved_fps_total": processed / duration_s,
        "latency_ms": {"p50": pct(latencies, 50), "p95": pct(latencies, 95), "p99": pct(latencies, 99)},
        "settled_latency_ms": {"p50": pct(settled, 50), "p95": pct(settled, 95), "p99": pct(settled, 99)},
        "first_pose_s": {
            "p50": pct([v for v in located if v is not None], 50),
            "max": max((v for v in located if v is not None), default=None),
            "streams_without_pose": sum(v is None for v in located),
        },
        "steady": {
            "since_s": None if all_located_at is None else all_located_at - t0,
            "sent": len(steady_sent),
            "images_sent": sum(steady_sent),
            "skipped": steady_skipped,
            "latency_ms": {"p50": pct(steady, 50), "p95": pct(steady, 95), "p99": pct(steady, 99)},
        },
        "image_free_latency_ms": {
            "p50": pct(image_free, 50),
            "p95": pct(image_free, 95),
            "p99": pct(image_free, 99),
        },
        "latency_ms_by_source": {
            source: {"frames": len(values), "p50": pct(values, 50), "p99": pct(values, 99)}
            for source in sorted({k for r in results for k in r.latencies_by_source})
            for values in [[v for r in results for v in r.latencies_by_source.get(source, [])]]
        },
        "by_images": {
            kind: images_group(group)
            for kind, on in (("always", False), ("on-demand", True))
            for group in [[r for r in results if r.images_on_demand == on]]
            if group
        },
        "server_stage_ms_p50": server,
        "server_total_ms": {"p50": pct(totals, 50), "p99": pct(totals, 99)},
        "transport_ms_p50": None
        if server["total"] is None or not len(latencies)
        else pct(latencies, 50) - server["total"],
    }
