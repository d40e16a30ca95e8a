import numpy as np

from onepose.features.extractors import Features
from onepose.localization.matchers import AvgNNMatcher, TwoDTwoDMatcher
from tests.helpers.bundles import make_bundle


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


def test_avg_nn_matches_mean_descriptors():
    bundle = make_bundle()
    bundle.point_descriptors /= np.linalg.norm(bundle.point_descriptors, axis=1, keepdims=True)
    query = Features(
        np.zeros((3, 2), np.float32),
        bundle.point_descriptors[[4, 11, 20]].copy(),
        np.ones(3, np.float32),
        (512, 512),
    )
    corr = AvgNNMatcher()(query, bundle)
    assert corr.keypoint_ids.tolist() == [0, 1, 2] and corr.point_ids.tolist() == [4, 11, 20]
