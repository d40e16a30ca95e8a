"""Stateless localizer gRPC service: bundles from object storage through a bounded cache, poses for frames.

Nothing about a client survives its stream: per-stream state (the objects, their trackers or localizers,
the pending frame) lives in the stream's handler. Any replica can serve any stream. Streams track by
default (one `onepose.tracking.Tracker` per object); `StreamConfig.disable_tracking` estimates every frame.
Frames with a device pose (AR sessions) are tracked by `onepose.tracking.anchor.AnchoredTracker`: a located,
still object is held in the session's world and checked now and then, in the background (`Verifier`).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import grpc
import numpy as np

from onepose.core.bundle import Bundle, bundle_from_bytes
from onepose.core.sequence import DataError
from onepose.core.threads import lower_thread_priority
from onepose.core.timings import StageTimings
from onepose.features.extractors import FeatureConfig, load_extractor
from onepose.localization.detection import Detector, localize_without_box
from onepose.localization.localizer import (
    LocalizationResult,
    LocalizeConfig,
    Localizer,
    LocalizeStatus,
    full_frame_box,
)
from onepose.localization.matchers import MATCHERS
from onepose.tracking.anchor import (
    AnchorConfig,
    AnchoredTracker,
    AnchorResult,
    CheckKind,
    DeviceFrame,
    PoseSource,
    inlier_confidence,
)
from onepose.tracking.tracker import Tracker, TrackerConfig, TrackResult, TrackState

from ..common import catalog
from ..common.api import (
    checked_frame_size,
    frame_box,
    frame_device_pose,
    frame_gravity,
    frame_image,
    frame_intrinsics,
    frame_label,
    matrix_to_pose,
    pb,
    pb_grpc,
    stage_timings_to_proto,
)
from ..common.cache import LRUCache, VersionResolver
from ..common.config import ServiceConfig
from ..common.cpus import available_cpus
from ..common.errors import LimitExceeded, StreamIdle, grpc_errors
from ..common.messages import echo
from ..common.server import (
    ACTIVE_STREAMS,
    CACHE_BYTES,
    CACHE_EVENTS,
    FRAMES_SKIPPED,
    elapsed_ms,
    observe_background,
    observe_stages,
)
from ..common.states import LOCALIZE_POSE_STATUS, POSE_SOURCE, TRACK_POSE_STATUS, TRACK_STATE
from ..common.storage import KeyNotFound, ObjectStore

log = logging.getLogger("onepose.localizer")

KEYFRAME_LANE = "keyframe"  # the check workers of tracking streams' background keyframe estimates
SEARCH_LANE = "search"  # ... and of their background searches for a lost object


class EstimateGate:
    """At most `slots` estimator or detector runs at once in this replica, shared by every stream and unary
    call; the others wait in line, in the order they came. On a few cores, concurrent runs slow each other
    down more than they gain, and a tracking stream that waits loses little: the frames it receives meanwhile
    are followed by optical flow afterwards (`FrameBacklog`). A running track does not queue for its routine
    check while the slots are busy: it defers the check to a later frame (up to twice its keyframe interval),
    so streams that track stay cheap under load. A stream without a track waits for a slot before it picks its
    frame, and then estimates the newest one.

    Threads marked as background (`in_background`: the anchored objects' checks, whose frames never wait for
    them) take a slot only while no other thread waits: a stream being located goes first, and so does a job
    submitted to a worker that will run the estimator for a stream with no other way to a pose (`expect`,
    `run_expected`): it counts as waiting from its submission, else a background run takes the slot in the
    moment between two such jobs (AR streams located in the background, one after another, waited behind an
    anchor check each: the last of 32 got its first pose after 14 s instead of 7)."""

    def __init__(self, slots: int):
        self._size = max(1, slots)
        self._free = threading.Condition()
        self._taken = 0
        self._waiting: dict[bool, deque[object]] = {False: deque(), True: deque()}  # background -> tickets
        self._expected = 0  # jobs submitted (`expect`) that are not in line yet
        self._local = threading.local()  # per thread: ms waited since take_waited_ms(), held, background

    def in_background(self) -> None:
        """Mark the calling thread's runs as background work."""
        self._local.background = True

    def expect(self) -> None:
        """A job that will take a slot (`run_expected`) was submitted: background runs wait for it."""
        with self._free:
            self._expected += 1

    def run_expected(self, job: Callable):
        """Run a job announced by `expect`, holding one slot from its start."""
        with self.slot(expected=True):
            return job()

    @contextmanager
    def slot(self, expected: bool = False) -> Iterator[None]:
        """One slot for the calling thread; a thread that holds one already goes on with it. expected: the
        run of an `expect`ed job, which its place in line now stands for."""
        if getattr(self._local, "held", False):
            if expected:
                with self._free:
                    self._expected -= 1
                    self._free.notify_all()
            yield
            return
        t0 = time.perf_counter()
        background = getattr(self._local, "background", False)
        ticket, line = object(), self._waiting[background]
        with self._free:
            line.append(ticket)
            self._expected -= expected
            try:
                while not (
                    self._taken < self._size
                    and line[0] is ticket
                    and not (background and (self._waiting[False] or self._expected))
                ):
                    self._free.wait()
            finally:
                line.remove(ticket)
                self._free.notify_all()  # the next in line may take a slot that is free already
            self._taken += 1
        self._local.ms = (getattr(self._local, "ms", None) or 0.0) + elapsed_ms(t0)
        self._local.held = True
        try:
            yield
        finally:
            self._local.held = False
            with self._free:
                self._taken -= 1
                self._free.notify_all()

    def busy(self) -> bool:
        """Every slot is taken (a new run would wait)."""
        with self._free:
            return self._taken >= self._size

    def take_waited_ms(self) -> float | None:
        """What this thread waited for slots since the last call (None: it took none)."""
        ms, self._local.ms = getattr(self._local, "ms", None), None
        return ms


class Gated:
    """A shared engine whose calls take a slot of the gate; its attributes pass through."""

    def __init__(self, engine: Localizer | Detector, gate: EstimateGate):
        self._engine, self._gate = engine, gate

    def __call__(self, *args, **kwargs):
        with self._gate.slot():
            return self._engine(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._engine, name)


class SharedEngines:
    """Localizers and detectors shared by every unary call and stream of this replica: one per (object,
    version, matcher, kind), so the matcher's view of a map (GATs' encoding, K-Means' centres, Avg + NN's
    means) is derived once instead of per request. Both hold no per-image state, and their per-bundle caches
    are locked, so threads share them. An engine is rebuilt when the bundle cache has loaded its bundle again
    (the old one was evicted), dropped when a newer version of its object is used, and the least recently
    used go beyond `max_entries` (each keeps its bundle alive)."""

    def __init__(self, max_entries: int, gate: EstimateGate):
        self.max_entries = max_entries
        self.gate = gate
        self._engines: OrderedDict[tuple, Gated] = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[tuple, threading.Lock] = {}
        self.builds = 0

    def get(self, object_id: str, version: int, bundle: Bundle, matcher: str, kind: str) -> Gated:
        key = (object_id, version, matcher, kind)
        with self._lock:
            engine = self._fresh(key, bundle)
            if engine is not None:
                return engine
            building = self._building.setdefault(key, threading.Lock())
        with building:  # one build per key; other keys go on
            with self._lock:
                engine = self._fresh(key, bundle)
            if engine is not None:
                return engine
            try:
                built = Detector(bundle) if kind == "detector" else Localizer(bundle, matcher)
                engine = Gated(built, self.gate)
            finally:
                with self._lock:
                    self._building.pop(key, None)
            with self._lock:
                self.builds += 1
                for stale in [k for k in self._engines if k[0] == object_id and k[1] != version]:
                    del self._engines[stale]
                self._engines[key] = engine
                while len(self._engines) > self.max_entries:
                    self._engines.popitem(last=False)
        return engine

    def _fresh(self, key: tuple, bundle: Bundle) -> Gated | None:
        engine = self._engines.get(key)
        if engine is None or engine.bundle is not bundle:
            return None
        self._engines.move_to_end(key)
        return engine

    def __len__(self) -> int:
        return len(self._engines)


class Verifier:
    """Background checks of anchored objects and tracking streams' keyframe estimates, shared by the replica's
    streams, on workers of the check's kind (`lanes`: kind -> workers; a flow check takes a few ms, an
    estimator check ~100 ms, so flow checks do not wait behind estimates; a kind with no workers runs on the
    first lane's). At most that many of a kind run at once, and only a claimed check (below) waits in line: a
    stream whose check finds every worker of its kinds busy tries again on a later frame (its anchored or
    tracked poses go on meanwhile), so checks never delay a frame and never pile up under load.

    A stream whose client sends images on demand first claims a place on a lane (`claim`), then asks for the
    image, and submits with the frame that brings it: the place stays promised to it for `claim_s`, so that
    when a worker frees, one client is asked for an image instead of every stream's at once. The image comes
    a frame interval after the claim, so a lane may take more claims per worker (`claims_per_worker`, 1 by
    default): with 2, a worker checks one stream's image while the next one's is on its way, and a claimed
    check waits behind at most one check per worker. (With one claim a worker, a flow worker idled a frame
    interval per check of 5-10 ms: at 32 streams x 30 fps two of them made 1.2 of the 2 checks a second each
    stream asked for; with two claims 1.7-1.8, bench/results/loadtest_ar_claims.)"""

    def __init__(
        self,
        lanes: dict[str, int],
        nice: int = 0,
        claim_s: float = 0.25,
        gate: EstimateGate | None = None,
        urgent: Iterable[str] = (),
        claims_per_worker: dict[str, int] | None = None,
    ):
        """gate: the replica's estimator gate, where the workers' estimator runs give way to streams being
        located. nice: how much lower the workers' scheduling priority is, so that checks take the CPU that
        frames leave (a check is 5-300 ms of image work, a device-pose frame well under 1 ms). urgent: lanes
        whose work is a stream's only way to a pose (the search for a lost object, the location of an AR
        stream's object): their workers keep the frames' priority, and their jobs hold an estimator slot from
        their start and stand in line for it, with the streams, from their submission."""

        def start_worker(kind: str) -> None:
            if kind in urgent:
                return
            lower_thread_priority(nice)
            if gate is not None:
                gate.in_background()

        self._gate = gate
        self._urgent = set(urgent)
        self._workers = {kind: n for kind, n in lanes.items() if n > 0}
        if not self._workers:
            raise ValueError(f"no check workers in {lanes}: at least one lane needs one")
        self._pools = {
            kind: ThreadPoolExecutor(
                n, thread_name_prefix=f"verify-{kind}", initializer=start_worker, initargs=(kind,)
            )
            for kind, n in self._workers.items()
        }
        first = next(iter(self._workers))
        self._lane = {kind: kind if kind in self._workers else first for kind in lanes}
        self._busy = dict.fromkeys(self._workers, 0)
        self._lock = threading.Lock()
        self.claim_s = claim_s
        self._claims_per_worker = {kind: 1 for kind in self._workers} | (claims_per_worker or {})
        self._claims: dict[tuple[object, str], float] = {}  # (owner, kind) -> when it claimed (monotonic)

    def _room(self, owner: object, lane: str, per_worker: int) -> bool:
        """Whether lane `lane` has a place for `owner` with `per_worker` places a worker, counting the checks
        submitted and the places promised to other owners (lock held); forgets expired claims."""
        now = time.monotonic()
        self._claims = {c: t for c, t in self._claims.items() if now - t < self.claim_s}
        promised = sum(o is not owner and k == lane for o, k in self._claims)
        return self._busy[lane] + promised < self._workers[lane] * per_worker

    def claim(self, owner: object, kind: str) -> bool:
        """Promise a place on the lane of `kind` to `owner` for `claim_s`; whether it has one."""
        lane = self._lane[kind]
        with self._lock:
            places = self._claims_per_worker[lane]
            if (owner, lane) not in self._claims and not self._room(owner, lane, places):
                return False
            self._claims[owner, lane] = time.monotonic()
            return True

    def submit(self, job: Callable, kind: str, owner: object = None) -> Future | None:
        """Run `job` on the lane of `kind`: at once on a free worker, or, for the owner of a claim on it, next
        in line; None when there is no room (the caller tries again on a later frame)."""
        lane = self._lane[kind]
        with self._lock:
            claimed_at = self._claims.get((owner, lane))
            claimed = claimed_at is not None and time.monotonic() - claimed_at < self.claim_s
            if not self._room(owner, lane, self._claims_per_worker[lane] if claimed else 1):
                return None
            for claim in [c for c in self._claims if c[0] is owner]:
                del self._claims[claim]
            self._busy[lane] += 1
        if lane in self._urgent and self._gate is not None:  # in line for the estimator from now
            self._gate.expect()
            job = functools.partial(self._gate.run_expected, job)
        future = self._pools[lane].submit(timed_check, job, kind)
        future.add_done_callback(functools.partial(self._done, lane))
        return future

    def _done(self, kind: str, _: Future) -> None:
        with self._lock:
            self._busy[kind] -= 1


def timed_check(job: Callable, kind: str):
    """Run a background check; its time and stages (of a result with `timings_ms`) go to the metrics."""
    t0 = time.perf_counter()
    result = None
    try:
        result = job()
        return result
    finally:
        timings = getattr(result, "timings_ms", None)
        stages = timings if isinstance(timings, StageTimings) else None
        observe_background(kind, time.perf_counter() - t0, stages)


@dataclass(frozen=True)
class StreamMode:
    """How a stream turns frames into poses."""

    tracking: bool = False  # else every frame is estimated from scratch
    anchoring: bool = False  # frames with a device pose anchor located objects in the world (tracking only)
    verify_interval_s: float = AnchorConfig.verify_interval_s
    lockstep: bool = False  # searches for a lost object run on their frame (StreamConfig.lockstep)


class LazyImage:
    """A frame's image, decoded when first needed (anchored frames mostly never need it) and then shared by
    every object of the frame."""

    def __init__(self, frame: pb.Frame, where: str, max_side: int):
        self._frame, self._where, self._max_side = frame, where, max_side
        self._image: np.ndarray | None = None
        self._lock = threading.Lock()  # a background check may decode it while the stream reads it

    def get(self) -> np.ndarray:
        with self._lock:
            if self._image is None:
                self._image = frame_image(self._frame, self._where, self._max_side)
            return self._image


@dataclass
class PendingFrame:
    frame: pb.Frame
    received: float  # perf_counter at receipt


STREAM_POSES_METHOD = "/onepose.v1.Localizer/StreamPoses"


class StreamInbox:
    """A pose stream's requests, read by a task of its own on the server's event loop, so that the handler
    sees every frame received while it was busy: first the config, then the frames received since the
    handler last took them, at most `keep` + 1; an older one is dropped and its id reported as skipped
    (keep=0: the latest frame wins).

    Memory stays bounded however fast the client sends. A client that sends nothing for `idle_timeout_s`
    gets StreamIdle from `config()` and `take()`. `take_now()` may be called from a worker thread (a frame
    waiting for the estimator looks for newer frames): the frames sit behind a lock, not only on the loop.
    """

    def __init__(self, requests: AsyncIterator[pb.StreamPosesRequest], idle_timeout_s: float, keep: int):
        self._lock = threading.Lock()
        self._arrived = asyncio.Event()  # set on the loop whenever the reader put something
        self._config: pb.StreamConfig | None = None
        self._pending: deque[PendingFrame] = deque()
        self._skipped: list[str] = []
        self._closed = False
        self._error: Exception | None = None
        self._idle_timeout_s = idle_timeout_s
        self._last_message = time.monotonic()
        self.keep = keep  # until the config has been read: the most any stream may keep
        self._reader = asyncio.get_running_loop().create_task(self._read(requests))

    async def _read(self, requests: AsyncIterator[pb.StreamPosesRequest]) -> None:
        try:
            n = 0
            async for request in requests:
                self._put(n, request)
                n += 1
        except Exception as e:  # noqa: BLE001 - raised to the handler
            with self._lock:
                self._error = e
        finally:
            with self._lock:
                self._closed = True
            self._arrived.set()

    def _put(self, n: int, request: pb.StreamPosesRequest) -> None:
        kind = request.WhichOneof("item")
        if n == 0 and kind != "config":
            raise DataError("the first StreamPoses message must be a config")
        if n > 0 and kind != "frame":
            raise DataError(f"message {n + 1}: only frames may follow the stream config")
        with self._lock:
            self._last_message = time.monotonic()
            if kind == "config":
                self._config = request.config
            else:
                self._pending.append(PendingFrame(request.frame, time.perf_counter()))
                while len(self._pending) > self.keep + 1:
                    self._skipped.append(self._pending.popleft().frame.frame_id)
        self._arrived.set()

    def close(self) -> None:
        """The handler is done: stop reading."""
        self._reader.cancel()

    def _idle(self) -> bool:
        return time.monotonic() - self._last_message > self._idle_timeout_s

    async def _wait(self, timeout: float) -> None:
        self._arrived.clear()
        try:
            await asyncio.wait_for(self._arrived.wait(), timeout)
        except TimeoutError:
            pass

    async def config(self) -> pb.StreamConfig:
        """The stream's config message, waiting for it up to the idle timeout."""
        while True:
            with self._lock:
                if self._error is not None:
                    raise self._error
                if self._config is not None:
                    return self._config
                if self._closed:
                    raise DataError("the first StreamPoses message must be a config")
                if self._idle():
                    raise StreamIdle(self._idle_timeout_s)
            await self._wait(self._idle_timeout_s)

    async def take(self, timeout: float = 1.0) -> tuple[list[str], list[PendingFrame], bool]:
        """(skipped frame ids, the frames received in order, closed); waits up to timeout for something
        to happen."""
        with self._lock:
            empty = not self._pending and not self._skipped and not self._closed and self._error is None
        if empty:
            await self._wait(timeout)
        return self.take_now()

    def take_now(self) -> tuple[list[str], list[PendingFrame], bool]:
        with self._lock:
            if self._error is not None:
                raise self._error
            if not self._pending and not self._closed and self._idle():
                raise StreamIdle(self._idle_timeout_s)
            skipped, self._skipped = self._skipped, []
            pending, self._pending = list(self._pending), deque()
            return skipped, pending, self._closed and not pending


class LocalizerService(pb_grpc.LocalizerServicer):
    def __init__(self, config: ServiceConfig, store: ObjectStore):
        if config.default_matcher not in MATCHERS:
            raise ValueError(
                f"ONEPOSE_DEFAULT_MATCHER: unknown matcher {config.default_matcher!r}; "
                f"choose one of {sorted(MATCHERS)}"
            )
        self.config = config
        self.store = store
        self.cache: LRUCache[Bundle] = LRUCache(config.cache_bytes, self._load_bundle, lambda b: b.nbytes())
        self.versions = VersionResolver(
            lambda object_id: catalog.published_version(store, object_id), ttl_s=config.version_ttl_s
        )
        cpus = available_cpus()
        slots = config.estimate_slots or max(1, cpus // (config.torch_threads or cpus))
        self.engines = SharedEngines(config.max_engines, EstimateGate(slots))
        self.verifier = Verifier(
            {
                CheckKind.ESTIMATE: config.verify_workers,
                CheckKind.FLOW: config.flow_check_workers,
                KEYFRAME_LANE: config.keyframe_workers,
                SEARCH_LANE: config.search_workers,
                CheckKind.LOCATE: config.locate_workers,
            },
            config.verify_nice,
            gate=self.engines.gate,
            urgent=(SEARCH_LANE, CheckKind.LOCATE),
            claims_per_worker={CheckKind.FLOW: 2, CheckKind.LOCATE: 2},
        )
        # frames are worked on here, off the event loop: one batch per stream at a time, and unary calls
        self.frame_pool = ThreadPoolExecutor(
            config.max_open_streams + config.workers, thread_name_prefix="frames"
        )
        self._streams = 0
        self._streams_lock = threading.Lock()
        # the default model is loaded, and made ready for the estimator's crops, before the server reports
        # SERVING
        crop = LocalizeConfig().crop_size
        load_extractor(FeatureConfig()).prepare(crop, crop)

    def ready(self) -> bool:
        self.store.ping()
        return True

    def _load_bundle(self, key: tuple[str, int]) -> Bundle:
        object_id, version = key
        CACHE_EVENTS.labels("load").inc()
        try:
            data = self.store.get(catalog.bundle_key(object_id, version))
        except KeyNotFound:  # deleted since its version was resolved; the message names no storage key
            raise KeyNotFound(f"object {object_id!r} v{version} not found (deleted?)") from None
        bundle = bundle_from_bytes(data, f"object {object_id} v{version}")
        log.info(
            "loaded bundle",
            extra={"fields": {"object_id": object_id, "version": version, "bytes": bundle.nbytes()}},
        )
        return bundle

    def bundle(self, object_id: str, field: str = "object_id") -> tuple[int, Bundle]:
        version = self.versions.current(catalog.validate_object_id(object_id, field))
        CACHE_EVENTS.labels("lookup").inc()
        bundle = self.cache.get((object_id, version))
        CACHE_BYTES.set(self.cache.stats().bytes)
        return version, bundle

    def _options(self, options: pb.LocalizeOptions, field: str = "options") -> tuple[str, int]:
        matcher = options.matcher or self.config.default_matcher
        if matcher not in MATCHERS:
            raise DataError(
                f"{field}.matcher: unknown matcher {echo(matcher)}; choose one of {sorted(MATCHERS)}"
            )
        if options.box_source not in pb.BoxSource.values():  # proto3 enums carry any number through
            raise DataError(
                f"{field}.box_source: unknown value {options.box_source}; "
                f"choose one of {', '.join(pb.BoxSource.keys())}"
            )
        return matcher, options.box_source

    def _engine(
        self,
        trackers: dict,
        object_id: str,
        matcher: str,
        kind: str,
        mode: StreamMode = StreamMode(),
        looked_up: tuple[int, Bundle] | None = None,
    ):
        """(version, engine) of an object: a shared Localizer / Detector, or the stream's own Tracker or
        AnchoredTracker (over the shared ones), started over when a new version is published. looked_up:
        the frame's own lookup of the object's bundle, when it made one."""
        version, bundle = looked_up or self.bundle(object_id)
        if kind not in ("tracker", "anchored"):
            return version, self.engines.get(object_id, version, bundle, matcher, kind)
        key = (object_id, version, matcher, kind)
        if key not in trackers:
            for stale in [k for k in trackers if k[0] == object_id and k[1] != version]:
                del trackers[stale]
            localizer = self.engines.get(object_id, version, bundle, matcher, "localizer")
            detector = self.engines.get(object_id, version, bundle, matcher, "detector")
            owner = object()  # this stream's claim on a check worker
            submit, search = (
                functools.partial(self.verifier.submit, kind=lane, owner=owner) if workers > 0 else None
                for lane, workers in (
                    (KEYFRAME_LANE, self.config.keyframe_workers),
                    (SEARCH_LANE, 0 if mode.lockstep else self.config.search_workers),
                )
            )
            tracker = Tracker(
                bundle,
                matcher,
                TrackerConfig(lost_scan_ms=self.config.lost_scan_ms),
                localizer=localizer,
                detector=detector,
                submit=submit,
                search=search,
            )
            if kind == "anchored":
                config = AnchorConfig(
                    verify_interval_s=mode.verify_interval_s,
                    locate_in_background=self._locates_in_background(mode),
                )
                tracker = AnchoredTracker(
                    tracker,
                    config,
                    submit=functools.partial(self.verifier.submit, owner=owner),
                    can_submit=functools.partial(self.verifier.claim, owner),
                )
            trackers[key] = tracker
        return version, trackers[key]

    def _localize(
        self,
        engines: dict,
        object_ids: list[str],
        matcher: str,
        box_source: int,
        pending: PendingFrame,
        mode: StreamMode = StreamMode(),
        estimate: bool = True,
    ) -> pb.StreamPosesResponse:
        """One frame for every object: from the stream's trackers when tracking (anchored ones for frames
        with a device pose), else estimated from scratch. estimate=False: trackers follow their tracks by
        optical flow only (a frame of a backlog)."""
        frame = pending.frame
        where = f"frame {frame_label(frame)}"
        t0 = time.perf_counter()
        T_world_cam = frame_device_pose(frame, where)
        # frames of an anchoring stream that carry a device pose may come without their image
        imageless = not frame.image and mode.anchoring and T_world_cam is not None
        size = checked_frame_size(frame, where, self.config.max_frame_side, image_optional=imageless)
        K = frame_intrinsics(frame, where)
        box = frame_box(frame, where)
        gravity = frame_gravity(frame, where)
        if box_source == pb.BOX_SOURCE_FRAME and box is None:
            raise DataError(f"{where}: the stream asks for frame boxes but this frame has none")
        if box_source == pb.BOX_SOURCE_DETECT:
            box = None
        if box_source == pb.BOX_SOURCE_FULL:
            box = full_frame_box(size[::-1]) if mode.tracking else None
        image = LazyImage(frame, where, self.config.max_frame_side)
        timings = StageTimings()
        if not (mode.anchoring and T_world_cam is not None):
            image.get()  # every object needs it; decoded here, so that its time is the decode stage's
            timings.decode = elapsed_ms(t0)
        results = []
        busy = self.engines.gate.busy()  # then a running track defers its check, unless overdue
        for object_id in object_ids:
            looked_up = self.bundle(object_id)
            # a map in object units (registered without a scale) cannot sit in a world measured in metres:
            # it is tracked by image, and no world pose is reported
            metric = looked_up[1].meta.get("units", "metres") == "metres"
            device_pose = T_world_cam if metric else None
            if mode.anchoring and metric:
                version, anchored = self._engine(engines, object_id, matcher, "anchored", mode, looked_up)
                # the client's clock orders an AR session's frames; the server's when it sends none
                timestamp = frame.timestamp or pending.received
                # a busy replica defers a check on the frame; the image tracker's background check (an
                # object not anchored: no device pose, or not yet) waits for its worker instead
                background = anchored.anchor is None and anchored.tracker.submit is not None
                deferred = busy and not background and anchored.tracking and not anchored.keyframe_overdue
                may_estimate = estimate and not deferred
                load = None if imageless else image.get
                # a lost frame of a busy replica scans one detector level, as in the tracking branch below
                anchor: AnchorResult = anchored(
                    DeviceFrame(timestamp, K, size, device_pose, load, box, gravity, may_estimate, not busy)
                )
                timings.add(anchor.timings_ms)
                results.append(anchor_pose_result(object_id, version, anchor))
                continue
            if imageless:  # an object tracked by image (in object units) gets no pose from the device pose
                results.append(image_needed_result(object_id, looked_up[0]))
                continue
            if mode.tracking:
                version, tracker = self._engine(engines, object_id, matcher, "tracker", mode, looked_up)
                # a busy replica defers a check on the frame; one in the background waits for its worker
                deferred = (
                    busy and tracker.submit is None and tracker.tracking and not tracker.keyframe_overdue
                )
                may_estimate = estimate and not deferred
                # while the estimator is busy a lost stream scans one detector level per frame, even the
                # first: the replica's streams share one estimator, and a full scan at every loss holds the
                # others back (bench/results/loadtest_video); alone, its first lost frame scans them all
                track: TrackResult = tracker(
                    image.get(), K, box, gravity, estimate=may_estimate, scan_all=not busy
                )
                timings.add(track.timings_ms)
                results.append(track_pose_result(object_id, version, track, device_pose))
                continue
            version, localizer = self._engine(engines, object_id, matcher, "localizer", looked_up=looked_up)
            if box_source == pb.BOX_SOURCE_DETECT:
                _, detector = self._engine(engines, object_id, matcher, "detector", looked_up=looked_up)
                frame = image.get()
                estimate_in = timed_estimate(localizer, frame, K, gravity, timings)
                detection, result = localize_without_box(detector, estimate_in, frame, K)
                timings.detect = (timings.detect or 0.0) + detection.timings_ms.total
                if result is None:
                    results.append(
                        pb.PoseResult(
                            object_id=object_id,
                            object_version=version,
                            status=LOCALIZE_POSE_STATUS[LocalizeStatus.NOT_DETECTED],
                            detail=LocalizeStatus.NOT_DETECTED,
                        )
                    )
                    continue
            else:
                result = localizer(image.get(), K, box, gravity)
                timings.add(result.timings_ms)
            results.append(pose_result(object_id, version, result, T_world_cam))
        waited = self.engines.gate.take_waited_ms()  # for the estimator; a tracker's for its search is in
        if waited is not None:
            timings.wait = (timings.wait or 0.0) + waited
        timings.total = elapsed_ms(pending.received)
        observe_stages(timings)
        return pb.StreamPosesResponse(
            frame_id=frame.frame_id,
            results=results,
            timings=stage_timings_to_proto(timings),
            status=pb.POSE_STATUS_OK,
        )

    @grpc_errors
    async def Localize(self, request, context):
        received = time.perf_counter()
        return await self._on_frame_pool(self._localize_one, request, received)

    def _localize_one(self, request: pb.LocalizeRequest, received: float) -> pb.LocalizeResponse:
        matcher, box_source = self._options(request.options)
        response = self._localize(
            {}, [request.object_id], matcher, box_source, PendingFrame(request.frame, received)
        )
        return pb.LocalizeResponse(
            frame_id=response.frame_id, result=response.results[0], timings=response.timings
        )

    @grpc_errors
    async def StreamPoses(self, request_iterator, context):
        """On the server's event loop: the stream waits for frames without a thread; each batch of frames is
        worked on the frame pool, one batch of a stream at a time."""
        inbox = StreamInbox(
            request_iterator, self.config.stream_idle_timeout_s, self.config.stream_catch_up_frames
        )
        try:
            config = await inbox.config()
            object_ids, matcher, box_source, mode = await self._on_frame_pool(self._stream_setup, config)
            inbox.keep = self.config.stream_catch_up_frames if mode.tracking else 0
            with self._open_stream():
                engines: dict = {}  # per stream: one tracker per object, gone with the stream
                while True:
                    skipped, pending, closed = await inbox.take()
                    if not (skipped or pending):
                        if closed:
                            break
                        continue
                    work = (inbox, engines, skipped, pending, object_ids, matcher, box_source, mode)
                    if self._image_free(engines, object_ids, matcher, pending, mode):
                        responses = self._respond(*work)  # microseconds a frame: a thread handoff costs more
                    else:
                        responses = await self._on_frame_pool(self._respond, *work)
                    for response in responses:
                        yield response
        finally:
            inbox.close()

    def _image_free(
        self,
        engines: dict,
        object_ids: list[str],
        matcher: str,
        pending: list[PendingFrame],
        mode: StreamMode,
    ) -> bool:
        """Whether a batch is answered from device poses alone, with no image, storage or engine work: AR
        frames sent without their image, for objects whose stream trackers exist, with cached bundles and
        freshly checked versions. (A check that finds the object moved starts the image tracker on its
        frame: rare, and a few ms.)"""
        if not mode.anchoring or any(p.frame.image for p in pending):
            return False
        for object_id in object_ids:
            version = self.versions.fresh(object_id)
            if (
                version is None
                or (object_id, version) not in self.cache
                or (object_id, version, matcher, "anchored") not in engines
            ):
                return False
        return True

    def _locates_in_background(self, mode: StreamMode) -> bool:
        """A stream whose objects, when its frames carry device poses, are located on a LOCATE worker."""
        return mode.anchoring and not mode.lockstep and self.config.locate_workers > 0

    async def _on_frame_pool(self, work: Callable, *args):
        return await asyncio.get_running_loop().run_in_executor(self.frame_pool, work, *args)

    def _stream_setup(self, config: pb.StreamConfig) -> tuple[list[str], str, int, StreamMode]:
        object_ids = list(dict.fromkeys(config.object_ids))
        if not object_ids:
            raise DataError("stream config names no object")
        if len(object_ids) > self.config.max_stream_objects:
            raise LimitExceeded(f"a stream may track at most {self.config.max_stream_objects} objects")
        for object_id in object_ids:
            catalog.validate_object_id(object_id, "config.object_ids")
        matcher, box_source = self._options(config.options, "config.options")
        mode = stream_mode(config)
        for object_id in object_ids:
            # fail fast: NOT_FOUND / FAILED_PRECONDITION / UNAVAILABLE before any frame
            self.bundle(object_id, "config.object_ids")
        return object_ids, matcher, box_source, mode

    @contextmanager
    def _open_stream(self):
        with self._streams_lock:
            if self._streams >= self.config.max_streams:
                raise LimitExceeded(
                    f"the localizer is serving its limit of {self.config.max_streams} streams; retry later"
                )
            self._streams += 1
            ACTIVE_STREAMS.set(self._streams)
        try:
            yield
        finally:
            with self._streams_lock:
                self._streams -= 1
                ACTIVE_STREAMS.set(self._streams)

    @property
    def active_streams(self) -> int:
        return self._streams

    def _respond(
        self,
        inbox: StreamInbox,
        engines: dict,
        skipped: list[str],
        pending: list[PendingFrame],
        object_ids: list[str],
        matcher: str,
        box_source: int,
        mode: StreamMode,
    ) -> list[pb.StreamPosesResponse]:
        """The responses to one batch of a stream's frames, in order (on the frame pool)."""
        responses = [skipped_response(frame_id) for frame_id in skipped]
        *backlog, newest = pending or [None]
        for frame in backlog:  # received while the stream was busy: followed by flow while a track holds
            # (or kept for the flow of the track that a background search may find)
            if any(t.tracking or t.searching for t in engines.values()):
                responses.append(
                    self._localize(engines, object_ids, matcher, box_source, frame, mode, estimate=False)
                )
            else:
                responses.append(skipped_response(frame.frame.frame_id))
        if newest is None:
            return responses
        if (
            self.engines.gate.busy()
            and not any(t.tracking or t.searches_in_background for t in engines.values())
            and not (self._locates_in_background(mode) and newest.frame.HasField("device_pose"))
        ):
            # no track to follow, and the frame searches on the frame: it needs the estimator, which is busy.
            # Wait for it first, then estimate the newest frame received meanwhile: one that waited in line
            # would come out stale, too far from the frames after it for the flow to follow
            with self.engines.gate.slot():
                dropped, later, _ = inbox.take_now()
                if later:  # the newest is estimated, the ones before it skipped
                    older = (p.frame.frame_id for p in later[:-1])
                    dropped = [newest.frame.frame_id, *dropped, *older]
                    newest = later[-1]
                response = self._localize(engines, object_ids, matcher, box_source, newest, mode)
            responses.extend(skipped_response(frame_id) for frame_id in dropped)
            responses.append(response)
        else:
            responses.append(self._localize(engines, object_ids, matcher, box_source, newest, mode))
        return responses


def skipped_response(frame_id: str) -> pb.StreamPosesResponse:
    FRAMES_SKIPPED.inc()
    return pb.StreamPosesResponse(frame_id=frame_id, status=pb.POSE_STATUS_SKIPPED)


MAX_VERIFY_INTERVAL_S = 60.0


def stream_mode(config: pb.StreamConfig) -> StreamMode:
    if config.anchoring not in pb.AnchoringMode.values():
        raise DataError(
            f"config.anchoring: unknown value {config.anchoring}; "
            f"choose one of {', '.join(pb.AnchoringMode.keys())}"
        )
    interval = config.verify_interval_s or AnchorConfig.verify_interval_s
    if not (math.isfinite(interval) and 0 < interval <= MAX_VERIFY_INTERVAL_S):
        raise DataError(
            f"config.verify_interval_s: {interval:g} s is out of range; "
            f"give more than 0 and at most {MAX_VERIFY_INTERVAL_S:g} (0: the default)"
        )
    tracking = not config.disable_tracking
    anchoring = tracking and config.anchoring != pb.ANCHORING_MODE_OFF
    return StreamMode(tracking, anchoring, interval, config.lockstep)


def with_pose(
    out: pb.PoseResult, T_cam_obj: np.ndarray | None, T_world_cam: np.ndarray | None, source: PoseSource
) -> pb.PoseResult:
    if T_cam_obj is not None:
        out.pose.CopyFrom(matrix_to_pose(T_cam_obj))
        out.source = POSE_SOURCE[source]
        if T_world_cam is not None:
            out.world_pose.CopyFrom(matrix_to_pose(T_world_cam @ T_cam_obj))
    return out


def timed_estimate(
    localizer: Localizer, image: np.ndarray, K: np.ndarray, gravity: np.ndarray | None, timings: StageTimings
) -> Callable[[np.ndarray], LocalizationResult]:
    """The estimator in a given box of this frame, its stage times added to `timings` (a box-free estimate may
    run it in several boxes)."""

    def estimate(crop_box: np.ndarray) -> LocalizationResult:
        result = localizer(image, K, crop_box, gravity)
        timings.add(result.timings_ms)
        return result

    return estimate


def pose_result(
    object_id: str, version: int, result: LocalizationResult, T_world_cam: np.ndarray | None = None
) -> pb.PoseResult:
    out = pb.PoseResult(
        object_id=object_id,
        object_version=version,
        status=LOCALIZE_POSE_STATUS[result.status],
        num_matches=result.num_matches,
        num_inliers=result.num_inliers,
        reprojection_error=result.reprojection_error or 0.0,
        detail=result.status,
        confidence=inlier_confidence(result.num_inliers) if result.success else 0.0,
    )
    return with_pose(out, result.T_cam_obj, T_world_cam, PoseSource.ESTIMATED)


def track_pose_result(
    object_id: str, version: int, track: TrackResult, T_world_cam: np.ndarray | None = None
) -> pb.PoseResult:
    out = pb.PoseResult(
        object_id=object_id,
        object_version=version,
        status=TRACK_POSE_STATUS[track.state],
        num_inliers=track.num_inliers,
        detail=f"{track.state} (searching)" if track.searching else track.state,
        track_state=TRACK_STATE[track.state],
        confidence=inlier_confidence(track.num_inliers) if track.success else 0.0,
    )
    source = PoseSource.ESTIMATED if track.state == TrackState.ESTIMATED else PoseSource.TRACKED
    return with_pose(out, track.T_cam_obj, T_world_cam, source)


def anchor_pose_result(object_id: str, version: int, anchor: AnchorResult) -> pb.PoseResult:
    """An anchored stream's result; track_state keeps its meaning for clients that only read it (anchored
    and predicted poses count as tracked)."""
    state = {PoseSource.ESTIMATED: TrackState.ESTIMATED, None: TrackState.LOST}.get(
        anchor.source, TrackState.TRACKED
    )
    out = pb.PoseResult(
        object_id=object_id,
        object_version=version,
        status=TRACK_POSE_STATUS[state],
        num_inliers=anchor.num_inliers,
        detail=" ".join(
            filter(
                None,
                [
                    anchor.source or "lost",
                    anchor.track is not None and anchor.track.searching and "(searching)",
                    anchor.verification and f"(check: {anchor.verification})",
                ],
            )
        ),
        track_state=TRACK_STATE[state],
        confidence=anchor.confidence,
        needs_image=anchor.needs_image,
    )
    if anchor.T_cam_obj is not None:
        out.pose.CopyFrom(matrix_to_pose(anchor.T_cam_obj))
        out.source = POSE_SOURCE[anchor.source]
        if anchor.T_world_obj is not None:
            out.world_pose.CopyFrom(matrix_to_pose(anchor.T_world_obj))
    return out


def image_needed_result(object_id: str, version: int) -> pb.PoseResult:
    return pb.PoseResult(
        object_id=object_id,
        object_version=version,
        status=TRACK_POSE_STATUS[TrackState.LOST],
        detail="image needed: this object is tracked by image",
        track_state=TRACK_STATE[TrackState.LOST],
        needs_image=True,
    )


def add_to_server(service: LocalizerService, server: grpc.Server) -> None:
    pb_grpc.add_LocalizerServicer_to_server(service, server)
