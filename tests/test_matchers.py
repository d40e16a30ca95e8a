import numpy as np
import pytest

from onepose.core import geometry
from onepose.evaluation import metrics
from onepose.features.extractors import Features
from onepose.localization.localizer import Localizer
from onepose.localization.matchers import (
    AvgNNMatcher,
    Correspondences,
    EscalatingMatcher,
    TwoDTwoDMatcher,
    UnionMatcher,
    load_matcher,
)
from tests.helpers.bundles import make_bundle
from tests.helpers.tracking_case import tracking_case


class FixedPairs:
    """Stands in for LighterGlue: the same matches against every reference, with scores per reference."""

    def __init__(self, matches, scores_per_ref):
        self.matches, self.scores, self.calls = np.array(matches), scores_per_ref, 0

    def __call__(self, query, ref):
        scores = np.array(self.scores[self.calls], np.float32)
        self.calls += 1
        return self.matches, scores


def test_2d2d_lifts_matches_and_keeps_the_most_confident_point():
    bundle = make_bundle()
    bundle.keypoint_point3d[:] = -1
    per_image = 40
    # reference images 0 and 2: keypoint 1 sees point 7 / point 9, keypoint 2 sees nothing
    bundle.keypoint_point3d[0 * per_image + 1] = 7
    bundle.keypoint_point3d[2 * per_image + 1] = 9
    matcher = TwoDTwoDMatcher("sift", "interval", num_references=2)  # references 0 and 2
    matcher.pair_matcher = FixedPairs([[5, 1], [6, 2]], [[0.4, 0.9], [0.8, 0.9]])
    query = Features(
        np.zeros((10, 2), np.float32), np.zeros((10, 64), np.float32), np.ones(10, np.float32), (512, 512)
    )
    corr = matcher(query, bundle)
    assert list(matcher.select_references(query, bundle)) == [0, 2]
    assert corr.keypoint_ids.tolist() == [5] and corr.point_ids.tolist() == [
        9
    ]  # 0.8 in ref 2 beats 0.4 in ref 0
    np.testing.assert_allclose(corr.scores, [0.8])


def query_of(descriptors: np.ndarray) -> Features:
    n = len(descriptors)
    keypoints, scores = np.zeros((n, 2), np.float32), np.ones(n, np.float32)
    return Features(keypoints, descriptors.astype(np.float32), scores, (512, 512))


def unit_bundle_and_query(point_ids: list[int]):
    """A bundle with unit mean descriptors, and a query whose keypoints are those of `point_ids`."""
    bundle = make_bundle()
    bundle.point_descriptors /= np.linalg.norm(bundle.point_descriptors, axis=1, keepdims=True)
    return bundle, query_of(bundle.point_descriptors[point_ids].copy())


def test_avg_nn_matches_mean_descriptors():
    bundle, query = unit_bundle_and_query([4, 11, 20])
    corr = AvgNNMatcher()(query, bundle)
    assert corr.keypoint_ids.tolist() == [0, 1, 2] and corr.point_ids.tolist() == [4, 11, 20]


class Fixed:
    """A matcher that always returns the same correspondences."""

    def __init__(self, keypoints, points, scores):
        self.corr = Correspondences(np.array(keypoints), np.array(points), np.array(scores, np.float32))

    def __call__(self, query, bundle):
        return self.corr


def test_a_union_keeps_every_matchers_pairs_once_ranked_within_their_own_matcher():
    bundle = make_bundle()
    # scores on unlike scales: one matcher's confidences near 0.01, the other's cosines near 0.9
    learned = Fixed([0, 1, 2], [10, 11, 12], [0.02, 0.05, 0.01])
    nearest = Fixed([1, 3, 2], [11, 13, 20], [0.95, 0.90, 0.80])
    corr = UnionMatcher([learned, nearest])(None, bundle)
    pairs = list(zip(corr.keypoint_ids.tolist(), corr.point_ids.tolist(), strict=True))
    # (1, 11) from both is kept once; keypoint 2 goes to 12 by one and to 20 by the other: both stay
    assert pairs == [(0, 10), (1, 11), (2, 12), (3, 13), (2, 20)]
    score = dict(zip(pairs, corr.scores.tolist(), strict=True))
    # each matcher's best first: its rank, not its raw score, orders the pooled matches for PROSAC
    assert score[(1, 11)] == 1.0  # best of both
    assert score[(0, 10)] == score[(3, 13)] == pytest.approx(2 / 3)
    assert score[(2, 12)] == score[(2, 20)] == pytest.approx(1 / 3)
    assert len(UnionMatcher([Fixed([], [], []), Fixed([], [], [])])(None, bundle)) == 0


def test_the_pooled_matcher_finds_what_each_of_its_matchers_finds():
    bundle, query = unit_bundle_and_query([4, 11, 20])
    pooled = load_matcher("gats+avg-nn", "xfeat")
    corr = pooled(query, bundle)
    found = set(zip(corr.keypoint_ids.tolist(), corr.point_ids.tolist(), strict=True))
    for matcher in pooled.matchers:
        alone = matcher(query, bundle)
        assert set(zip(alone.keypoint_ids.tolist(), alone.point_ids.tolist(), strict=True)) <= found
    assert {(0, 4), (1, 11), (2, 20)} <= found


def test_one_way_avg_nn_keeps_the_keypoints_that_mutual_nn_drops_and_its_most_similar():
    bundle, exact = unit_bundle_and_query([4, 11, 20])
    blurred = exact.descriptors[0] + 0.3 * bundle.point_descriptors[5]  # nearest to point 4, after keypoint 0
    query = query_of(np.vstack([exact.descriptors, blurred / np.linalg.norm(blurred)]))
    mutual = AvgNNMatcher()(query, bundle)
    assert mutual.keypoint_ids.tolist() == [0, 1, 2]  # keypoint 3 loses point 4 to keypoint 0
    one_way = AvgNNMatcher(mutual=False)(query, bundle)
    assert one_way.keypoint_ids.tolist() == [0, 1, 2, 3] and one_way.point_ids.tolist() == [4, 11, 20, 4]
    capped = AvgNNMatcher(mutual=False, max_matches=3)(query, bundle)
    assert capped.keypoint_ids.tolist() == [0, 1, 2]  # the blurred one is the least similar
    assert len(AvgNNMatcher(mutual=False, min_similarity=0.999)(query, bundle)) == 3


class Counted:
    """A matcher that counts its calls."""

    def __init__(self, matcher):
        self.matcher, self.calls = matcher, 0

    def __call__(self, query, bundle):
        self.calls += 1
        return self.matcher(query, bundle)


def test_an_escalating_matcher_solves_again_with_its_extra_matches_only_where_the_first_pose_is_weak():
    case = tracking_case()
    image, K, T_gt = case.video.load_image(0), case.video.K[0], case.video.T_cam_obj[0]
    box = geometry.box_from_projection(K, T_gt, case.video.box.corners())
    localizer = Localizer(case.bundle)
    plain = localizer(image, K, box)
    assert plain.success and plain.num_inliers >= 30

    nothing, extra = Counted(lambda query, bundle: Correspondences.empty()), Counted(AvgNNMatcher())
    localizer.matcher = EscalatingMatcher(nothing, extra)
    rescued = localizer(image, K, box)  # the first finds no pose: the pooled matches' pose is kept
    assert nothing.calls >= 1 and extra.calls == nothing.calls
    assert rescued.success and rescued.num_inliers >= 30
    assert metrics.cmdeg_success(*metrics.pose_errors(rescued.T_cam_obj, T_gt), 5)

    first, extra = Counted(AvgNNMatcher()), Counted(AvgNNMatcher())
    localizer.matcher = EscalatingMatcher(first, extra)
    assert localizer(image, K, box).num_inliers == plain.num_inliers
    assert first.calls >= 1 and extra.calls == 0  # a strong first pose needs no extra matches
    assert isinstance(load_matcher("avg-nn>gats+avg-nn", "xfeat"), EscalatingMatcher)


def test_an_escalation_pools_as_the_union_does_without_matching_the_first_again():
    bundle = make_bundle()
    learned = Fixed([0, 1, 2], [10, 11, 12], [0.02, 0.05, 0.01])
    nearest = Counted(Fixed([1, 3, 2], [11, 13, 20], [0.95, 0.90, 0.80]))
    union = UnionMatcher([learned, nearest])(None, bundle)
    escalating = EscalatingMatcher(nearest, learned)
    first = escalating(None, bundle)
    calls = nearest.calls
    escalated = escalating.escalated(None, bundle, first)
    assert nearest.calls == calls
    for field in ("keypoint_ids", "point_ids", "scores"):
        np.testing.assert_array_equal(getattr(escalated, field), getattr(union, field))
