"""`python -m services.client register | objects | stream | loadtest` against running services."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import Counter
from pathlib import Path

import cv2
import grpc
import numpy as np

from onepose.core.scan import ScanInput, parse_scale
from onepose.core.sequence import Box3D, DataError, check_intrinsics, parse_intrinsics
from onepose.evaluation import viz
from onepose.readers import read_bop_scene
from onepose.registration.video import video_scan

from ..common.api import pb
from ..common.config import ClientConfig
from .client import (
    OnePoseClient,
    ar_session_frames,
    at_their_timestamps,
    make_frame,
    pose_matrix,
    pose_source_name,
    read_sequence_dir,
    sequence_frames,
)
from .loadtest import loadtest

# auto: the frame's box when sent, else the tracked pose's box, else the server's detector;
# detect: never a frame box
ANCHORING = {"auto": pb.ANCHORING_MODE_UNSPECIFIED, "off": pb.ANCHORING_MODE_OFF}
BOX_SOURCES = {
    "auto": pb.BOX_SOURCE_UNSPECIFIED,
    "frame": pb.BOX_SOURCE_FRAME,
    "full": pb.BOX_SOURCE_FULL,
    "detect": pb.BOX_SOURCE_DETECT,
}


def load_sequence(args: argparse.Namespace):
    if args.bop_root:
        return read_bop_scene(args.bop_root, args.scene, args.object, None)
    return read_sequence_dir(args.path)


def video_frames(path: Path, K: np.ndarray):
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataError(f"{path}: cannot open video")
    n = 0
    while True:
        ok, bgr = capture.read()
        if not ok:
            return
        yield (
            make_frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), K, f"{n:06d}"),
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        )
        n += 1


def cmd_register(client: OnePoseClient, args) -> None:
    with tempfile.TemporaryDirectory(prefix="onepose-frames-") as tmp:
        if args.video:
            scan = plain_video_scan(args, Path(tmp))
            upload = client.register_scan_input(
                scan, args.object_id, feature=args.feature, replace=args.replace
            )
            count = len(scan.image_paths)
        else:
            seq = load_sequence(args)
            upload = client.register_scan(seq, args.object_id, feature=args.feature, replace=args.replace)
            count = len(seq)
    print(f"uploaded {count} frames as {args.object_id} (job {upload.job_id})")
    if not args.no_wait:
        final = client.wait_for_job(upload.job_id)
        print(f"job {final.job_id}: {pb.JobState.Name(final.state)} {final.message}")
        if final.state != pb.JOB_STATE_SUCCEEDED:
            sys.exit(1)
        info = client.get_object(args.object_id)
        if info.HasField("registration"):
            r = info.registration
            units = "m" if r.metric else "object units"
            print(
                f"registered {r.registered_frames}/{r.frames} frames ({r.models} models), scale from "
                f"{pb.ScaleSourceKind.Name(r.scale_source)} (spread {100 * r.scale_spread:.1f} %), box "
                f"{np.round(np.subtract(info.box.max, info.box.min), 4).tolist()} {units}"
            )


def plain_video_scan(args, frames_dir: Path) -> ScanInput:
    """An unposed scan of the frames --video keeps by motion, written under frames_dir."""
    K = None if args.intrinsics is None else parse_intrinsics(args.intrinsics, "--intrinsics")
    scan = video_scan(
        args.video, frames_dir, args.object_id, K, parse_scale(args.board, args.known_dimension)
    )
    print(f"kept {len(scan.image_paths)} frames of {args.video} by motion")
    return scan


def cmd_objects(client: OnePoseClient, args) -> None:
    for info in client.list_objects():
        print(
            f"{info.object_id}\tv{info.version}\t{pb.ObjectStatus.Name(info.status)}\t"
            f"{info.stats.points} points\t{info.error}"
        )


def cmd_stream(client: OnePoseClient, args) -> None:
    """Stream a sequence directory or a video; writes poses.json and an overlay video of the predicted box."""
    session = None
    if args.ar_session:
        from onepose.synthetic.ar_session import read_ar_session

        session = read_ar_session(args.ar_session)
        seq = session.sequence
        frames = at_their_timestamps(list(ar_session_frames(args.ar_session)))
        views = {fid: (seq.load_image(i), seq.K[i]) for i, fid in enumerate(seq.frame_ids)}
    elif args.video:
        fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
        K = check_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), "--intrinsics")
        pairs = list(video_frames(args.video, K))
        frames = [frame for frame, _ in pairs]
        views = {frame.frame_id: (image, K) for frame, image in pairs}
    else:
        seq = read_sequence_dir(args.path)
        frames = list(sequence_frames(seq, with_pose=False))
        views = {fid: (seq.load_image(i), seq.K[i]) for i, fid in enumerate(seq.frame_ids)}
    info = client.get_object(args.object_id)
    box = Box3D(np.array(info.box.min), np.array(info.box.max))
    args.out.mkdir(parents=True, exist_ok=True)
    poses, writer = [], None
    options = {"anchoring": ANCHORING[args.anchoring], "verify_interval_s": args.verify_interval}
    # a recorded AR session: every frame answered, none dropped, at the pace it was recorded
    if args.lockstep or session is not None:
        responses = (
            response
            for response, _ in client.stream_poses_lockstep(
                [args.object_id],
                frames,
                args.matcher,
                BOX_SOURCES[args.box],
                lockstep=session is None,  # a session's frames come at its pace: live
                **options,
            )
        )
    else:
        responses = client.stream_poses(
            [args.object_id], frames, matcher=args.matcher, box_source=BOX_SOURCES[args.box], **options
        )
    for response in responses:
        entry = {"frame_id": response.frame_id, "status": pb.PoseStatus.Name(response.status)}
        if response.status != pb.POSE_STATUS_SKIPPED:
            r = response.results[0]
            T = pose_matrix(r.pose) if r.status == pb.POSE_STATUS_OK else None
            entry.update(
                pose_status=pb.PoseStatus.Name(r.status),
                track_state=pb.TrackState.Name(r.track_state),
                source=pose_source_name(r),
                confidence=r.confidence,
                inliers=r.num_inliers,
                total_ms=response.timings.total_ms,
                T_cam_obj=None if T is None else T.tolist(),
            )
            image, K = views[response.frame_id]
            drawn = viz.overlay(image, K, None, T, box, response.frame_id)
            if writer is None:
                writer = cv2.VideoWriter(
                    str(args.out / "overlay.mp4"),
                    cv2.VideoWriter_fourcc(*"mp4v"),
                    args.video_fps,
                    (drawn.shape[1], drawn.shape[0]),
                )
            writer.write(cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
        poses.append(entry)
    if writer is not None:
        writer.release()
    (args.out / "poses.json").write_text(json.dumps(poses, indent=1))
    found = sum(1 for p in poses if p.get("pose_status") == "POSE_STATUS_OK")
    states = Counter(
        p["track_state"].removeprefix("TRACK_STATE_").lower() for p in poses if "track_state" in p
    )
    print(
        f"{len(poses)} responses, {found} poses "
        f"({', '.join(f'{n} {s}' for s, n in sorted(states.items()))}); "
        f"wrote {args.out / 'poses.json'} and {args.out / 'overlay.mp4'}"
    )
    if session is not None:
        print_ar_accuracy(poses, session, args.out)


def print_ar_accuracy(poses: list[dict], session, out: Path) -> None:
    """Accuracy against the session's ground truth, by pose source (a synthetic or annotated session)."""
    from onepose.evaluation.ar_stream import StreamFrame, source_line, summarize_ar_stream

    frames = [
        StreamFrame(
            None if p.get("T_cam_obj") is None else np.array(p["T_cam_obj"]),
            p.get("source", "lost"),
            p.get("total_ms"),
        )
        for p in poses
    ]
    summary = summarize_ar_stream(frames, session)
    (out / "accuracy.json").write_text(json.dumps(summary, indent=1))
    moves = ", ".join(
        "never" if m["right_again_s"] is None else f"{m['right_again_s']:.2f} s"
        for m in summary["reacquisition"]
    )
    print(
        f"5cm5deg {summary['metrics']['5cm5deg']:.3f} over {summary['frames']} frames; by source: "
        f"{source_line(summary)}; server ms p50 {summary['server_ms']['p50']:.1f}; "
        f"poses right again after the object was moved: {moves or 'no move'}; wrote {out / 'accuracy.json'}"
    )


def cmd_loadtest(client: OnePoseClient, args) -> None:
    seq = read_sequence_dir(args.path)
    frames = list(sequence_frames(seq, with_pose=False))
    result = loadtest(
        client,
        args.object_id,
        frames,
        args.streams,
        args.fps,
        args.duration,
        args.matcher,
        BOX_SOURCES[args.box],
        disable_tracking=args.no_tracking,
        truth=list(seq.T_cam_obj),
        ramp_s=args.ramp,
    )
    rows = [
        {
            "streams": result["streams"],
            "target fps": result["target_fps"],
            "achieved fps/stream": result["achieved_fps_per_stream"],
            "p50 ms": result["latency_ms"]["p50"],
            "p95 ms": result["latency_ms"]["p95"],
            "p99 ms": result["latency_ms"]["p99"],
            "skipped": result["skipped"],
            "lost": result["lost"],
            "5cm5deg": (result["accuracy"] or {}).get("5cm5deg"),
            "errors": sum(result["errors"].values()),
        }
    ]
    print(viz.markdown_table(rows, list(rows[0])))
    print(
        "server stage p50 ms:",
        {k: round(v, 1) for k, v in result["server_stage_ms_p50"].items() if v is not None},
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))


def main(argv: list[str] | None = None) -> None:
    defaults = ClientConfig()
    parser = argparse.ArgumentParser(prog="python -m services.client")
    parser.add_argument("--mapper", default=defaults.mapper)
    parser.add_argument("--localizer", default=defaults.localizer)
    parser.add_argument("--token", default=defaults.token)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "register", help="upload a scan (scan/OnePose layout directory, or a BOP object) and map it"
    )
    p.add_argument("path", nargs="?", type=Path)
    p.add_argument("--object-id", required=True)
    p.add_argument("--feature", default="xfeat")
    p.add_argument("--replace", action="store_true", help="upload a new version of an existing object")
    p.add_argument("--no-wait", action="store_true")
    p.add_argument("--bop-root", type=Path)
    p.add_argument("--scene", type=int)
    p.add_argument("--object", type=int)
    p.add_argument(
        "--video", type=Path, help="a plain video file or image folder (no poses, no box): registered by SfM"
    )
    p.add_argument("--intrinsics", help="--video: fx,fy,cx,cy of its frames; default: estimated")
    p.add_argument(
        "--board", help="--video: metric scale from a ChArUco board in view, SXxSY:SQUARE_M:MARKER_M[:DICT]"
    )
    p.add_argument(
        "--known-dimension",
        help="--video: metric scale from one side of the box, AXIS=METRES (length, width or height)",
    )
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("objects", help="list registered objects")
    p.set_defaults(func=cmd_objects)

    for name, func, help_text in (
        ("stream", cmd_stream, "stream frames, save poses + overlay video"),
        ("loadtest", cmd_loadtest, "concurrent streams at a fixed rate"),
    ):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("path", nargs="?", type=Path, help="sequence directory (scan or OnePose layout)")
        p.add_argument("--object-id", required=True)
        p.add_argument(
            "--matcher", default="", help="2D-3D matcher (default: the localizer's, avg-nn unless set)"
        )
        p.add_argument("--box", choices=sorted(BOX_SOURCES), default="auto")
        p.set_defaults(func=func)
        if name == "stream":
            p.add_argument("--video", type=Path)
            p.add_argument(
                "--ar-session",
                type=Path,
                help="an AR session folder (device poses, gravity): prints accuracy by pose source",
            )
            p.add_argument(
                "--anchoring",
                choices=sorted(ANCHORING),
                default="auto",
                help="frames with device poses: anchor located objects in the world (auto) or track by image",
            )
            p.add_argument("--verify-interval", type=float, default=0.0, help="seconds between anchor checks")
            p.add_argument("--intrinsics", help="fx,fy,cx,cy of the video")
            p.add_argument("--video-fps", type=float, default=10.0)
            p.add_argument(
                "--lockstep",
                action="store_true",
                help="send each frame after the previous answer: no frame is dropped",
            )
            p.add_argument("--out", type=Path, default=Path("outputs/stream"))
        else:
            p.add_argument("--streams", type=int, default=2)
            p.add_argument("--fps", type=float, default=5.0)
            p.add_argument("--duration", type=float, default=10.0)
            p.add_argument(
                "--ramp",
                type=float,
                default=0.0,
                help="start the streams evenly over this many s (0: at once)",
            )
            p.add_argument(
                "--no-tracking",
                action="store_true",
                help="estimate every frame (StreamConfig.disable_tracking)",
            )
            p.add_argument("--out", type=Path)

    args = parser.parse_args(argv)
    with OnePoseClient(args.mapper, args.localizer, args.token) as client:
        try:
            args.func(client, args)
        except grpc.RpcError as e:
            sys.exit(f"{args.command}: {e.code().name}: {e.details()}")
        except DataError as e:
            sys.exit(f"{args.command}: {e}")


if __name__ == "__main__":
    main()
