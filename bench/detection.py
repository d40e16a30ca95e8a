"""Box-free estimation (bundle-only detector + estimator) per frame: success, cost, frames without the object.

    python bench/detection.py --out bench/results/detection [--synthetic-step 8] [--lmo-step 2]

Every frame runs every configuration, interleaved (so machine noise hits them alike):
- before: the default `DetectorConfig` with the nearest-neighbour search of 926f997: every similarity of
  a frame description to the map in one matrix (run on this revision's code, as one block of
  `nearest_neighbours`). (Until 926f997 "before" was 6685c7b's PnP RANSAC of 1000 trials:
  bench/results/detection/results.md.)
- now: the default `DetectorConfig`: the frame described at 512, 1024 and 1536 px (scales 1 and 1/2 at
  their crop scale, their 6 windows with the most keypoints that resemble the map; the 1/4 windows ranked
  by their coarse poses on the 1536 px description, the best 4 described on their own at the crop scale),
  PnP RANSAC of 200 trials, similarities in blocks.
Both send each scale's candidate straight into the estimator, stopping at the first estimate with 30
inliers (`localize_without_box`).
- before / now, one level per frame (frames without the object only): what a lost stream pays per frame
  with the tracker's `spread_detection`, one level (the scales that share a description) per frame: the
  mean cost over the levels (after a full round the tracker scans the next level once its budget,
  `TrackerConfig.lost_scan_ms` per frame, pays for it; --reacquisition measures that).

Data (no GT box is used, GT poses only score):
- synthetic: the rendered videos of bench/track.py (outputs/bench-track/KIND/video, their scans' bundles;
  rendered and mapped when missing), every --synthetic-step-th frame;
- lmo: LM-O scene 2, every object, query frames 2:200:4 (every --lmo-step-th), bundles mapped on 0:200:4
  (reused from --lmo-bundles, mapped there when missing);
- absent: each synthetic video's frames against another object's bundle (the object is not there: any pose
  is a false detection).

Re-acquisition (--reacquisition): a tracked stream (the service's `Tracker`) sees --absent-frames (+0, +1, ...
for each return) frames of another object's video, then its own object's video from several start frames: the
frames it takes to report a right pose (5cm5deg) once the object is there, and the mean server cost of a frame
while it is not, with the tracker's `spread_detection` (a full scan on the first lost frame, then one level
per frame, and after that round the next level once the budget of --lost-scan-ms per lost frame pays for a
level's mean cost) and without (every scale on every lost frame); --service: as the localizer service tracks
while its estimator is busy (one level even on the first lost frame; the all-scales run left out).
--return-scale F: the object comes back F times smaller, its video's frames scaled about their centre onto the
absent video's frames (K scaled exactly): at 0.4 the objects' 250-420 px become 100-170 px, LM-O's larger
ones. Writes OUT/reacquisition.md (reacquisition_service.md, or --name) and .json.

Metrics: detection success (IoU >= 0.5 between the detection box and the GT box, both the projected 3D box),
5cm5deg of the final pose (no pose counts as a failure), ms per frame (detector + estimator, and the
detector alone: "detector ms"). Writes
OUT/results.md and OUT/results.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
from common import (
    LMO_SCENE,
    NAMES,
    REPO,
    TRACK_VIDEOS,
    default_root,
    lmo_sequences,
    machine_info,
    track_video_case,
    write_results,
)
from tqdm import tqdm

from onepose.core.bundle import Bundle, load_bundle, save_bundle
from onepose.core.sequence import PosedSequence
from onepose.evaluation import metrics
from onepose.evaluation.track import gt_box
from onepose.evaluation.viz import markdown_table
from onepose.features import matching
from onepose.features.extractors import XFEAT_RUNTIMES, set_xfeat_runtime
from onepose.localization.detection import Detector, box_iou, localize_without_box
from onepose.localization.localizer import Localizer
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import list_bop_objects
from onepose.tracking.tracker import Tracker, TrackerConfig, TrackState

BLOCK_ELEMENTS = matching.BLOCK_ELEMENTS
ABSENT = {"box": "cylinder", "cylinder": "composite", "composite": "box", "held-box": "turntable-cylinder"}
WHOLE_MATRIX = 2**62  # similarities per block of nearest_neighbours: all at once, as before
CONFIGS = ("before", "now")
SPREAD = ", one level per frame"


def lmo_case(root: Path, bundles: Path, obj: int) -> tuple[Bundle, PosedSequence]:
    map_seq, query = lmo_sequences(root, obj)
    bundle_path = bundles / f"obj_{obj:02d}.safetensors"
    if not bundle_path.is_file():
        bundles.mkdir(parents=True, exist_ok=True)
        save_bundle(build_bundle(map_seq, MappingConfig()), bundle_path)
    return load_bundle(bundle_path), query


class Engines:
    """The estimator and the detector of one bundle (the configurations differ in the search only)."""

    def __init__(self, bundle: Bundle):
        self.localizer = Localizer(bundle)
        self.detector = Detector(bundle)

    def prepare(self, image_shape: tuple[int, ...]) -> None:
        self.detector.prepare(*image_shape[:2])


def run_frame(engines: Engines, config: str, image: np.ndarray, K: np.ndarray) -> tuple:
    """(detection, pose or None, ms, ms of the detector alone) of one configuration on one frame."""

    def estimate(box: np.ndarray):
        return engines.localizer(image, K, box)

    detector = engines.detector
    matching.BLOCK_ELEMENTS = WHOLE_MATRIX if config.startswith("before") else BLOCK_ELEMENTS
    t0 = time.perf_counter()
    if not config.endswith(SPREAD):
        detection, result = localize_without_box(detector, estimate, image, K)
        ms = (time.perf_counter() - t0) * 1000
    else:
        # each level on its own, as consecutive lost frames scan them: the cost is their mean, and any pose
        # a level returns is a false one
        ms_levels, found = [], None
        for scales in detector.levels:
            t = time.perf_counter()
            detection, r = localize_without_box(detector, estimate, image, K, scales=scales)
            ms_levels.append((time.perf_counter() - t) * 1000)
            found = found or (r if r is not None and r.success else None)
        result, ms = found, float(np.mean(ms_levels))
    T = None if result is None or not result.success else result.T_cam_obj
    return detection, T, ms, detection.timings_ms.total


def evaluate(
    engines: Engines, query: PosedSequence, frames: list[int], present: bool, label: str
) -> dict[str, dict]:
    configs = CONFIGS if present else (*CONFIGS, *(c + SPREAD for c in CONFIGS))
    engines.prepare(query.load_image(frames[0]).shape)
    keys = ("ious", "poses", "ms", "detect_ms", "truth")
    out: dict[str, dict] = {c: {k: [] for k in keys} for c in configs}
    for i in tqdm(frames, desc=label, unit="frame", leave=False):
        image = query.load_image(i)
        for config in configs:
            detection, T, ms, detect_ms = run_frame(engines, config, image, query.K[i])
            record = out[config]
            record["ms"].append(ms)
            record["detect_ms"].append(detect_ms)
            record["poses"].append(T)
            record["truth"].append(query.T_cam_obj[i])
            if present:
                record["ious"].append(box_iou(detection.box, gt_box(query, i)) if detection.success else 0.0)
    return out


def row(group: str, label: str, config: str, record: dict, present: bool) -> dict:
    ms = np.array(record["ms"])
    found = np.array([T is not None for T in record["poses"]])
    r: dict = {"data": group, "sequence": label, "config": config, "frames": len(ms)}
    if present:
        errors = metrics.frame_errors(list(zip(record["poses"], record["truth"], strict=True)))
        r["detect ok"] = float(np.mean(np.array(record["ious"]) >= 0.5))
        r["5cm5deg"] = float(np.mean(metrics.cmdeg_success(errors["t_err_cm"], errors["R_err_deg"], 5)))
    else:
        r["false pose"] = float(found.mean())
    r.update(
        {"ms p50": float(np.median(ms)), "ms p95": float(np.percentile(ms, 95)), "ms mean": float(ms.mean())}
    )
    r["detector ms p50"] = float(np.median(record["detect_ms"]))
    return r


class Shrunk:
    """A video's frames scaled by `scale` about their centre onto another video's frames of the same size:
    the object smaller in the frame amid clutter, its pose unchanged (K scaled exactly)."""

    def __init__(self, video: PosedSequence, canvas: PosedSequence, scale: float):
        self.video, self.canvas, self.scale = video, canvas, scale
        h, w = video.load_image(0).shape[:2]
        offset = ((1 - scale) * (w - 1) / 2, (1 - scale) * (h - 1) / 2)
        self.A = np.array([[scale, 0, offset[0]], [0, scale, offset[1]]])
        self.K, self.T_cam_obj = np.vstack([self.A, [0, 0, 1]]) @ video.K, video.T_cam_obj

    def __len__(self) -> int:
        return len(self.video)

    def load_image(self, i: int) -> np.ndarray:
        image = self.canvas.load_image(i % len(self.canvas))
        h, w = image.shape[:2]
        frame = cv2.warpAffine(self.video.load_image(i), self.A, (w, h), flags=cv2.INTER_AREA)
        inside = cv2.warpAffine(np.ones((h, w), np.uint8), self.A, (w, h), flags=cv2.INTER_NEAREST) > 0
        image[inside] = frame[inside]
        return image


def reacquisition(
    bundle: Bundle,
    video: PosedSequence | Shrunk,
    absent: PosedSequence,
    starts: list[int],
    absent_frames: int,
    service: bool = False,
    budgets: tuple[float, ...] = (TrackerConfig.lost_scan_ms,),
) -> list[dict]:
    """Per tracker config: frames from the object's return to a right pose, and ms per absent frame.
    service: as a busy localizer service tracks: spread detection, one level even on the first lost frame.
    budgets: the tracker's `lost_scan_ms` values to run (spread detection)."""
    rows = []
    configs = [TrackerConfig(lost_scan_ms=ms) for ms in budgets]
    for config in configs if service else [*configs, TrackerConfig(spread_detection=False)]:
        spread = config.spread_detection
        tracker = Tracker(bundle, config=config)
        delays, absent_ms = [], []
        for k, start in enumerate(starts):
            tracker.reset()
            # absences of different lengths: the object comes back at every phase of the lost-frame scans
            for i in range(absent_frames + k):
                j = i % len(absent)
                result = tracker(absent.load_image(j), absent.K[j], scan_all=not service)
                absent_ms.append(result.timings_ms.total)
            delay = None
            for n, i in enumerate(range(start, min(start + 30, len(video)))):
                result = tracker(video.load_image(i), video.K[i])
                if result.state != TrackState.LOST:
                    errors = metrics.frame_errors([(result.T_cam_obj, video.T_cam_obj[i])])
                    if metrics.cmdeg_success(errors["t_err_cm"], errors["R_err_deg"], 5)[0]:
                        delay = n
                        break
            delays.append(delay)
        found = [d for d in delays if d is not None]
        rows.append(
            {
                "spread_detection": spread,
                "lost_scan_ms": config.lost_scan_ms if spread else None,
                "returns": len(delays),
                "found within 30 frames": len(found) / len(delays),
                "frames to a right pose, mean": float(np.mean(found)) if found else None,
                "frames to a right pose, max": max(found) if found else None,
                "absent ms mean": float(np.mean(absent_ms)),
                "absent ms p95": float(np.percentile(absent_ms, 95)),
                "delays": delays,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/detection"))
    parser.add_argument("--data", type=Path, default=REPO / "outputs" / "bench-track")
    parser.add_argument("--synthetic", nargs="*", default=list(TRACK_VIDEOS), choices=list(TRACK_VIDEOS))
    parser.add_argument("--synthetic-step", type=int, default=8)
    parser.add_argument("--absent-step", type=int, default=10)
    parser.add_argument("--lmo", nargs="*", type=int, default=None, help="LM-O objects (default: scene 2's)")
    parser.add_argument("--lmo-step", type=int, default=2, help="every n-th of the query frames 2:200:4")
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--lmo-bundles", type=Path, default=REPO / "outputs" / "bench-detection")
    parser.add_argument(
        "--reacquisition",
        action="store_true",
        help="the re-acquisition test instead",
    )
    parser.add_argument("--absent-frames", type=int, default=12)
    parser.add_argument("--start-step", type=int, default=40, help="frames between the returns' starts")
    parser.add_argument(
        "--return-scale",
        type=float,
        default=1.0,
        help="the object comes back this much smaller, amid the absent video's frames",
    )
    parser.add_argument(
        "--lost-scan-ms",
        type=float,
        nargs="+",
        default=[TrackerConfig.lost_scan_ms],
        help="the tracker's lost_scan_ms values to run",
    )
    parser.add_argument(
        "--service",
        action="store_true",
        help="re-acquisition as a busy localizer service tracks: one level even on the first lost frame",
    )
    parser.add_argument("--name", help="results file stem (default reacquisition[_service])")
    parser.add_argument(
        "--xfeat-runtime", choices=XFEAT_RUNTIMES, default="auto", help="as the services run (default auto)"
    )
    args = parser.parse_args()
    print(f"XFeat runs on {set_xfeat_runtime(args.xfeat_runtime)}")
    if args.reacquisition:
        main_reacquisition(args)
        return

    rows, cases = [], {}
    for name in args.synthetic:
        bundle, video = track_video_case(args.data, name)
        frames = list(range(0, len(video), args.synthetic_step))
        cases[("synthetic", name)] = (evaluate(Engines(bundle), video, frames, True, name), True)
    for name, other in ABSENT.items():
        if name not in args.synthetic or other not in args.synthetic:
            continue
        bundle, _ = track_video_case(args.data, other)
        _, video = track_video_case(args.data, name)
        frames = list(range(0, len(video), args.absent_step))
        label = f"{name} video, {other} map"
        cases[("absent", label)] = (evaluate(Engines(bundle), video, frames, False, label), False)
    if args.root.is_dir():
        objects = args.lmo or list_bop_objects(args.root, LMO_SCENE)
        for obj in objects:
            bundle, query = lmo_case(args.root, args.lmo_bundles, obj)
            frames = list(range(0, len(query), args.lmo_step))
            label = f"{obj} {NAMES.get(obj, '')}"
            cases[("lmo", label)] = (evaluate(Engines(bundle), query, frames, True, label), True)
    else:
        print(f"LM-O not found at {args.root}: its rows are left out")

    for (group, label), (records, present) in cases.items():
        rows += [row(group, label, c, records[c], present) for c in records]
    means = []
    for group, config in dict.fromkeys((r["data"], r["config"]) for r in rows):
        mine = [r for r in rows if r["data"] == group and r["config"] == config]
        mean = {"data": group, "sequence": "mean", "config": config, "frames": sum(r["frames"] for r in mine)}
        for key in mine[0]:
            if key not in mean:
                mean[key] = float(np.mean([r[key] for r in mine]))
        means.append(mean)
    columns = ["data", "sequence", "config", "frames", "detect ok", "5cm5deg", "false pose"]
    columns += ["ms p50", "ms p95", "ms mean", "detector ms p50"]
    table = [{c: r.get(c) for c in columns} for r in rows + means]
    mean_table = [{c: r.get(c) for c in columns} for r in means]
    body = "## Mean per data set\n\n" + markdown_table(mean_table, columns)
    body += "\n\n## Per sequence\n\n" + markdown_table(table, columns)
    print(body)
    write_results(
        args.out,
        "results",
        "Box-free estimation: bundle-only detector + estimator",
        body,
        {"machine": machine_info(), "rows": rows, "means": means},
    )


def main_reacquisition(args: argparse.Namespace) -> None:
    rows = []
    for name, other in ABSENT.items():
        if name not in args.synthetic or other not in args.synthetic:
            continue
        bundle, video = track_video_case(args.data, name)
        _, absent = track_video_case(args.data, other)
        starts = list(range(0, len(video) - 30, args.start_step))
        returning = video if args.return_scale == 1 else Shrunk(video, absent, args.return_scale)
        for r in reacquisition(
            bundle, returning, absent, starts, args.absent_frames, args.service, tuple(args.lost_scan_ms)
        ):
            rows.append({"video": name, "absent frames from": other, "return scale": args.return_scale, **r})
    columns = [c for c in rows[0] if c != "delays"]
    body = markdown_table(rows, columns)
    print(body)
    write_results(
        args.out,
        args.name or ("reacquisition_service" if args.service else "reacquisition"),
        f"Re-acquisition after {args.absent_frames}+ frames without the object (tracked stream, no boxes"
        + (", as the localizer service tracks)" if args.service else ")"),
        body,
        {"machine": machine_info(), "rows": rows},
    )


if __name__ == "__main__":
    main()
