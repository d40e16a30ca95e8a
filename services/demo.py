"""`python -m services.demo`: the end-to-end demo through the services, on the embedded defaults.

Starts a mapper and a localizer on 127.0.0.1 (local-filesystem store, in-process job queue, bearer token),
renders a textured object, registers its scan through the mapping API, waits on the job, streams a
separate hand-held test video (motion blur, an occluder, a cut) through StreamPoses WITHOUT boxes (the
localizer detects and tracks), prints accuracy, tracked/estimated/lost counts and latency. Then an AR
session of the same object (a phone's device poses with drift, a relocalization jump, the object picked up
and put down elsewhere) streams twice: with its device poses (anchored in the world) and without (image
tracking, as a plain stream). Shuts everything down.

With --plain-video (`make demo-video`) it registers an object from a plain video instead: a hand-held orbit
around the object with a printed ChArUco board on the floor is written as an MP4 file; the client keeps its
frames by motion and uploads them with no poses and no box; the mapper recovers the poses (structure from
motion), finds the box and takes the metric scale from the board; the test video then streams against that
map and against the map of the same frames with their true poses and box, scored in the true object frame.
"""

from __future__ import annotations

import argparse
import json
import secrets
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from onepose.core.scan import BoardSpec, ScaleSource
from onepose.evaluation import metrics, viz
from onepose.evaluation.ar_stream import StreamFrame, source_line, summarize_ar_stream
from onepose.evaluation.registration import align, camera_errors, found_box_iou
from onepose.readers import read_scan
from onepose.readers.scan import REGISTERED
from onepose.registration.video import video_scan
from onepose.synthetic.ar_session import ARSessionConfig, ar_video_config, read_ar_session, render_ar_session
from onepose.synthetic.meshes import make_object
from onepose.synthetic.render import FloorBoard
from onepose.synthetic.video import VideoConfig, render_video, render_video_case

from .client.client import (
    OnePoseClient,
    ar_session_frames,
    at_their_timestamps,
    pose_matrix,
    pose_source_name,
    sequence_frames,
)
from .common import catalog
from .common.api import pb
from .common.config import ServiceConfig
from .common.states import TRACK_STATE
from .localizer.server import create_server as create_localizer
from .mapper.server import create_server as create_mapper

OBJECT_ID = "demo-object"
PLAIN_OBJECT_ID, GT_OBJECT_ID = "demo-plain-video", "demo-plain-video-true-poses"
PLAIN_ORBIT = VideoConfig(frames=240, deg_per_frame=1.5, occlusion=None, cut_at=None)  # 8 s, one turn
BOARD = BoardSpec(5, 7, 0.03, 0.022)
VIDEO = VideoConfig(frames=90)
AR_SESSION = ARSessionConfig(video=ar_video_config(frames=210))  # 7 s: moved at 5.2 s, jump at 3.9 s
TRACK_STATE_OF_PROTO = {proto: state for state, proto in TRACK_STATE.items()}


DEMO_MATCHERS = ("avg-nn", "gats")


def run(
    out_dir: Path, seed: int = 0, matchers: tuple[str, ...] = DEMO_MATCHERS, plain_video: bool = False
) -> dict:
    """Returns the summary of each matcher's stream (the object is mapped once)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(16)
    config = replace(
        ServiceConfig(),
        store="file://" + str((out_dir / "store").resolve()),
        queue="inprocess",
        auth_tokens=(token,),
        metrics_port=0,
    )
    mapper, mapper_service = create_mapper(config, "127.0.0.1:0")
    localizer, _ = create_localizer(config, "127.0.0.1:0")
    mapper.start()
    localizer.start()
    print(
        f"mapper on 127.0.0.1:{mapper.port}, localizer on 127.0.0.1:{localizer.port} "
        f"(store {config.store}, in-process queue)"
    )
    try:
        t0 = time.perf_counter()
        scan_dir, query_dir = render_video_case(out_dir / "data", "box", seed, VIDEO)
        scan, query = read_scan(scan_dir), read_scan(query_dir)
        print(
            f"rendered {len(scan)} scan frames and {len(query)} test frames of '{scan.name}' "
            f"in {time.perf_counter() - t0:.1f} s"
        )
        with OnePoseClient(f"127.0.0.1:{mapper.port}", f"127.0.0.1:{localizer.port}", token=token) as client:
            if plain_video:
                summaries = from_plain_video(client, mapper_service.store, out_dir, seed, query)
                (out_dir / "results-plain-video.json").write_text(
                    json.dumps(summaries, indent=1, default=float)
                )
                return summaries
            upload = client.register_scan(scan, OBJECT_ID, replace=True)
            final = client.wait_for_job(upload.job_id)
            if final.state != pb.JOB_STATE_SUCCEEDED:
                raise SystemExit(f"mapping failed: {final.message}")
            info = client.get_object(OBJECT_ID)
            print(
                f"object {OBJECT_ID} v{info.version}: {info.stats.points} points "
                f"from {info.stats.images} images, mapped in {info.stats.mapping_seconds:.1f} s"
            )
            summaries, rows = {}, []
            for matcher in matchers:
                frames = sequence_frames(query, with_pose=False)
                results = list(
                    client.stream_poses_lockstep([OBJECT_ID], frames, matcher, pb.BOX_SOURCE_DETECT)
                )
                summaries[matcher], row = report(query, results, out_dir / matcher, matcher)
                rows.append(row)
            print(viz.markdown_table(rows, list(rows[0])))
            summaries["ar_session"] = ar_streams(client, out_dir, seed)
        (out_dir / "results.json").write_text(json.dumps(summaries, indent=1))
        print(f"\nresults: {out_dir / 'results.json'}  overlays: {out_dir}/<matcher>/overlays")
    finally:
        localizer.stop(grace_s=2)
        mapper.stop(grace_s=2)
        mapper_service.close()
    return summaries


def ar_streams(client: OnePoseClient, out_dir: Path, seed: int) -> dict:
    """The AR session streamed with its device poses and without: accuracy by pose source, server time."""
    t0 = time.perf_counter()
    _, session_dir = render_ar_session(out_dir / "data", "box", seed, AR_SESSION, with_scan=False)
    session = read_ar_session(session_dir)
    print(f"\nrendered an AR session of {len(session.timestamps)} frames in {time.perf_counter() - t0:.1f} s")
    summaries, rows = {}, []
    for label, with_device_poses in (("with device poses (anchored)", True), ("plain stream", False)):
        frames = at_their_timestamps(ar_session_frames(session_dir))  # as recorded: checks run in real time
        if not with_device_poses:
            frames = (strip_device_pose(f) for f in frames)
        answers = [a for a, _ in client.stream_poses_lockstep([OBJECT_ID], frames)]
        stream = [
            StreamFrame(
                pose_matrix(a.results[0].pose) if a.results[0].status == pb.POSE_STATUS_OK else None,
                pose_source_name(a.results[0]),
                a.timings.total_ms,
            )
            for a in answers
        ]
        summary = summarize_ar_stream(stream, session)
        summaries[label] = summary
        found = [m["right_again_s"] for m in summary["reacquisition"]]
        rows.append(
            {
                "AR session": label,
                "5cm5deg": summary["metrics"]["5cm5deg"],
                "server ms p50": summary["server_ms"]["p50"],
                "server ms p99": summary["server_ms"]["p99"],
                "moved: right again after s": ", ".join("never" if f is None else f"{f:.2f}" for f in found),
                "frames by source (5cm5deg)": source_line(summary),
            }
        )
    print(viz.markdown_table(rows, list(rows[0])))
    return summaries


def from_plain_video(client: OnePoseClient, store, out_dir: Path, seed: int, query) -> dict:
    """Register the object from a plain MP4 video (no poses, no box, a board for scale) and stream the test
    video against it and against the map of the same frames with their true poses and box."""
    t0 = time.perf_counter()
    obj = make_object("box", seed)
    board = FloorBoard(
        BOARD, (float(obj.box.max[0]) + 0.03 + BOARD.squares_x * BOARD.square_length_m / 2, 0.0), 15.0
    )
    orbit_dir = out_dir / "data" / "plain-orbit"
    if not (orbit_dir / "scan.json").is_file():
        render_video(orbit_dir, obj, PLAIN_ORBIT, seed=2 * seed + 3, floor_board=board)
    orbit = read_scan(orbit_dir)
    video = out_dir / "data" / "plain-orbit.mp4"
    write_video(orbit, video, PLAIN_ORBIT.fps)
    print(f"\nrendered a plain video of {len(orbit)} frames ({video}) in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory(prefix="demo-frames-") as tmp:
        # the camera's intrinsics, as a user knows them; no poses, no box
        scan = video_scan(video, Path(tmp), "plain video", orbit.K[0], ScaleSource("board", BOARD))
        upload = client.register_scan_input(scan, PLAIN_OBJECT_ID, replace=True)
    print(f"kept {len(scan.image_paths)} of {len(orbit)} frames by motion; uploaded with no poses and no box")
    final = client.wait_for_job(upload.job_id)
    if final.state != pb.JOB_STATE_SUCCEEDED:
        raise SystemExit(f"registration failed: {final.message}")
    info = client.get_object(PLAIN_OBJECT_ID)
    r = info.registration
    size = np.round(np.subtract(info.box.max, info.box.min), 3).tolist()
    print(
        f"registered {r.registered_frames}/{r.frames} frames, scale from the board (spread "
        f"{100 * r.scale_spread:.2f} %), box {size} m, "
        f"{info.stats.points} points, in {info.stats.mapping_seconds:.1f} s"
    )
    registered = registered_scan_of(store, PLAIN_OBJECT_ID, info.version, out_dir / "data" / "registered")
    truth = orbit.subset([orbit.frame_ids.index(f) for f in registered.frame_ids])
    errors = camera_errors(registered, truth)
    alignment, _ = align(registered, truth)
    print(
        f"against the true poses: camera error (ATE) {100 * errors['ate_m']:.2f} cm, rotation "
        f"{errors['rotation_deg']:.2f} deg, scale error {100 * errors['scale_error']:.2f} %, box IoU "
        f"{found_box_iou(registered, truth):.2f}"
    )
    upload = client.register_scan(truth, GT_OBJECT_ID, replace=True, progress=False)
    if client.wait_for_job(upload.job_id, progress=False).state != pb.JOB_STATE_SUCCEEDED:
        raise SystemExit("mapping the true-pose scan failed")
    summaries, rows = {"registration": dict(errors)}, []
    for label, object_id, to_truth in (
        ("registered from the plain video", PLAIN_OBJECT_ID, alignment.pose),
        ("same frames, true poses and box", GT_OBJECT_ID, lambda T: T),
    ):
        frames = sequence_frames(query, with_pose=False)
        results = list(client.stream_poses_lockstep([object_id], frames, "avg-nn", pb.BOX_SOURCE_DETECT))
        records = []
        for response, _ in results:
            result = response.results[0]
            T = to_truth(pose_matrix(result.pose)) if result.status == pb.POSE_STATUS_OK else None
            records.append((T, query.T_cam_obj[query.frame_ids.index(response.frame_id)]))
        summary = metrics.summarize(records, query.diameter)
        summaries[label] = summary
        rows.append(
            {"map": label, "frames": summary["frames"], "failures": summary["failures"], **summary["metrics"]}
        )
    print(viz.markdown_table(rows, list(rows[0])))
    return summaries


def write_video(seq, path: Path, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (640, 480))
    try:
        for i in range(len(seq)):
            writer.write(cv2.cvtColor(seq.load_image(i), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def registered_scan_of(store, object_id: str, version: int, into: Path):
    """The registered scan the mapper stored beside the upload (poses in the object frame it found)."""
    catalog.download_scan(store, object_id, version, into=into)
    return read_scan(into, REGISTERED)


def strip_device_pose(frame: pb.Frame) -> pb.Frame:
    frame.ClearField("device_pose")
    del frame.gravity[:]
    return frame


def report(query, results, out_dir: Path, matcher: str) -> tuple[dict, dict]:
    """Accuracy, tracking states and latency of one stream: (summary, table row); overlays go to out_dir."""
    index = {fid: i for i, fid in enumerate(query.frame_ids)}
    records, server_ms, client_ms = [], [], []
    state_ms: dict[str, list[float]] = {state: [] for state in TRACK_STATE}
    for response, round_trip in results:
        i = index[response.frame_id]
        r = response.results[0]
        T = pose_matrix(r.pose) if r.status == pb.POSE_STATUS_OK else None
        records.append((T, query.T_cam_obj[i]))
        server_ms.append(response.timings.total_ms)
        client_ms.append(round_trip)
        state_ms.setdefault(TRACK_STATE_OF_PROTO.get(r.track_state, "untracked"), []).append(
            response.timings.total_ms
        )
        if i % max(1, len(query) // 6) == 0:
            viz.save_overlay(
                out_dir / "overlays" / f"{response.frame_id}.jpg",
                query.load_image(i),
                query.K[i],
                query.T_cam_obj[i],
                T,
                query.box,
                f"{matcher} via StreamPoses",
            )
    points = metrics.load_model_points(query.mesh_path, query.mesh_scale) if query.mesh_path else None
    summary = metrics.summarize(records, query.diameter, points=points)
    summary["latency_ms"] = {
        "server": metrics.percentiles(server_ms),
        "round_trip": metrics.percentiles(client_ms),
    }
    summary["track_states"] = {name: len(ms) for name, ms in state_ms.items()}
    summary["server_ms_by_state"] = {name: metrics.percentiles(ms) for name, ms in state_ms.items()}
    row = {
        "method": f"{matcher} (StreamPoses, no boxes)",
        "frames": summary["frames"],
        "failures": summary["failures"],
        **summary["metrics"],
        **summary["track_states"],
        "server ms p50 tracked": summary["server_ms_by_state"]["tracked"]["p50"],
        "server ms p50 estimated": summary["server_ms_by_state"]["estimated"]["p50"],
        "round trip ms p50": summary["latency_ms"]["round_trip"]["p50"],
        "round trip ms p90": summary["latency_ms"]["round_trip"]["p90"],
    }
    return summary, row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--matcher", action="append", help=f"repeatable; default: {' '.join(DEMO_MATCHERS)}")
    parser.add_argument(
        "--plain-video", action="store_true", help="register the object from a plain video (no poses, no box)"
    )
    args = parser.parse_args()
    run(args.out, args.seed, tuple(args.matcher or DEMO_MATCHERS), args.plain_video)


if __name__ == "__main__":
    main()
