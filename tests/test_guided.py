"""Guided re-matching: the keypoint nearest in descriptor among those near each projected point, one-to-one,
and a re-solve that recovers the pose from a rough one."""

import numpy as np

from onepose.evaluation import metrics
from onepose.localization.guided import GuidedConfig, guided_matches, guided_resolve

K = np.array([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]])


def scene(seed: int = 0):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.05, 0.05, (200, 3))
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.4]
    uv = points @ K.T[:3, :3] + np.array([0, 0, 0.4]) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    desc = rng.normal(size=(200, 64))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    # keypoints: every point seen (0.3 px noise, its descriptor slightly perturbed) plus 100 distractors
    # lying next to points (2 px away) with unrelated descriptors
    noisy = desc + 0.1 * rng.normal(size=desc.shape)
    distractor_desc = rng.normal(size=(100, 64))
    keypoints = np.concatenate([uv + rng.normal(0, 0.3, uv.shape), uv[:100] + [2.0, 0.0]])
    descriptors = np.concatenate([noisy, distractor_desc])
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    order = rng.permutation(len(keypoints))
    return points, desc, T, keypoints[order].astype(np.float32), descriptors[order].astype(np.float32), order


def test_guided_matches_pick_the_described_keypoint_one_to_one():
    points, desc, T, keypoints, descriptors, order = scene()
    corr = guided_matches(keypoints, descriptors, points, desc, K, T, (512, 512), GuidedConfig())
    truth = order[corr.keypoint_ids]  # the index before shuffling: < 200 is the point's own keypoint
    assert len(corr) >= 190 and np.all(truth == corr.point_ids)
    assert len(np.unique(corr.keypoint_ids)) == len(corr) == len(np.unique(corr.point_ids))


def test_points_behind_the_camera_or_outside_the_image_match_nothing():
    points, desc, T, keypoints, descriptors, _ = scene()
    behind = T.copy()
    behind[2, 3] = -0.4
    assert (
        len(guided_matches(keypoints, descriptors, points, desc, K, behind, (512, 512), GuidedConfig())) == 0
    )
    assert len(guided_matches(keypoints, descriptors, points, desc, K, T, (8, 8), GuidedConfig())) == 0


def test_resolve_from_a_rough_pose_recovers_the_true_one():
    points, desc, T, keypoints, descriptors, _ = scene()
    rough = T.copy()
    rough[:3, 3] += [0.002, -0.001, 0.004]  # 2-3 px off in the image
    found = guided_resolve(keypoints, descriptors, points, desc, K, rough, (512, 512), GuidedConfig(), 20)
    assert found is not None
    t_err, R_err = metrics.pose_errors(found[1].T_cam_obj, T)
    t_rough, _ = metrics.pose_errors(rough, T)
    assert t_err < 0.1 * t_rough and R_err < 0.2, (t_err, R_err, t_rough)
    assert (
        guided_resolve(keypoints, descriptors, points, desc, K, rough, (512, 512), GuidedConfig(), 500)
        is None
    )
