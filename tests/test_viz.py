import cv2
import numpy as np

from onepose.core.sequence import Box3D
from onepose.evaluation.viz import (
    draw_box,
    markdown_table,
    overlay,
    plot_accuracy,
    save_overlay,
)

K = np.array([[200.0, 0, 100], [0, 200.0, 100], [0, 0, 1]])
BOX = Box3D(np.full(3, -0.1), np.full(3, 0.1))


def at(z: float, x: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, 0, z]
    return T


def coloured(image: np.ndarray, channel: int) -> np.ndarray:
    """Mask of pixels dominated by one RGB channel."""
    others = np.delete(image, channel, axis=2).max(axis=2).astype(int)
    return image[..., channel].astype(int) > others + 100


def test_overlay_draws_gt_where_the_box_projects():
    image = np.zeros((200, 200, 3), np.uint8)
    out = overlay(image, K, at(1.0), None, BOX)
    assert not image.any()  # the input is untouched
    green = coloured(out, 1)
    # front face at z=0.9 spans 100 +- 22.2 px, back face at z=1.1 spans 100 +- 18.2 px
    assert green[78, 90:110].any() and green[118, 90:110].any() and green[90:110, 82].any()
    assert not green[95:105, 95:105].any() and not green[150:, 150:].any()
    assert out[:30, :60].any()  # the "no pose" label


def test_overlay_colours_prediction_by_success():
    image = np.zeros((200, 200, 3), np.uint8)
    near = overlay(image, K, at(1.0), at(1.0, x=0.02), BOX)
    far = overlay(image, K, at(1.0), at(1.0, x=0.2), BOX)
    assert coloured(near, 2).sum() > 50 and coloured(near, 0).sum() < 5
    assert coloured(far, 0).sum() > 50 and coloured(far, 2).sum() < 5
    assert coloured(far, 0)[:, 130:].any()  # prediction shifted 0.2 m -> about 40 px right


def test_draw_box_skips_a_box_behind_the_camera():
    image = np.zeros((200, 200, 3), np.uint8)
    assert not draw_box(image, K, at(-1.0), BOX, (0, 255, 0)).any()
    assert draw_box(image, K, at(1.0), BOX, (0, 255, 0)).any()


def test_save_overlay_and_plot_write_pngs(tmp_path):
    path = save_overlay(
        tmp_path / "sub" / "frame.png", np.zeros((200, 200, 3), np.uint8), K, at(1.0), None, BOX, "f0"
    )
    saved = cv2.imread(str(path))
    assert saved.shape == (200, 200, 3) and saved[..., 1].any()

    k = np.arange(1, 11)
    plot = plot_accuracy({"ours": (k, k / 10), "hloc": (k, k / 20)}, tmp_path / "acc.png", "k cm-k deg")
    assert plot.stat().st_size > 1000
    assert cv2.imread(str(plot)) is not None


def test_markdown_table():
    table = markdown_table(
        [{"method": "ours", "5cm5deg": 0.8561, "ms": None}, {"method": "a|b", "5cm5deg": 1}],
        ["method", "5cm5deg", "ms"],
    )
    assert table.splitlines() == [
        "| method | 5cm5deg | ms |",
        "|---|---|---|",
        "| ours | 0.856 | - |",
        "| a\\|b | 1 | - |",
    ]
