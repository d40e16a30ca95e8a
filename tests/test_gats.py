"""GATs matcher: model shapes and masking, dual-softmax, GT assignment, training, shipped weights."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from onepose.core import geometry
from onepose.core.bundle import load_bundle, save_bundle
from onepose.features.extractors import Features
from onepose.features.matching import PairMatcherConfig
from onepose.localization.matchers import KMeansNNMatcher, load_matcher
from onepose.mapping.build import MappingConfig, build_bundle
from onepose.models.gats import (
    WEIGHTS_DIR,
    GATs,
    GATsConfig,
    dual_softmax,
    dual_softmax_matches,
    load_model,
    mutual_matches,
    sample_leaves,
    save_model,
)
from onepose.readers import read_scan
from onepose.synthetic.cameras import orbit_poses
from onepose.synthetic.render import render_demo
from onepose.training.data import (
    assign_ground_truth,
    at_object_sizes,
    jpeg_round_trip,
    occlude,
    visible_points,
)
from onepose.training.operating_point import choose_threshold, write_threshold
from onepose.training.train import Sample, focal_loss, to_tensors

SMALL = GATsConfig(model_dim=32, num_heads=2, num_stages=2, num_leaves=4)


def randomized(model: GATs) -> GATs:
    """A model with random weights everywhere (the identity initialisation would hide the leaves' effect)."""
    torch.manual_seed(1)
    for param in model.parameters():
        torch.nn.init.normal_(param, std=0.2)
    return model.eval()


def random_inputs(n: int = 50, m: int = 40, leaves: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(1, n, 64, generator=g), dim=-1)
    p = torch.nn.functional.normalize(torch.randn(1, m, 64, generator=g), dim=-1)
    lv = torch.nn.functional.normalize(torch.randn(1, m, leaves, 64, generator=g), dim=-1)
    mask = torch.rand(1, m, leaves, generator=g) > 0.4
    return q, p, lv, mask


def test_model_output_shape_and_range():
    model = randomized(GATs(SMALL))
    q, p, lv, mask = random_inputs()
    with torch.no_grad():
        c = model(q, p, lv, mask)
    assert c.shape == (1, 50, 40)
    assert torch.all(c >= 0) and torch.all(c <= 1)


@pytest.mark.parametrize("aggregation", [True, False])
def test_padded_leaves_do_not_change_the_output(aggregation):
    model = randomized(GATs(GATsConfig(**{**SMALL.__dict__, "aggregation": aggregation})))
    q, p, lv, mask = random_inputs()
    garbage = lv.clone()
    garbage[~mask] = 1e3 * torch.randn(int((~mask).sum()), 64)
    with torch.no_grad():
        assert torch.allclose(model(q, p, lv, mask), model(q, p, garbage, mask), atol=1e-6)


def test_precomputed_map_encoding_gives_the_same_output():
    model = randomized(GATs(SMALL))
    q, p, lv, mask = random_inputs()
    with torch.no_grad():
        assert torch.allclose(
            model(q, p, lv, mask), model(q, p, lv, mask, encoded_map=model.encode_map(p, lv, mask)), atol=1e-7
        )


def test_real_leaves_change_the_output():
    model = randomized(GATs(SMALL))
    q, p, lv, mask = random_inputs()
    mask[:] = True
    other = torch.nn.functional.normalize(torch.randn_like(lv), dim=-1)
    with torch.no_grad():
        assert not torch.allclose(model(q, p, lv, mask), model(q, p, other, mask))


def test_dual_softmax_is_the_product_of_row_and_column_softmaxes():
    sim = torch.randn(2, 30, 20) * 4
    c = dual_softmax(sim)
    assert torch.allclose(c, sim.softmax(-1) * sim.softmax(-2), atol=1e-6)
    # each row's and each column's confidences are at most a probability distribution
    assert torch.all(c.sum(-1) <= 1 + 1e-5) and torch.all(c.sum(-2) <= 1 + 1e-5)
    # a dominant entry wins its row and its column
    sim = torch.zeros(1, 5, 6)
    sim[0, 2, 4] = 10
    assert dual_softmax(sim)[0].argmax() == 2 * 6 + 4


@pytest.mark.parametrize("shape", [(40, 70), (70, 40), (1, 5), (5, 1)])
def test_matches_from_the_similarity_are_those_of_the_confidence_matrix(shape):
    torch.manual_seed(0)
    unit = torch.nn.functional.normalize
    similarity = unit(torch.randn(shape[0], 8), dim=1) @ unit(torch.randn(shape[1], 8), dim=1).T / 0.05
    for threshold in (0.0, 0.05, 0.3):
        expected, expected_scores = mutual_matches(dual_softmax(similarity[None])[0], threshold)
        matches, scores = dual_softmax_matches(similarity.clone(), threshold)
        assert len(expected) and matches.tolist() == expected.tolist()
        np.testing.assert_allclose(scores, expected_scores, rtol=1e-5)


def test_mutual_matches_need_agreement_and_threshold():
    c = torch.tensor([[0.9, 0.05, 0.0], [0.8, 0.1, 0.05], [0.0, 0.0, 0.3]])
    matches, scores = mutual_matches(c, 0.2)
    assert matches.tolist() == [[0, 0], [2, 2]]  # row 1's best column prefers row 0; row 2 passes 0.2
    assert mutual_matches(c, 0.5)[0].tolist() == [[0, 0]]


def test_sample_leaves_pads_and_masks():
    offsets = np.array([0, 2, 7, 7 + 12])
    desc = np.arange(19 * 3, dtype=np.float32).reshape(19, 3)
    leaves, mask = sample_leaves(offsets, desc, 4)
    assert leaves.shape == (3, 4, 3) and mask.tolist() == [[True, True, False, False], [True] * 4, [True] * 4]
    assert np.all(leaves[0, 2:] == 0)
    assert leaves[0, :2].tolist() == desc[:2].tolist()
    # deterministic members are spread over the whole track; random ones are distinct members of it
    assert {tuple(r) for r in leaves[2]} <= {tuple(r) for r in desc[7:19]} and leaves[2, 0, 0] != leaves[
        2, 3, 0
    ]
    rand, rmask = sample_leaves(offsets, desc, 4, np.random.default_rng(0))
    assert (rmask == mask).all()
    members = {tuple(r) for r in rand[1]}
    assert len(members) == 4 and members <= {tuple(r) for r in desc[2:7]}


def test_ground_truth_assignment_on_a_known_case():
    # a plane of points at z = 1 m in front of a camera; the second half hidden behind a nearer surface
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    T = np.eye(4)
    xy = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 5), np.linspace(-0.3, 0.3, 5)), -1).reshape(-1, 2)
    points = np.concatenate([xy, np.ones((25, 1))], 1)
    depth = np.ones((100, 100), np.float32)
    depth[:, 50:] = 0.5  # right half of the image sees a surface at 0.5 m: points there are occluded
    visible = visible_points(points, K, T, depth, tolerance=0.015)
    uv, _ = geometry.project(K, T, points)
    assert visible.tolist() == (uv[:, 0] < 49.5).tolist()
    # keypoints: exact hits of points 0 and 1 (visible), a 2.5 px offset of point 5, one far from all,
    # and one on an occluded point
    occluded = int(np.flatnonzero(~visible)[0])
    keypoints = np.array([uv[0], uv[1], uv[5] + [2.5, 0], [3.0, 97.0], uv[occluded]])
    assignment = assign_ground_truth(keypoints, uv, visible, radius=3.0)
    assert assignment.tolist() == [0, 1, 5, -1, -1]
    assert assign_ground_truth(keypoints, uv, visible, radius=2.0).tolist() == [0, 1, -1, -1, -1]


def test_real_sized_queries_show_the_object_at_the_asked_size():
    poses = orbit_poses(6, 0.5, (10, 40), rings=1, roll_deg=20, seed=3)  # looking at the object's centre
    sizes = np.array([30.0, 45.0, 80.0, 120.0, 300.0, 500.0])
    moved = at_object_sizes(poses, 600.0, 0.2, sizes)
    np.testing.assert_allclose(600.0 * 0.2 / np.linalg.norm(moved[:, :3, 3], axis=1), sizes)
    np.testing.assert_array_equal(moved[:, :3, :3], poses[:, :3, :3])  # same line of sight
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    centre = np.zeros((1, 3))
    for before, after in zip(poses, moved, strict=True):
        np.testing.assert_allclose(
            geometry.project(K, after, centre)[0], geometry.project(K, before, centre)[0]
        )


def test_occluders_hide_the_points_behind_them():
    rng = np.random.default_rng(5)
    image = np.full((100, 120, 3), 128, np.uint8)
    depth = np.ones((100, 120), np.float32)
    box = np.array([30.0, 20.0, 90.0, 80.0])
    occluded, hidden_depth = occlude(image, depth, box, 0.3, rng)
    changed = (occluded != image).any(-1)
    covered = hidden_depth == 0
    assert (changed <= covered).all() and changed.sum() > 0.9 * covered.sum()  # the texture, where depth is 0
    assert 0.2 < covered.sum() / (60 * 60) < 0.45  # about the asked 0.3 (the polygon may leave the box)
    ys, xs = np.nonzero(covered)
    assert xs.min() > 0 and xs.max() < 119  # around a centre inside the box, not the whole frame
    K = np.array([[100.0, 0, 60], [0, 100, 50], [0, 0, 1]])
    pixels = np.array([[xs[0], ys[0]], [5, 5]], float)
    points = np.concatenate([(pixels - [60, 50]) / 100, np.ones((2, 1))], 1)  # at depth 1 m
    assert visible_points(points, K, np.eye(4), hidden_depth, 0.015).tolist() == [False, True]


def test_jpeg_round_trip_degrades_like_a_client_upload():
    rng = np.random.default_rng(2)
    image = np.clip(rng.normal(128, 40, (64, 64, 3)), 0, 255).astype(np.uint8)
    low, high = jpeg_round_trip(image, 30), jpeg_round_trip(image, 95)
    assert low.shape == image.shape and low.dtype == np.uint8
    error = [np.abs(x.astype(int) - image).mean() for x in (low, high)]
    assert error[1] < error[0] and 0 < error[1]


def test_focal_loss_prefers_confident_correct_matches():
    assignment = torch.tensor([0, 1, -1])
    good = torch.tensor([[0.9, 0.01], [0.01, 0.9], [0.01, 0.01]])
    bad = torch.tensor([[0.01, 0.9], [0.9, 0.01], [0.5, 0.01]])
    assert focal_loss(good, assignment, 0.5, 2.0) < focal_loss(bad, assignment, 0.5, 2.0)


def test_a_tiny_training_run_lowers_the_loss():
    """Matched keypoints' descriptors are a fixed rotation of their point's plus noise: raw similarities fail,
    the model must learn the map."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    rotation = np.linalg.qr(rng.standard_normal((64, 64)))[0].astype(np.float32)
    model = GATs(SMALL)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def sample() -> Sample:
        m, n = 30, 40
        points = rng.standard_normal((m, 64)).astype(np.float32)
        points /= np.linalg.norm(points, axis=1, keepdims=True)
        assignment = np.full(n, -1)
        assignment[:20] = rng.permutation(m)[:20]
        query = rng.standard_normal((n, 64)).astype(np.float32)
        query[:20] = points[assignment[:20]] @ rotation + 0.3 * query[:20] / 8
        query /= np.linalg.norm(query, axis=1, keepdims=True)
        leaves = np.repeat(points[:, None], 4, 1)
        return Sample(query, points, leaves, np.ones((m, 4), bool), assignment)

    fixed = [sample() for _ in range(4)]

    def loss_of(s: Sample) -> torch.Tensor:
        return focal_loss(
            model(*to_tensors(s, torch.device("cpu")))[0], torch.from_numpy(s.assignment), 0.5, 2.0
        )

    with torch.no_grad():
        before = float(sum(loss_of(s) for s in fixed))
    for _ in range(60):
        loss = loss_of(sample())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        after = float(sum(loss_of(s) for s in fixed))
    assert after < 0.5 * before


def test_save_and_load_round_trip(tmp_path):
    model = randomized(GATs(SMALL))
    path = save_model(model, tmp_path / "m.safetensors", {"note": "test"})
    loaded = load_model(path)
    assert loaded.config == SMALL
    q, p, lv, mask = random_inputs()
    with torch.no_grad():
        assert torch.equal(model(q, p, lv, mask), loaded(q, p, lv, mask))
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.safetensors")


@pytest.mark.parametrize("variant", ["gats", "avg-attn"])
def test_shipped_weights_load_and_infer_deterministically(variant):
    path = WEIGHTS_DIR / f"{variant}_xfeat.safetensors"
    assert path.is_file(), f"{path} must ship with the repository"
    model = load_model(path)
    assert model.config.aggregation == (variant == "gats")
    q, p, lv, mask = random_inputs(200, 300, model.config.num_leaves)
    with torch.no_grad():
        assert torch.equal(model(q, p, lv, mask), model(q, p, lv, mask))


def tiny_bundle_features(bundle, image: int) -> Features:
    s = bundle.image_slice(image)
    d = bundle.descriptors[s].astype(np.float32)
    return Features(bundle.keypoints[s], d, np.ones(len(d), np.float32), (512, 512))


def test_learned_and_kmeans_matchers_on_a_mapping_image(demo_bundle_path):
    """A mapping image's own keypoints must mostly match the points their tracks built."""
    bundle = load_bundle(demo_bundle_path)
    features = tiny_bundle_features(bundle, 5)
    truth = bundle.keypoint_point3d[bundle.image_slice(5)]
    for matcher in (load_matcher("gats", "xfeat"), KMeansNNMatcher()):
        corr = matcher(features, bundle)
        assert len(corr) > 20
        assert (truth[corr.keypoint_ids] == corr.point_ids).mean() > 0.5
    with pytest.raises(ValueError, match="xfeat"):
        load_matcher("gats", "sift")


@pytest.fixture(scope="module")
def demo_bundle_path(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("gats_demo")
    scan_dir, _ = render_demo(root, seed=3, n_scan=16, n_query=1)
    bundle = build_bundle(read_scan(scan_dir), MappingConfig(pair_matcher=PairMatcherConfig("nn")))
    return save_bundle(bundle, root / "bundle.safetensors")


def test_operating_point_is_written_into_the_weights_and_keeps_the_training_record(tmp_path):
    model = randomized(GATs(SMALL))
    path = save_model(model, tmp_path / "m.safetensors", {"step": 7})
    write_threshold(path, 0.03, {"threshold": 0.03, "sweep": {}})
    loaded = load_model(path)
    assert loaded.config == replace(SMALL, match_threshold=0.03)
    with safe_open(str(path), "pt") as f:
        info = json.loads(f.metadata()["info"])
    assert info["step"] == 7 and info["operating_point"]["threshold"] == 0.03
    q, p, lv, mask = random_inputs()
    with torch.no_grad():
        assert torch.equal(model(q, p, lv, mask), loaded(q, p, lv, mask))
    assert not list(tmp_path.glob("*.tmp"))


def test_the_operating_point_sweep_prefers_a_threshold_that_keeps_matches(tmp_path):
    """A threshold above every confidence leaves no match and no pose: the sweep must not choose it."""
    scan_dir, query_dir = render_demo(tmp_path, seed=3, n_scan=16, n_query=2)
    bundle = build_bundle(read_scan(scan_dir), MappingConfig())
    weights = WEIGHTS_DIR / "gats_xfeat.safetensors"
    best, sweep = choose_threshold(weights, [(bundle, read_scan(query_dir))], (0.1, 1.01))
    assert sweep["1.01"] == {"1cm1deg": 0.0, "3cm3deg": 0.0, "5cm5deg": 0.0}
    assert sweep["0.1"]["5cm5deg"] > 0 and best == 0.1
