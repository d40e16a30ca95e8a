"""Synthetic hand-held videos: motion of a few degrees per frame, one cut, motion blur, the occluder."""

import numpy as np

from onepose.core import geometry
from onepose.synthetic.meshes import make_object
from onepose.synthetic.video import (
    VideoConfig,
    handheld_poses,
    motion_blur,
    occlusion_cover,
    read_video_events,
    render_video,
    still_camera_config,
    still_camera_poses,
)
from onepose.tracking.tracker import pose_change


def test_handheld_motion_is_a_few_degrees_per_frame_with_one_cut():
    poses, cut = handheld_poses(200, 0.5, VideoConfig(frames=200, cut_at=0.6), seed=3)
    steps = np.array([pose_change(poses[i - 1], poses[i])[0] for i in range(1, len(poses))])
    assert cut == 120
    assert steps[cut - 1] > 30  # the cut: far from the previous frame
    smooth = np.delete(steps, cut - 1)
    assert 1.0 < np.median(smooth) < 5.0 and smooth.max() < 10.0, (np.median(smooth), smooth.max())
    _, no_cut = handheld_poses(50, 0.5, VideoConfig(frames=50, cut_at=None), seed=3)
    assert no_cut is None


def test_motion_blur_follows_the_motion():
    image = np.zeros((41, 41, 3), np.uint8)
    image[20, 20] = 255
    assert np.array_equal(motion_blur(image, np.array([0.3, 0.0])), image)
    blurred = motion_blur(image, np.array([8.0, 0.0]))[..., 0]
    rows, cols = np.nonzero(blurred)
    assert set(rows) == {20} and cols.max() - cols.min() >= 6  # spread along x only


def test_occlusion_ramps_in_and_out():
    covers = [occlusion_cover(i, 10, 18) for i in range(8, 20)]
    assert covers[:2] == [0.0, 0.0] and covers[-2:] == [0.0, 0.0]
    assert max(covers) == 1.0 and 0 < covers[2] < 1


def test_render_video_records_events(tmp_path):
    config = VideoConfig(frames=12, occlusion=(0.25, 0.75), cut_at=0.5, image_size=(160, 120))
    seq = render_video(tmp_path / "video", make_object("box", 2), config, seed=1)
    events = read_video_events(tmp_path / "video")
    assert len(seq) == 12 and events["cut"] == 6 and events["occlusion"] == [3, 9]
    assert max(events["occluded_share"]) == 1.0 and events["blur_px"][0] > 0
    assert seq.load_image(0).shape == (120, 160, 3)


def test_still_camera_motions_move_the_object_not_the_camera():
    reach = 0.5
    turntable, cut = still_camera_poses(60, reach, still_camera_config("turntable", 60), seed=1)
    assert cut is None
    # the object turns in place: its centre stays where it is in the camera, one step of 1.5 deg per frame
    np.testing.assert_allclose(turntable[:, :3, 3], np.broadcast_to(turntable[0, :3, 3], (60, 3)), atol=1e-9)
    steps = [pose_change(turntable[i - 1], turntable[i])[0] for i in range(1, 60)]
    np.testing.assert_allclose(steps, 1.5, atol=1e-6)
    held, _ = still_camera_poses(200, reach, still_camera_config("held", 200), seed=1)
    steps = np.array([pose_change(held[i - 1], held[i]) for i in range(1, 200)])
    assert 1.0 < np.median(steps[:, 0]) < 5.0 and steps[:, 0].max() < 10.0
    wander = np.ptp(held[:, :3, 3], axis=0)
    assert wander.max() > 0.05 * reach  # carried around, not only turned


def test_still_camera_video_has_a_still_background_and_a_moving_hand(tmp_path):
    config = still_camera_config("held", 8, image_size=(160, 120), deg_per_frame=4.0)
    seq = render_video(tmp_path / "video", make_object("box", 2), config, seed=1, background_seed=3)
    first, last = seq.load_image(0).astype(float), seq.load_image(7).astype(float)
    background = np.ones((120, 160), bool)  # away from the object and its hand in both frames
    for i in (0, 7):
        x0, y0, x1, y1 = geometry.box_from_projection(seq.K[i], seq.T_cam_obj[i], seq.box.corners())
        grow = 0.6 * max(x1 - x0, y1 - y0)
        background[
            max(0, int(y0 - grow)) : int(y1 + grow) + 1, max(0, int(x0 - grow)) : int(x1 + grow) + 1
        ] = False
    assert background.mean() > 0.1
    still = np.abs(first - last).max(-1)[background]
    assert np.median(still) < 8  # sensor noise only
    assert read_video_events(tmp_path / "video")["config"]["motion"] == "held"
    # the same background seed gives the same background photo
    again = render_video(tmp_path / "again", make_object("box", 2), config, seed=5, background_seed=3)
    assert np.median(np.abs(again.load_image(0).astype(float) - first).max(-1)[background]) < 8
