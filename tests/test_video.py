"""Synthetic hand-held videos: motion of a few degrees per frame, one cut, motion blur, the occluder."""

import numpy as np

from onepose.synthetic.meshes import make_object
from onepose.synthetic.video import (
    VideoConfig,
    handheld_poses,
    motion_blur,
    occlusion_cover,
    read_video_events,
    render_video,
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
