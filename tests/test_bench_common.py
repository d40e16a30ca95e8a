"""bench/common.py (results header, protocol) and every bench script's command line."""

import datetime
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if p.name != "common.py")


@pytest.fixture(scope="module")
def common():
    # loaded from its file: bench/ is a folder of scripts, not a package
    spec = importlib.util.spec_from_file_location("bench_common", BENCH / "common.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses resolve their annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_header_carries_the_command_revision_and_date(common):
    argv = ["bench/lmo.py", "--out", "some dir", "--objects", "5"]
    header = common.results_header("Title", {"cpu": "x"}, note="A note.", argv=argv)
    assert header.startswith("# Title\n\n")
    assert "Command: `python bench/lmo.py --out 'some dir' --objects 5`" in header
    revision = re.search(r"^Revision: (\S+), (\d{4}-\d{2}-\d{2}) ", header, re.MULTILINE)
    assert revision, header
    assert re.fullmatch(r"[0-9a-f]{7,}(\+dirty)?", revision[1]), revision[1]
    assert revision[2] == datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
    assert "Machine: {'cpu': 'x'}" in header and header.endswith("A note.\n\n")


def test_write_results_writes_the_header_and_the_data(common, tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench/x.py", "--flag"])
    common.write_results(tmp_path / "out", "summary", "T", "| a |", {"rows": [1.5]}, {"cpu": "x"})
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "Command: `python bench/x.py --flag`" in md and md.endswith("| a |\n")
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == {"rows": [1.5]}


def test_lmo_protocol(common):
    assert common.LMO_PROTOCOL == "map 0:200:4, query 2:200:4"
    assert common.lmo_dataset(5) == {"format": "bop", "scene": 2, "object": 5}
    assert len(common.NAMES) == 8


def test_scripts_share_through_common_only():
    for script in SCRIPTS:
        text = script.read_text()
        assert "sys.path" not in text, script.name
        others = {p.stem for p in SCRIPTS} - {script.stem}
        imported = set(re.findall(r"^(?:from|import) (\w+)", text, re.MULTILINE))
        assert not imported & others, f"{script.name} imports {imported & others}"


def test_every_script_parses_help():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # side by side: each one spends its seconds importing torch
    runs = {
        script.name: subprocess.Popen(
            [sys.executable, str(script), "--help"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for script in SCRIPTS
    }
    for name, run in runs.items():
        stdout, stderr = run.communicate(timeout=120)
        assert run.returncode == 0, f"{name}: {stderr}"
        assert "usage:" in stdout, name


def test_object_means_average_each_set_roll_and_variant_over_its_objects(common):
    sets = {"lmo": ({}, (0.0, 90.0)), "synthetic": ({}, (0.0,))}
    runs = {
        ("lmo", "5 can", "0", "a"): {"5cm5deg": 0.2, "ms": 10.0},
        ("lmo", "8 driller", "0", "a"): {"5cm5deg": 0.4, "ms": 30.0},
        ("lmo", "5 can", "0", "b"): {"5cm5deg": 1.0, "ms": 1.0},
        ("lmo", "5 can", "90", "a"): {"5cm5deg": 0.1, "ms": 5.0},
        ("lmo", "5 can", "90", "b"): {"5cm5deg": 0.3, "ms": 7.0},
        ("synthetic", "test_000", "0", "a"): {"5cm5deg": 0.9, "ms": 2.0},
        ("synthetic", "test_000", "0", "b"): {"5cm5deg": 0.8, "ms": 3.0},
    }
    rows = common.object_means(sets, runs, ("a", "b"), "matcher")
    assert [(r["data"], r["roll"], r["matcher"], r["objects"]) for r in rows] == [
        ("lmo", "0", "a", 2),
        ("lmo", "0", "b", 1),
        ("lmo", "90", "a", 1),
        ("lmo", "90", "b", 1),
        ("synthetic", "0", "a", 1),
        ("synthetic", "0", "b", 1),
    ]
    assert rows[0]["5cm5deg"] == pytest.approx(0.3) and rows[0]["ms"] == pytest.approx(20.0)
