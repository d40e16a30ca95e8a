"""Flow checks of anchored poses (onepose.tracking.flow_check) on a textured plane seen from known poses.

The object is a 20 x 20 cm textured card at z = 0 of its frame, rendered by its exact homography over a
background of another texture; the flow and the pose refinement are real. The anchored-tracker test at the
end checks that flow replaces most estimator runs and never confirms a moved object.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from onepose.core import geometry
from onepose.core.sequence import Box3D
from onepose.core.timings import StageTimings
from onepose.localization.matchers.base import Correspondences
from onepose.synthetic.cameras import look_at
from onepose.tracking.anchor import AnchorConfig, AnchoredTracker, DeviceFrame, PoseSource
from onepose.tracking.flow_check import FlowCheckConfig, FlowReference, flow_check
from onepose.tracking.tracker import TrackResult, TrackState, pose_change

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
SIZE = (640, 480)
CARD_M, TEXTURE_PX = 0.2, 400
BOX = Box3D(np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, 0.02]))
DIAMETER = float(np.linalg.norm(BOX.max - BOX.min))


def texture(seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).integers(0, 256, (TEXTURE_PX // 4, TEXTURE_PX // 4), np.uint8)
    return cv2.GaussianBlur(
        cv2.resize(noise, (TEXTURE_PX, TEXTURE_PX), interpolation=cv2.INTER_CUBIC), (5, 5), 0
    )


CARD, BACKGROUND = texture(1), cv2.resize(texture(2), SIZE)


def render(T_cam_obj: np.ndarray | None) -> np.ndarray:
    """The card at T_cam_obj over the background (None: the background alone)."""
    if T_cam_obj is None:
        return BACKGROUND.copy()
    s = CARD_M / TEXTURE_PX
    texture_to_card = np.array([[s, 0, -CARD_M / 2], [0, s, -CARD_M / 2], [0, 0, 1]])
    H = K @ T_cam_obj[:3, [0, 1, 3]] @ texture_to_card
    card = cv2.warpPerspective(CARD, H, SIZE, flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.full_like(CARD, 255), H, SIZE, flags=cv2.INTER_NEAREST)
    return np.where(mask > 0, card, BACKGROUND)


def camera(angle_deg: float, height: float = 0.45) -> np.ndarray:
    """Object-to-camera pose of a camera above the card, 10 cm off its axis, looking at its centre."""
    a = np.radians(angle_deg)
    return look_at(np.array([0.1 * np.cos(a), 0.1 * np.sin(a), height]), np.zeros(3), up=(0.0, 1.0, 0.0))


POINTS = np.column_stack(
    [np.random.default_rng(3).uniform(-0.08, 0.08, (150, 2)), np.zeros(150)]
)  # card points the "estimator" found


def reference(T_cam_obj: np.ndarray) -> FlowReference:
    uv, _ = geometry.project(K, T_cam_obj, POINTS)
    return FlowReference(render(T_cam_obj), uv.astype(np.float32), POINTS)


def perturbed(T: np.ndarray, deg: float, metres: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = cv2.Rodrigues(np.radians([deg, 0, 0]))[0] @ T[:3, :3]
    out[:3, 3] += [metres, 0, 0]
    return out


def test_flow_confirms_and_refines_a_nearby_anchored_pose():
    T_ref, T_now = camera(0), camera(8, height=0.43)  # the device moved since the reference
    anchored = perturbed(T_now, 0.7, 0.004)  # the anchor has drifted a little
    check = flow_check(reference(T_ref), render(T_now), K, anchored, DIAMETER)
    assert check.T_cam_obj is not None and check.fitting >= 0.9 * len(POINTS), check
    rot, trans = pose_change(check.T_cam_obj, T_now)
    assert rot < 0.15 and trans < 0.001, (rot, trans)


def test_flow_never_confirms_where_the_object_is_gone():
    T = camera(0)
    check = flow_check(reference(T), render(None), K, T, DIAMETER)
    assert check.T_cam_obj is None and check.followed < FlowCheckConfig().min_points, check


@pytest.mark.parametrize("shift_m", [0.05, 0.12])
def test_flow_never_confirms_a_moved_object(shift_m):
    """The card slid along its plane: the flow either loses it or finds it far from the anchored pose."""
    T = camera(0)
    moved = T.copy()
    moved[:3, 3] += T[:3, :3] @ np.array([shift_m, 0, 0])
    check = flow_check(reference(T), render(moved), K, T, DIAMETER)
    assert check.T_cam_obj is None, check


# --- the anchored tracker with flow checks ----------------------------------------------------------


@dataclass
class Estimate:
    T_cam_obj: np.ndarray | None
    num_inliers: int
    timings_ms: StageTimings
    crop_box: np.ndarray
    correspondences: Correspondences | None
    keypoints_image: np.ndarray | None
    inliers: np.ndarray | None

    @property
    def success(self) -> bool:
        return self.T_cam_obj is not None


class CardLocalizer:
    """Finds the card at its true pose (`truth`, set by the test per frame) with POINTS as its inliers."""

    def __init__(self):
        self.calls = 0
        self.truth: np.ndarray | None = None

    def __call__(self, image, K, box, gravity=None) -> Estimate:
        self.calls += 1
        uv, _ = geometry.project(K, self.truth, POINTS)
        ids = np.arange(len(POINTS))
        matches = Correspondences(ids, ids, np.ones(len(ids), np.float32))
        return Estimate(
            self.truth.copy(), len(ids), StageTimings(total=80.0), box, matches, uv, np.ones(len(ids), bool)
        )


class CardTracker:
    """The tracker interface AnchoredTracker uses: tracked frames see the true pose."""

    def __init__(self, localizer: CardLocalizer):
        self.bundle = type("B", (), {"box": BOX, "points3d": POINTS})()
        self.corners, self.diameter = BOX.corners(), DIAMETER
        self.localizer = localizer
        self.tracking = False
        self.keyframe_overdue = False

    def strong(self, estimate) -> bool:
        return estimate.success and estimate.num_inliers >= 15

    def arbitrate(self, T_tracked, estimate, K) -> str:
        rot, trans = pose_change(estimate.T_cam_obj, T_tracked)
        return "agree" if rot <= 10 and trans <= 0.3 * self.diameter else "estimate"

    def reset(self) -> None:
        pass

    def start(self, image, K, estimate) -> TrackResult:
        return TrackResult(estimate.T_cam_obj, TrackState.ESTIMATED, np.zeros(4), 60, StageTimings())

    def __call__(self, image, K, box2d=None, gravity=None, estimate=True) -> TrackResult:
        return TrackResult(self.localizer.truth.copy(), TrackState.TRACKED, np.zeros(4), 60, StageTimings())


def test_flow_checks_replace_most_estimates_and_hand_a_moved_object_to_the_estimator():
    localizer = CardLocalizer()
    config = AnchorConfig(flow_checks_per_estimate=3)
    anchored = AnchoredTracker(CardTracker(localizer), config)
    T_world_obj = np.eye(4)
    outcomes, results = [], []
    fps, seconds = 30.0, 4.0
    for i in range(int(fps * seconds)):
        T_world_cam = np.linalg.inv(camera(0.2 * i))  # the device circles slowly; the world: the card's start
        if i == 100:  # the card slides 8 cm on the table
            T_world_obj = T_world_obj.copy()
            T_world_obj[:3, 3] += [0.08, 0, 0]
        truth = np.linalg.inv(T_world_cam) @ T_world_obj
        localizer.truth = truth
        result = anchored(DeviceFrame(i / fps, K, SIZE, T_world_cam, lambda t=truth: render(t)))
        outcomes.append((i, result.verification, localizer.calls))
        results.append((i, result, truth))
    before = [(i, o, n) for i, o, n in outcomes if i < 100 and o is not None]
    # anchored at frame 2; checks every 0.5 s: the first is the estimator's, the next three are flow, then
    # the estimator again
    assert [o for _, o, _ in before] == ["refined"] * len(before) and len(before) >= 5, before
    assert [n for _, _, n in before[:5]] == [1, 1, 1, 1, 2], before
    for i, result, truth in results[:100]:
        if result.source == PoseSource.ANCHORED:
            rot, trans = pose_change(result.T_cam_obj, truth)
            assert rot < 0.2 and trans < 0.002, (i, rot, trans)
    # the first check after the move: flow does not confirm the old place, the estimator finds the move
    after = next((i, o, n) for i, o, n in outcomes if i >= 100 and o is not None)
    assert after[1] == "moved" and after[2] == before[-1][2] + 1, after
