import importlib.util
import os
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import torch

from onepose.features import matching
from onepose.features.extractors import FeatureConfig, XFeatExtractor, load_extractor, set_xfeat_runtime
from onepose.features.matching import PairMatcher, PairMatcherConfig, mutual_nn, nearest_neighbours


def textured_image(seed: int = 0, size: int = 256) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (size // 8, size // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize("name,dim", [("xfeat", 64), ("sift", 128), ("aliked-n16", 128)])
def test_extractor_outputs(name, dim):
    extractor = load_extractor(FeatureConfig(name, max_keypoints=300))
    image = textured_image()
    f = extractor(image)
    assert 20 < len(f) <= 300
    assert f.descriptors.shape == (len(f), dim) and f.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-4)
    assert f.keypoints.min() >= -0.5 and f.keypoints[:, 0].max() <= 255.5 and f.keypoints[:, 1].max() <= 255.5
    assert f.image_size == (256, 256)


@pytest.mark.parametrize("name", ["xfeat", "sift"])
def test_keypoints_follow_a_shift(name):
    """Keypoints are in input-image pixels: shifting the image shifts matched keypoints by the same amount."""
    extractor = load_extractor(FeatureConfig(name, max_keypoints=500))
    image = textured_image(1, 320)
    shifted = np.zeros_like(image)
    shifted[:, 16:] = image[:, :-16]
    a, b = extractor(image), extractor(shifted)
    matches, _ = mutual_nn(a.descriptors, b.descriptors, 0.9)
    delta = b.keypoints[matches[:, 1]] - a.keypoints[matches[:, 0]]
    assert len(matches) > 30
    np.testing.assert_allclose(np.median(delta, axis=0), [16, 0], atol=0.75)


def test_lighterglue_matches_shifted_image():
    extractor = load_extractor(FeatureConfig("xfeat", max_keypoints=500))
    image = textured_image(2, 320)
    shifted = np.zeros_like(image)
    shifted[8:] = image[:-8]
    a, b = extractor(image), extractor(shifted)
    matches, scores = PairMatcher(PairMatcherConfig("lighterglue"), "xfeat")(a, b)
    delta = b.keypoints[matches[:, 1]] - a.keypoints[matches[:, 0]]
    assert len(matches) > 50 and np.mean(np.abs(delta - [0, 8]).max(1) < 2) > 0.9


def test_mutual_nn_threshold_and_ratio():
    d0 = np.eye(3, dtype=np.float32)
    d1 = np.array([[1, 0, 0], [0, 0.8, 0.6], [0, 0.6, 0.8]], np.float32)
    matches, scores = mutual_nn(d0, d1)
    assert {tuple(m) for m in matches} == {(0, 0), (1, 1), (2, 2)}
    np.testing.assert_allclose(sorted(scores), [0.8, 0.8, 1.0], atol=1e-6)
    matches, _ = mutual_nn(d0, d1, min_similarity=0.9)
    assert {tuple(m) for m in matches} == {(0, 0)}
    # rows 1 and 2 each have two candidates at distances 0.63 and 0.89: ratio 0.71
    assert len(mutual_nn(d0, d1, ratio=0.8)[0]) == 3
    assert {tuple(m) for m in mutual_nn(d0, d1, ratio=0.6)[0]} == {(0, 0)}


@pytest.mark.parametrize("block_elements", [1, 1400, 2**20])  # one row, 7 rows, all 300 rows per block
def test_mutual_nn_equals_brute_force_and_breaks_ties(monkeypatch, block_elements):
    monkeypatch.setattr(matching, "BLOCK_ELEMENTS", block_elements)
    monkeypatch.setattr(matching, "WHOLE_ELEMENTS", 0 if block_elements < 2**20 else 2**23)
    rng = np.random.default_rng(0)
    d0, d1 = rng.normal(size=(300, 16)).astype(np.float32), rng.normal(size=(200, 16)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    sim = d0 @ d1.T
    expected = {(i, int(j)) for i, j in enumerate(sim.argmax(1)) if sim[:, j].argmax() == i}
    matches, scores = mutual_nn(d0, d1)
    assert {tuple(m) for m in matches} == expected and len(expected) > 20
    np.testing.assert_allclose(scores, sim[matches[:, 0], matches[:, 1]], rtol=1e-5)
    # a duplicated query descriptor ties for its column: one match, the first row, as an argmax gives
    twice = np.concatenate([np.eye(3, dtype=np.float32), np.eye(3, dtype=np.float32)[:1]])
    assert {tuple(m) for m in mutual_nn(twice, np.eye(3, dtype=np.float32))[0]} == {(0, 0), (1, 1), (2, 2)}


@pytest.mark.parametrize("block_elements", [1, 1400, 2**20])
def test_nearest_neighbours_in_blocks_equal_the_whole_similarity_matrix(monkeypatch, block_elements):
    monkeypatch.setattr(matching, "BLOCK_ELEMENTS", block_elements)
    monkeypatch.setattr(matching, "WHOLE_ELEMENTS", 0 if block_elements < 2**20 else 2**23)
    rng = np.random.default_rng(1)
    d0, d1 = rng.normal(size=(300, 16)).astype(np.float32), rng.normal(size=(200, 16)).astype(np.float32)
    sim = d0 @ d1.T
    nn = nearest_neighbours(d0, d1, column_max=True, top2=True)
    np.testing.assert_array_equal(nn.index, sim.argmax(1))
    np.testing.assert_allclose(nn.score, sim.max(1), rtol=1e-5)
    np.testing.assert_allclose(nn.column_max, sim.max(0), rtol=1e-5)
    np.testing.assert_allclose(nn.top2, -np.sort(-sim, 1)[:, :2], rtol=1e-5)
    assert nearest_neighbours(d0, d1).column_max is None


def test_unknown_feature_rejected():
    with pytest.raises(ValueError, match="unknown feature type"):
        load_extractor(FeatureConfig("superpoint"))


@pytest.mark.parametrize("shape", [(512, 512), (470, 600)])  # a crop, and sides XFeat must resample
def test_xfeat_extractor_equals_detect_and_compute(shape):
    """The CPU post-processing (peaks by cv2.dilate, no resampling of 32-multiples) changes nothing."""
    extractor = load_extractor(FeatureConfig(max_keypoints=1024))
    image = cv2.resize(textured_image(3, 256), shape[::-1], interpolation=cv2.INTER_LINEAR)
    reference = extractor.model.detectAndCompute(image, top_k=1024)[0]
    features = extractor(image)
    np.testing.assert_allclose(features.keypoints, reference["keypoints"].numpy(), atol=1e-4)
    np.testing.assert_allclose(features.scores, reference["scores"].numpy(), atol=1e-6)
    np.testing.assert_allclose(features.descriptors, reference["descriptors"].numpy(), atol=1e-4)


@pytest.fixture
def onnx_runtime():
    pytest.importorskip("onnxruntime")
    set_xfeat_runtime("onnxruntime")
    yield
    set_xfeat_runtime("torch")


def test_xfeat_under_onnxruntime_agrees_with_torch(onnx_runtime):
    """ONNX Runtime's network output differs from torch's by ~3e-5: a few near-tied keypoints may swap
    places in the ranking, nothing more."""
    image = cv2.resize(textured_image(5, 256), (512, 512), interpolation=cv2.INTER_LINEAR)
    extractor = load_extractor(FeatureConfig(max_keypoints=1024))
    assert extractor.runtime == "onnxruntime"
    extractor.prepare(512, 512)  # else the first image of a size runs on torch while the export runs
    onnx_features = extractor(image)
    torch_features = XFeatExtractor(FeatureConfig(max_keypoints=1024))
    torch_features.onnx = None
    torch_features = torch_features(image)
    same = np.all(np.abs(onnx_features.keypoints - torch_features.keypoints) < 1e-3, axis=1)
    assert same.mean() > 0.95
    np.testing.assert_allclose(onnx_features.descriptors[same], torch_features.descriptors[same], atol=1e-3)


def test_auto_runs_xfeat_on_onnxruntime_where_the_onnx_extra_is_installed_else_on_torch(monkeypatch):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    assert set_xfeat_runtime("auto") == "onnxruntime"
    assert load_extractor(FeatureConfig()).runtime == "onnxruntime"
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *args: None if name == "onnx" else find_spec(name, *args)
    )
    assert set_xfeat_runtime("auto") == "torch"  # ONNX Runtime without the exporter: torch
    assert load_extractor(FeatureConfig()).runtime == "torch"


def test_extractors_share_one_onnx_session_per_size_made_ready_by_prepare(onnx_runtime):
    few, many = (
        load_extractor(FeatureConfig(max_keypoints=256)),
        load_extractor(FeatureConfig(max_keypoints=512)),
    )
    assert few.onnx is many.onnx
    few.prepare(96, 128)
    assert many.onnx.ready_session(96, 128) is not None


def test_an_image_of_a_new_size_runs_on_torch_while_its_export_runs_in_the_background(
    onnx_runtime, monkeypatch
):
    extractor = load_extractor(FeatureConfig(max_keypoints=256))
    torch_runs = []
    forward = extractor.model.net.forward
    monkeypatch.setattr(
        extractor.model.net, "forward", lambda x: torch_runs.append(x.shape[2:]) or forward(x)
    )
    export_priorities = []
    export = extractor.onnx.session

    def session(*args):
        export_priorities.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return export(*args)

    monkeypatch.setattr(extractor.onnx, "session", session)
    image = np.tile(textured_image(3, 64), (1, 2, 1))  # 64 x 128
    # the process's network is shared: a size another test exported is made new again
    monkeypatch.delitem(extractor.onnx.sessions, (64, 128), raising=False)
    monkeypatch.setattr(extractor.onnx, "exporting", extractor.onnx.exporting - {(64, 128)})
    first = extractor(image)
    assert torch_runs == [(64, 128)]  # the frame did not wait for the export
    deadline = time.monotonic() + 120
    while extractor.onnx.sessions.get((64, 128)) is None:
        assert time.monotonic() < deadline, "the export never finished"
        time.sleep(0.05)
    again = extractor(image)
    assert torch_runs == [(64, 128)]  # the next image of that size ran on ONNX Runtime
    if sys.platform.startswith("linux"):  # the export ran below the frame's thread
        assert export_priorities == [min(19, os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + 10)]
    np.testing.assert_allclose(again.scores[:10], first.scores[:10], atol=1e-3)


def test_a_process_that_exits_while_an_export_runs_in_the_background_exits_cleanly():
    """A CLI run or a service that stops right after its first image of a new size: the interpreter's exit
    must not kill the export thread inside torch (that aborted the process, exit status 134)."""
    pytest.importorskip("onnxruntime")
    script = (
        "import threading\n"
        "import numpy as np\n"
        "import torch\n"
        "from onepose.features.extractors import FeatureConfig, load_extractor, set_xfeat_runtime\n"
        "exporting = threading.Event()\n"
        "export = torch.onnx.export\n"
        "torch.onnx.export = lambda *a, **k: exporting.set() or export(*a, **k)\n"
        "set_xfeat_runtime('onnxruntime')\n"
        "extractor = load_extractor(FeatureConfig(max_keypoints=64))\n"
        "extractor(np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8))\n"
        "assert exporting.wait(60)\n"
        "print('done', flush=True)\n"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "done"


def test_a_size_the_exporter_cannot_take_runs_on_torch_and_says_why(onnx_runtime, monkeypatch, caplog):
    extractor = load_extractor(FeatureConfig(max_keypoints=256))

    def export(*args, **kwargs):
        raise RuntimeError("unsupported operator")

    monkeypatch.setattr(torch.onnx, "export", export)
    monkeypatch.delitem(extractor.onnx.sessions, (32, 96), raising=False)  # a size no other test exported
    extractor.prepare(32, 96)  # a service that prepares its crop size still starts
    assert "does not run on ONNX Runtime at 96x32, torch runs it: unsupported operator" in caplog.text
    features = extractor(np.tile(textured_image(4, 32), (1, 3, 1)))
    assert len(features) > 0
    assert (
        extractor.onnx.ready_session(32, 96) is None and (32, 96) not in extractor.onnx.exporting
    )  # no retry


def test_unknown_xfeat_runtime_is_refused():
    with pytest.raises(ValueError, match="unknown XFeat runtime 'tensorrt'"):
        set_xfeat_runtime("tensorrt")
