"""Pictures and tables for reports: box overlays, accuracy plots, markdown tables.

Images are RGB uint8 as PosedSequence.load_image returns them; colours are RGB.
Plots use matplotlib's Agg canvas directly, so nothing depends on (or changes) the pyplot backend.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from onepose.core.geometry import project
from onepose.core.sequence import Box3D
from onepose.evaluation.metrics import cmdeg_success, pose_errors

GREEN, BLUE, RED, WHITE, BLACK = (0, 200, 0), (30, 90, 255), (230, 30, 30), (255, 255, 255), (0, 0, 0)
# The 12 edges of Box3D.corners(): the y- face, the y+ face, then the four edges joining them.
BOX_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
NEAR = 1e-3  # metres; edges with a corner closer than this (or behind the camera) are skipped


def draw_box(
    image: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, box: Box3D, color=GREEN, thickness: int = 2
) -> np.ndarray:
    """Draw the projected 3D box into `image` (in place, like cv2) and return it."""
    uv, depth = project(K, T_cam_obj, box.corners())
    for a, b in BOX_EDGES:
        if min(depth[a], depth[b]) < NEAR:
            continue
        cv2.line(image, _pixel(uv[a]), _pixel(uv[b]), color, thickness, cv2.LINE_AA)
    return image


def overlay(
    image: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray | None,
    T_pred: np.ndarray | None,
    box: Box3D,
    text: str = "",
    success_k: float = 5.0,
) -> np.ndarray:
    """Copy of `image` with the GT box in green and the prediction in blue (within success_k cm-deg) or red.

    Without a GT pose (live use) the prediction is drawn in blue.
    """
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    if T_gt is not None:
        draw_box(out, K, T_gt, box, GREEN, thickness=3)  # under the prediction, wider, so both stay visible
    if T_pred is None:
        label = f"{text} no pose".strip()
    elif T_gt is None:
        draw_box(out, K, T_pred, box, BLUE)
        label = text
    else:
        t_err, R_err = pose_errors(T_pred, T_gt)
        draw_box(out, K, T_pred, box, BLUE if cmdeg_success(t_err, R_err, success_k) else RED, thickness=1)
        label = f"{text} {t_err:.1f}cm {R_err:.1f}deg".strip()
    scale = max(0.4, out.shape[0] / 1000)
    (w, h), baseline = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (w + 8, h + baseline + 8), BLACK, -1)
    cv2.putText(out, label, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, WHITE, 1, cv2.LINE_AA)
    return out


def save_overlay(
    path: Path | str,
    image: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray | None,
    T_pred: np.ndarray | None,
    box: Box3D,
    text: str = "",
) -> Path:
    """overlay(...) written to path (PNG or JPEG by suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    drawn = overlay(image, K, T_gt, T_pred, box, text)
    if not cv2.imwrite(str(path), cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: cannot write image")
    return path


def plot_accuracy(
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    path: Path | str,
    title: str = "",
    xlabel: str = "threshold k (k cm, k deg)",
) -> Path:
    """PNG of accuracy against threshold, one line per method (curves from metrics.accuracy_curve)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from matplotlib.backends.backend_agg import (
        FigureCanvasAgg,
    )  # the eval extra; overlays and tables need only cv2
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5, 3.5), dpi=120)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    for method, (thresholds, fractions) in curves.items():
        ax.plot(thresholds, fractions, marker="o", markersize=3, label=method)
    ax.set(xlabel=xlabel, ylabel="accuracy (fraction of frames)", ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend()
    figure.tight_layout()
    figure.savefig(path, format="png")
    return path


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    """GitHub markdown table; floats to 3 decimals, missing or None as '-'."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(column)) for column in columns) + " |")
    return "\n".join(lines)


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, (float, np.floating)):
        return "-" if np.isnan(value) else f"{value:.3f}"
    return str(value).replace("|", "\\|")


def _pixel(uv: np.ndarray) -> tuple[int, int]:
    return int(round(float(uv[0]))), int(round(float(uv[1])))
