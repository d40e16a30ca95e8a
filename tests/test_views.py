"""Map-time view augmentation: exact turned positions, descriptors as the detector computes them, the
version-2 bundle round trip, the choice of view, and a turned query that localizes without a search."""

import cv2
import numpy as np
import pytest
from safetensors.numpy import load, save

from onepose.core.bundle import BundleError, bundle_from_bytes, bundle_to_bytes
from onepose.core.timings import StageTimings
from onepose.evaluation import metrics
from onepose.features.extractors import FeatureConfig, Features, load_extractor
from onepose.localization.localizer import LocalizeConfig, Localizer
from onepose.localization.views import BundleViews, mean_descriptors
from onepose.mapping.views import ViewAugmentation, describe_views, rotation_views, view_image
from tests.helpers.bundles import make_bundle
from tests.helpers.tracking_case import quarter_turned_frame, tracking_case


def test_rotation_views_cover_the_circle_except_the_scan_itself():
    views = rotation_views(45.0, scales=(1.0, 0.5))
    assert [v.roll_deg for v in views[:7]] == [45, 90, 135, 180, 225, 270, 315]
    assert ViewAugmentation(0.0, 1.0) not in views and ViewAugmentation(0.0, 0.5) in views
    assert len(views) == 15


@pytest.mark.parametrize("roll", [30.0, 90.0, 180.0, 270.0])
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_view_affine_moves_a_spot_where_the_view_image_shows_it(roll, scale):
    size = 128
    crop = np.zeros((size, size, 3), np.uint8)
    cv2.circle(crop, (90, 40), 5, (255, 255, 255), -1)  # (x, y) = (90, 40)
    image, A = view_image(crop, ViewAugmentation(roll, scale))
    gray = image[..., 0].astype(float)
    ys, xs = np.mgrid[:size, :size]
    centroid = np.array([(gray * xs).sum(), (gray * ys).sum()]) / gray.sum()
    expected = A[:, :2] @ [90.0, 40.0] + A[:, 2]
    assert np.linalg.norm(centroid - expected) < 0.5, (centroid, expected)
    if roll == 90.0:  # counter-clockwise as displayed: right of centre goes above it
        assert expected[1] < size / 2 and abs(expected[0] - 40.0) < 1e-6


def test_xfeat_describes_given_positions_as_detection_does():
    extractor = load_extractor(FeatureConfig(max_keypoints=256))
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur((rng.random((256, 320, 3)) * 255).astype(np.uint8), (5, 5), 2)
    features = extractor(image)
    np.testing.assert_allclose(extractor.describe(image, features.keypoints), features.descriptors, atol=1e-5)


def test_observations_turned_out_of_the_crop_get_no_descriptor():
    extractor = load_extractor(FeatureConfig(max_keypoints=256))
    crop = (np.random.default_rng(1).random((128, 128, 3)) * 255).astype(np.uint8)
    corner, centre = [1.0, 1.0], [64.0, 60.0]
    desc = describe_views(
        lambda i: crop,
        1,
        (np.zeros(2, np.int32), np.array([corner, centre], np.float32)),
        [ViewAugmentation(45.0), ViewAugmentation(0.0, 0.5)],
        extractor,
    )
    assert desc.shape == (2, 2, 64) and desc.dtype == np.float16
    assert not desc[0, 0].any() and desc[0, 1].any()  # a 45 deg turn takes the corner out of the crop
    assert desc[1, 0].any()  # a smaller view keeps every position
    np.testing.assert_allclose(np.linalg.norm(desc[:, 1].astype(float), axis=1), 1.0, atol=1e-2)


def test_view_descriptors_survive_the_round_trip_and_version_1_is_refused():
    bundle = make_bundle()
    data = bundle_to_bytes(bundle)
    loaded = bundle_from_bytes(data)
    np.testing.assert_array_equal(loaded.view_track_descriptors, bundle.view_track_descriptors)
    assert loaded.view_track_descriptors.dtype == np.float16
    assert [v["roll_deg"] for v in loaded.views] == [90.0, 180.0]
    arrays = load(data)
    del arrays["view_track_descriptors"]
    old = save(arrays, metadata={"format": "onepose-bundle", "version": "1", "meta": "{}", "sha256": ""})
    with pytest.raises(BundleError, match="unsupported bundle version '1'.*map the object again"):
        bundle_from_bytes(old, "can.safetensors")


def test_the_view_whose_descriptors_the_query_shares_is_chosen():
    bundle = make_bundle()
    views = BundleViews(bundle, vote_keypoints=64, vote_points=100, min_similarity=0.8)
    for v in (1, 2):
        track = bundle.view_track_descriptors[v - 1].astype(np.float32)
        means = mean_descriptors(track, bundle.track_offsets)
        query = Features(
            np.zeros((len(means), 2), np.float32), means, np.ones(len(means), np.float32), (8, 8)
        )
        assert views.select(query)[0] == v
        assert views.view(v) is views.view(v)  # one object per view: matchers cache per bundle
        np.testing.assert_allclose(views.view(v).point_descriptors, means, atol=1e-6)
    scan = Features(np.zeros((30, 2), np.float32), bundle.point_descriptors, np.ones(30, np.float32), (8, 8))
    assert views.select(scan)[0] == 0 and views.view(0) is bundle


def test_view_votes_count_the_confident_mutual_nearest_neighbours_of_each_view():
    bundle = make_bundle()
    views = BundleViews(bundle, vote_keypoints=20, vote_points=25, min_similarity=0.3)
    rng = np.random.default_rng(4)
    noisy = bundle.point_descriptors[:20] + rng.normal(0, 0.08, (20, bundle.point_descriptors.shape[1]))
    noisy = (noisy / np.linalg.norm(noisy, axis=1, keepdims=True)).astype(np.float32)
    query = Features(np.zeros((20, 2), np.float32), noisy, rng.random(20).astype(np.float32), (8, 8))
    votes = []
    for v in range(len(views) + 1):
        sim = noisy @ views.vote_descriptors[v].numpy().T
        best_point, best_query = sim.argmax(1), sim.argmax(0)
        mutual = best_query[best_point] == np.arange(len(noisy))
        votes.append(int((mutual & (sim.max(1) > 0.3)).sum()))
    assert max(votes) > 0
    assert views.select(query) == (int(np.argmax(votes)), max(votes))


def test_a_quarter_turned_view_matches_the_turned_map_view():
    """The map's 90 deg view is chosen for a frame turned by 90 deg, and its pose explains far more matches
    than the scan's own descriptors do."""
    case = tracking_case()
    assert len(case.bundle.views) == 7
    turned, K_turned, T_turned, box = quarter_turned_frame(case.video)
    errors = {}
    for use_views in (True, False):
        config = LocalizeConfig(use_views=use_views, turn_back_views=False)
        result = Localizer(case.bundle, config=config)(turned, K_turned, box)
        errors[use_views] = (
            metrics.pose_errors(result.T_cam_obj, T_turned) if result.success else (np.inf, np.inf),
            result.view,
            result.num_inliers,
        )
    (t_err, R_err), view, inliers = errors[True]
    assert t_err < 2.0 and R_err < 3.0 and case.bundle.views[view - 1]["roll_deg"] == 90.0, errors
    _, view_plain, inliers_plain = errors[False]
    assert view_plain == 0 and inliers > 1.5 * inliers_plain, errors


def test_a_frame_like_a_quarter_turned_view_is_also_described_turned_back():
    """The 90 deg view wins the vote, so the crop is described again turned back by a quarter turn and matched
    against the scan: the pose kept explains at least as many matches as the view's; an upright frame is
    described once."""
    case = tracking_case()
    turned, K_turned, T_turned, box = quarter_turned_frame(case.video)
    localizer = Localizer(case.bundle)
    turns_described = []
    describe = localizer.describe

    def spy(crop, turns, timings):
        turns_described.append(turns)
        return describe(crop, turns, timings)

    localizer.describe = spy
    result = localizer(turned, K_turned, box)
    view_only = Localizer(case.bundle, config=LocalizeConfig(turn_back_views=False))(turned, K_turned, box)
    assert turns_described == [0, 3]
    assert result.view == 0 and result.num_inliers >= view_only.num_inliers > 0
    t_err, R_err = metrics.pose_errors(result.T_cam_obj, T_turned)
    assert t_err < 2.0 and R_err < 3.0, (t_err, R_err)
    turns_described.clear()
    video = case.video
    localizer(video.load_image(0), video.K[0], video.boxes2d[0])
    assert turns_described == [0]


def test_a_turned_view_on_little_evidence_is_checked_against_the_scan_itself():
    bundle = make_bundle()
    bundle.point_descriptors /= np.linalg.norm(bundle.point_descriptors, axis=1, keepdims=True)
    localizer = Localizer(bundle, config=LocalizeConfig(weak_view_evidence=8))
    means = localizer.views.view(1).point_descriptors

    def query(n: int) -> Features:
        return Features(np.zeros((n, 2), np.float32), means[:n], np.ones(n, np.float32), (8, 8))

    timings = StageTimings(crop=0.0, features=0.0, matching=0.0, pnp=0.0)
    assert localizer.candidate_views(query(30), timings) == [1]  # 30 confident matches
    assert localizer.candidate_views(query(3), timings) == [1, 0]  # 3: weak, the scan is tried too
    no_views = Localizer(bundle, config=LocalizeConfig(use_views=False))
    assert no_views.candidate_views(query(30), timings) == [0]
