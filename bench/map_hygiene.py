"""Map hygiene: how many of a bundle's 3D points lie off the object's surface (the mesh is known).

    python bench/map_hygiene.py --out bench/results/map_hygiene

For every map it finds: the LM-O bundles of bench/view_change.py (outputs/bench-view-change), the held-out
synthetic objects' bundles of bench/robustness.py (bench/results/ablation/synthetic), and the still-camera /
turntable / orbit scans of bench/track.py (outputs/bench-track, mapped again when their bundle is missing or
of an older format). Distances are to the mesh surface (dense even samples), in mm; the share
of points beyond 10 mm and beyond 5 % of the object's diameter is what a cleaner map would remove.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh
from common import LMO_MAP_FRAMES, LMO_SCENE, REPO, default_root, machine_info, write_results
from scipy.spatial import cKDTree

from onepose.core.bundle import Bundle, BundleError, load_bundle, save_bundle
from onepose.core.sequence import PosedSequence
from onepose.evaluation.viz import markdown_table
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.readers import read_bop_scene, read_scan


def surface_distances_mm(bundle: Bundle, mesh: trimesh.Trimesh, samples: int = 200_000) -> np.ndarray:
    """Distance to the nearest of `samples` points drawn evenly over the surface (trimesh's exact closest
    point needs rtree): within about the sample spacing, under 1 mm for these objects."""
    surface, _ = trimesh.sample.sample_surface_even(mesh, samples, seed=0)
    distance, _ = cKDTree(surface).query(bundle.points3d.astype(np.float64))
    return distance * 1000


def row(kind: str, name: str, bundle: Bundle, seq: PosedSequence) -> dict:
    loaded = trimesh.load(seq.mesh_path, force="mesh", process=False)
    mesh = trimesh.Trimesh(np.asarray(loaded.vertices) * seq.mesh_scale, loaded.faces, process=False)
    d = surface_distances_mm(bundle, mesh)
    diameter_mm = (seq.diameter or float(np.linalg.norm(mesh.extents))) * 1000
    return {
        "map": kind,
        "object": name,
        "points": len(d),
        "median mm": float(np.median(d)) if len(d) else None,
        "share > 10 mm": float(np.mean(d > 10)) if len(d) else None,
        "share > 5% diameter": float(np.mean(d > 0.05 * diameter_mm)) if len(d) else None,
        "diameter mm": diameter_mm,
    }


def bundle_or_map(path: Path, scan: PosedSequence) -> Bundle:
    try:
        return load_bundle(path)
    except BundleError:  # missing, or an older format
        bundle = build_bundle(scan, MappingConfig())
        save_bundle(bundle, path)
        return bundle


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--lmo-bundles", type=Path, default=REPO / "outputs" / "bench-view-change")
    parser.add_argument("--ablation", type=Path, default=Path("bench/results/ablation"))
    parser.add_argument("--track", type=Path, default=REPO / "outputs" / "bench-track")
    parser.add_argument("--out", type=Path, default=Path("bench/results/map_hygiene"))
    args = parser.parse_args()
    rows = []
    for path in sorted(args.lmo_bundles.glob("obj_*.safetensors")):
        obj = int(path.stem.split("_")[1])
        rows.append(
            row(
                "LM-O", str(obj), load_bundle(path), read_bop_scene(args.root, LMO_SCENE, obj, LMO_MAP_FRAMES)
            )
        )
    for folder in sorted((args.ablation / "data").glob("test_*")):
        path = args.ablation / "synthetic" / folder.name / "bundles" / "xfeat.safetensors"
        if path.is_file():
            rows.append(row("synthetic orbit", folder.name, load_bundle(path), read_scan(folder / "scan")))
    for folder in sorted(p for p in args.track.glob("*") if (p / "scan" / "scan.json").is_file()):
        scan = read_scan(folder / "scan")
        kind = "still camera" if folder.name.startswith(("held", "turntable")) else "synthetic orbit (video)"
        rows.append(row(kind, folder.name, bundle_or_map(folder / "xfeat.safetensors", scan), scan))
    summary = []
    for kind in dict.fromkeys(r["map"] for r in rows):
        group = [r for r in rows if r["map"] == kind]
        summary.append(
            {
                "map": kind,
                "objects": len(group),
                **{
                    k: float(np.mean([r[k] for r in group]))
                    for k in ("points", "median mm", "share > 10 mm", "share > 5% diameter")
                },
            }
        )
    table = markdown_table(summary, list(summary[0])) + "\n\n" + markdown_table(rows, list(rows[0]))
    write_results(
        args.out,
        "results",
        "Map points off the object's surface (distance to the mesh)",
        table,
        {"summary": summary, "rows": rows},
        machine_info(),
    )
    print(table)


if __name__ == "__main__":
    main()
