"""Map a small rendered scan and localize a separate rendered test sequence,
through the library and the CLI."""

import json

import numpy as np
import pytest

from onepose.cli import main
from onepose.core.bundle import load_bundle
from onepose.evaluation.evaluate import EvalConfig, evaluate
from onepose.readers import read_scan
from onepose.synthetic.render import render_demo


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    return render_demo(tmp_path_factory.mktemp("demo"), seed=3, n_scan=36, n_query=12)


def test_map_and_localize_rendered_object(demo_data, tmp_path):
    scan, query = read_scan(demo_data[0]), read_scan(demo_data[1])
    methods = ["avg-nn", "avg-nn>gats+avg-nn"]
    results = evaluate(scan, query, EvalConfig(methods=methods, num_overlays=2), tmp_path)
    stats = results.mapping["xfeat"]
    assert stats["points"] > 300 and stats["mean_reprojection_px"] < 2.0
    r = results.methods["avg-nn"]
    assert r.frames == 12
    assert r.metrics["5cm5deg"] >= 0.9, r
    assert r.metrics["add_0.1d"] >= 0.9, r
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["methods"]["avg-nn"]["metrics"] == r.metrics and saved["version"] == 1
    assert (tmp_path / "accuracy.png").stat().st_size > 1000
    assert len(list((tmp_path / "overlays" / "avg-nn").glob("*.jpg"))) == 2
    # a method name with a character some file systems refuse gets a folder they take
    assert len(list((tmp_path / "overlays" / "avg-nn_gats+avg-nn").glob("*.jpg"))) == 2
    assert results.methods["avg-nn>gats+avg-nn"].metrics["5cm5deg"] >= 0.9
    bundle = load_bundle(tmp_path / "bundles" / "xfeat.safetensors")
    assert np.all(bundle.box.contains(bundle.points3d.astype(np.float64)))
    assert bundle.track_lengths().min() >= 2


def test_cli_map_then_localize(demo_data, tmp_path, capsys):
    bundle_path = tmp_path / "object.safetensors"
    main(
        [
            "map",
            "--format",
            "scan",
            "--map-seq",
            str(demo_data[0]),
            "--map-frames",
            "::2",
            "--pair-matcher",
            "nn",
            "--out",
            str(bundle_path),
        ]
    )
    assert json.loads(capsys.readouterr().out)["points"] > 100
    query = read_scan(demo_data[1])
    K = query.K[0]
    box = ",".join(str(v) for v in query.boxes2d[0])
    main(
        [
            "localize",
            "--bundle",
            str(bundle_path),
            "--image",
            str(query.image_paths[0]),
            "--intrinsics",
            f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}",
            "--box",
            box,
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "ok"
    T = np.array(out["T_cam_obj"])
    assert np.linalg.norm(T[:3, 3] - query.T_cam_obj[0][:3, 3]) < 0.05


def test_cli_reports_bad_input(tmp_path, capsys):
    (tmp_path / "broken.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(SystemExit) as e:
        main(
            [
                "localize",
                "--bundle",
                str(tmp_path / "broken.safetensors"),
                "--image",
                "x.png",
                "--intrinsics",
                "1,1,0,0",
            ]
        )
    assert e.value.code == 2
    assert "broken.safetensors" in capsys.readouterr().err


def write_onepose_layout(seq, out_dir):
    """The OnePose dataset layout of a sequence: color/, intrin_ba/, poses_ba/ and box3d_corners.txt above."""
    import shutil

    for sub in ("color", "intrin_ba", "poses_ba"):
        (out_dir / sub).mkdir(parents=True)
    for i, path in enumerate(seq.image_paths):
        shutil.copy(path, out_dir / "color" / f"{i}.png")
        np.savetxt(out_dir / "intrin_ba" / f"{i}.txt", seq.K[i])
        np.savetxt(out_dir / "poses_ba" / f"{i}.txt", seq.T_cam_obj[i])
    np.savetxt(out_dir.parent / "box3d_corners.txt", seq.box.corners())
    return out_dir


def test_cli_eval_onepose_layout(demo_data, tmp_path, capsys):
    scan, query = read_scan(demo_data[0]), read_scan(demo_data[1])
    map_dir = write_onepose_layout(scan, tmp_path / "object" / "seq-1")
    query_dir = write_onepose_layout(query, tmp_path / "object" / "seq-2")
    out = tmp_path / "eval"
    main(
        [
            "eval",
            "--format",
            "onepose",
            "--map-seq",
            str(map_dir),
            "--query-seq",
            str(query_dir),
            "--map-frames",
            "::2",
            "--query-frames",
            "0:6",
            "--pair-matcher",
            "nn",
            "--method",
            "avg-nn",
            "--out",
            str(out),
        ]
    )
    results = json.loads((out / "results.json").read_text())
    r = results["methods"]["avg-nn"]
    assert r["frames"] == 6 and results["dataset"]["map_frames"] == 18
    assert r["metrics"]["5cm5deg"] >= 0.8 and r["metrics"]["add_0.1d"] is None  # no mesh in this layout
    assert set(r["timing_ms"]) >= {"total_p50", "features_p50", "matching_p50", "pnp_p50"}
    assert "| avg-nn |" in capsys.readouterr().out
