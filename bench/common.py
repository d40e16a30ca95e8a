"""What the bench scripts share: the LM-O protocol, the held-out synthetic objects, results headers.

Scripts run as `python bench/NAME.py`, so `from common import ...` resolves through the script's folder.
"""

from __future__ import annotations

import datetime
import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onepose.core.bundle import Bundle, bundle_to_bytes, load_bundle, save_bundle
from onepose.core.memory import DEFAULT_KEEP_MB, keep_freed_memory
from onepose.core.scan import BoardSpec
from onepose.core.sequence import PosedSequence
from onepose.evaluation import metrics
from onepose.evaluation.evaluate import machine_info, query_box
from onepose.features.matching import PairMatcherConfig
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_bop_scene, read_scan
from onepose.synthetic.meshes import make_object
from onepose.synthetic.render import FloorBoard
from onepose.synthetic.video import VideoConfig, render_video, render_video_case, still_camera_config
from onepose.training.data import TrainingDataConfig, object_seed, render_object_scans
from services.common import catalog
from services.common.storage import ObjectStore

REPO = Path(__file__).resolve().parents[1]

# every bench process allocates as the services do (ONEPOSE_MALLOC_KEEP_MB's default), so that its timings
# are theirs
keep_freed_memory(int(os.environ.get("ONEPOSE_MALLOC_KEEP_MB", DEFAULT_KEEP_MB)))

# LM-O protocol: test scene 2, every 4th of its first 200 frames maps, the frames 2 later query
LMO_SCENE = 2
LMO_MAP_FRAMES = slice(0, 200, 4)
LMO_QUERY_FRAMES = slice(2, 200, 4)
NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}

DEFAULT_MAPPING = MappingConfig()
# the ablation's held-out synthetic objects (the "test" seed range of onepose.training.data)
ABLATION_MAPPING = MappingConfig(pair_matcher=PairMatcherConfig("nn"))  # as the GATs training data
SYNTHETIC_QUERIES = 16


def slice_text(s: slice) -> str:
    return f"{s.start}:{s.stop}:{s.step}"


LMO_PROTOCOL = f"map {slice_text(LMO_MAP_FRAMES)}, query {slice_text(LMO_QUERY_FRAMES)}"


def default_root() -> Path:
    """LM-O in ONEPOSE_SHARED_DATA, else in the shared/ folder beside the checkout."""
    env = os.environ.get("ONEPOSE_SHARED_DATA")
    base = Path(env) if env else REPO.parent / "shared" / "data"
    return base / "bop" / "lmo"


def lmo_sequences(root: Path, obj: int) -> tuple[PosedSequence, PosedSequence]:
    """(map, query) sequences of one LM-O object under the protocol."""
    return (
        read_bop_scene(root, LMO_SCENE, obj, LMO_MAP_FRAMES),
        read_bop_scene(root, LMO_SCENE, obj, LMO_QUERY_FRAMES),
    )


def lmo_dataset(obj: int) -> dict:
    """The `dataset` entry of an LM-O object's results."""
    return {"format": "bop", "scene": LMO_SCENE, "object": obj}


def lmo_label(obj: int) -> str:
    return f"{obj} {NAMES.get(obj, '')}"


def synthetic_objects(data: Path, count: int, queries: int = SYNTHETIC_QUERIES) -> list[tuple[str, Path]]:
    """(name, folder) of the first `count` held-out objects, `queries` views each in another scene, rendered
    into data/ when missing."""
    objects = []
    for i in range(count):
        folder = data / f"test_{i:03d}"
        if not (folder / "query" / "scan.json").is_file():
            render_object_scans(object_seed("test", i), folder, TrainingDataConfig(n_query=queries))
        objects.append((f"test_{i:03d}", folder))
    return objects


BOARD = BoardSpec(5, 7, 0.03, 0.022)
SCAN_VIDEO = VideoConfig(frames=180, occlusion=None, cut_at=None)
TEST_VIDEO = VideoConfig(frames=200)


def render_case(root: Path, kind: str, seed: int) -> tuple[Path, Path]:
    """The registration benches' case: a scan video with a board on the floor and a test video."""
    scan_dir, test_dir = root / "scan-video", root / "test"
    obj = make_object(kind, seed)
    if not (scan_dir / "scan.json").is_file():
        board_w = BOARD.squares_x * BOARD.square_length_m
        board = FloorBoard(BOARD, (float(obj.box.max[0]) + 0.03 + board_w / 2, 0.0), yaw_deg=15.0)
        render_video(scan_dir, obj, SCAN_VIDEO, seed=3 * seed + 1, floor_board=board)
    if not (test_dir / "scan.json").is_file():
        render_video(test_dir, obj, TEST_VIDEO, seed=3 * seed + 2)
    return scan_dir, test_dir


# name: (object kind, render seed, video), as bench/track.py renders them
TRACK_VIDEOS = {
    "box": ("box", 0, VideoConfig()),
    "cylinder": ("cylinder", 1, VideoConfig()),
    "composite": ("composite", 2, VideoConfig()),
    "held-box": ("box", 10, still_camera_config("held")),
    "held-composite": ("composite", 11, still_camera_config("held")),
    "turntable-cylinder": ("cylinder", 12, still_camera_config("turntable")),
}


def track_video_case(data: Path, name: str) -> tuple[Bundle, PosedSequence]:
    """The bench/track.py video and its scan's bundle, rendered and mapped when missing."""
    kind, seed, video = TRACK_VIDEOS[name]
    folder = data / name
    if not (folder / "video" / "scan.json").is_file():
        render_video_case(folder, kind, seed, video)
    bundle_path = folder / "xfeat.safetensors"
    if not bundle_path.is_file():
        save_bundle(build_bundle(read_scan(folder / "scan"), MappingConfig()), bundle_path)
    return load_bundle(bundle_path), read_scan(folder / "video")


def cached_bundle(path: Path, scan: PosedSequence, config: MappingConfig = DEFAULT_MAPPING) -> Bundle:
    """The mapping of `scan` with `config`, built and saved at `path` when missing."""
    if path.is_file():
        return load_bundle(path)
    bundle = build_bundle(scan, config)
    save_bundle(bundle, path)
    return bundle


@dataclass(frozen=True)
class MapCase:
    """A scan, its query frames, and where its maps are cached."""

    scan: PosedSequence
    query: PosedSequence
    bundle_path: Path  # the default map; maps of other configs are cached beside it, by tag

    def bundle(self, config: MappingConfig = DEFAULT_MAPPING, tag: str = "") -> Bundle:
        path = self.bundle_path.with_stem(f"{self.bundle_path.stem}_{tag}") if tag else self.bundle_path
        return cached_bundle(path, self.scan, config)


def lmo_cases(root: Path, objects: list[int], cache: Path) -> dict[str, MapCase]:
    """Per LM-O object: its scan and queries, the default map cached as cache/obj_XX.safetensors."""
    cases = {}
    for obj in objects:
        scan, query = lmo_sequences(root, obj)
        cases[lmo_label(obj)] = MapCase(scan, query, cache / f"obj_{obj:02d}.safetensors")
    return cases


def synthetic_cases(cache: Path, count: int, queries: int) -> dict[str, MapCase]:
    """The held-out synthetic objects of `synthetic_objects`, maps cached beside them."""
    return {
        name: MapCase(read_scan(folder / "scan"), read_scan(folder / "query"), folder / "bundle.safetensors")
        for name, folder in synthetic_objects(cache, count, queries)
    }


def video_cases(data: Path, step: int) -> dict[str, MapCase]:
    """The track videos (every `step`-th frame) and their scans."""
    cases = {}
    for name in TRACK_VIDEOS:
        _, video = track_video_case(data, name)  # rendered and mapped when missing
        folder = data / name
        frames = video.subset(np.arange(0, len(video), step))
        cases[name] = MapCase(read_scan(folder / "scan"), frames, folder / "xfeat.safetensors")
    return cases


def upright_and_turned_sets(
    root: Path, bundles: Path, synthetic: int
) -> dict[str, tuple[dict[str, MapCase], tuple[float, ...]]]:
    """The sets of the runtime and matcher comparisons: {set: (cases, query rolls in deg)}. LM-O's 8 objects
    (bundles cached in BUNDLES) upright and turned by 90 deg, and `synthetic` held-out synthetic objects
    (mapped under BUNDLES/synthetic when missing) upright; none of those when 0."""
    sets = {"lmo": (lmo_cases(root, list(NAMES), bundles), (0.0, 90.0))}
    if synthetic:
        sets["synthetic"] = (synthetic_cases(bundles / "synthetic", synthetic, SYNTHETIC_QUERIES), (0.0,))
    return sets


def object_means(sets: dict, runs: dict[tuple[str, str, str, str], dict], variants, label: str) -> list[dict]:
    """One row per set, roll and variant: the mean over objects of runs[(set, object, roll, variant)]'s
    values, the variant under column `label`."""
    rows = []
    for data, (_, rolls) in sets.items():
        for roll in rolls:
            for variant in variants:
                found = [v for (d, _, r, m), v in runs.items() if (d, r, m) == (data, f"{roll:g}", variant)]
                rows.append(
                    {
                        "data": data,
                        "roll": f"{roll:g}",
                        label: variant,
                        "objects": len(found),
                        **{k: float(np.mean([f[k] for f in found])) for k in found[0]},
                    }
                )
    return rows


def interleaved_frames(query: PosedSequence, localizers: dict) -> dict[str, dict[str, list]]:
    """Each localizer on the query's frames with GT boxes, taking turns frame by frame so that a noisy machine
    slows all alike, after one warm-up frame each: per name, "records" (T_pred or None, T_gt) and
    "timings" (the frames' StageTimings.measured())."""
    for localize in localizers.values():
        localize(query.load_image(0), query.K[0], query_box(query, 0, "gt"))
    out = {name: {"records": [], "timings": []} for name in localizers}
    for i in range(len(query)):
        image = query.load_image(i)
        for name, localize in localizers.items():
            result = localize(image, query.K[i], query_box(query, i, "gt"))
            out[name]["records"].append((result.T_cam_obj, query.T_cam_obj[i]))
            out[name]["timings"].append(result.timings_ms.measured())
    return out


def success_rates(rows: dict) -> dict[str, float]:
    """1/3/5 cm-deg success rates of per-frame errors (rows["t_err_cm"], rows["R_err_deg"]; NaN: no pose)."""
    t, R = np.asarray(rows["t_err_cm"], float), np.asarray(rows["R_err_deg"], float)
    return {f"{k}cm{k}deg": float(np.mean(metrics.cmdeg_success(t, R, k))) for k in (1, 3, 5)}


def variant_rows(runs: dict[str, dict], variants: list[str], timings: dict[str, str]) -> list[dict]:
    """Per variant of runs[case][variant]: success rates as the mean over cases, and per `timings` entry
    (column label: per-frame key) p50 and p90 pooled over every frame."""
    rows = []
    for name in variants:
        rates = [success_rates(r[name]) for r in runs.values()]
        row = {"variant": name, **{k: float(np.mean([x[k] for x in rates])) for k in rates[0]}}
        for label, key in timings.items():
            ms = np.concatenate([r[name][key] for r in runs.values()])
            row[f"{label} p50"], row[f"{label} p90"] = float(np.median(ms)), float(np.percentile(ms, 90))
        rows.append(row)
    return rows


def git_revision() -> str:
    """Short commit of the checkout, '+dirty' with uncommitted changes to tracked files."""
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}  # a read: never touch the index

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=REPO, env=env, capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def results_header(title: str, machine: dict, note: str = "", argv: list[str] | None = None) -> str:
    """Markdown head of a results file: the command as it ran (argv), revision, date, machine."""
    command = shlex.join(["python", *(sys.argv if argv is None else argv)])
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"# {title}",
        f"Command: `{command}`",
        f"Revision: {git_revision()}, {date}",
        f"Machine: {machine}",
    ]
    return "\n\n".join(lines + ([note] if note else [])) + "\n\n"


def write_results(
    out: Path, stem: str, title: str, body: str, data: dict, machine: dict | None = None, note: str = ""
) -> None:
    """OUT/STEM.md (header + body) and OUT/STEM.json (data); machine: what data records, default this one."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(results_header(title, machine or machine_info(), note) + body + "\n")
    (out / f"{stem}.json").write_text(json.dumps(data, indent=1, default=float))


def publish_object(store: ObjectStore, object_id: str, scan: PosedSequence, bundle: Bundle) -> None:
    """A mapped object as the mapper leaves it in the store: its record and version 1 published."""
    record = catalog.ObjectRecord(
        object_id=object_id,
        name=object_id,
        feature="xfeat",
        box_min=scan.box.min.tolist(),
        box_max=scan.box.max.tolist(),
        pending_version=1,
    )
    catalog.write_record(store, record)
    catalog.publish(store, object_id, 1, bundle_to_bytes(bundle), {})


def proc_stat(pid: int) -> list[str]:
    """Fields of /proc/PID/stat after the command name (field 3 on: state, ppid, ...)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time of the processes so far (their threads included)."""
    return sum(int(f[11]) + int(f[12]) for f in map(proc_stat, pids)) / os.sysconf("SC_CLK_TCK")
