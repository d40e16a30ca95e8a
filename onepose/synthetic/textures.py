"""Textures for synthetic objects and rooms: photos shipped inside installed packages (scikit-image's and
matplotlib's sample data) and procedural ones (multi-scale noise, colour blobs,
shapes and text drawn with OpenCV)."""

from __future__ import annotations

import importlib.util
import string
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

# (package, path inside it, good as a floor/wall surface)
_PHOTOS = (
    ("matplotlib", "mpl-data/sample_data/grace_hopper.jpg", False),
    ("matplotlib", "mpl-data/sample_data/logo2.png", False),
    ("skimage", "data/astronaut.png", False),
    ("skimage", "data/camera.png", False),
    ("skimage", "data/chelsea.png", False),
    ("skimage", "data/coffee.png", False),
    ("skimage", "data/coins.png", False),
    ("skimage", "data/ihc.png", False),
    ("skimage", "data/logo.png", False),
    ("skimage", "data/motorcycle_left.png", False),
    ("skimage", "data/page.png", False),
    ("skimage", "data/rocket.jpg", False),
    ("skimage", "data/text.png", False),
    ("skimage", "data/hubble_deep_field.jpg", False),
    ("skimage", "data/brick.png", True),
    ("skimage", "data/grass.png", True),
    ("skimage", "data/gravel.png", True),
)


@lru_cache(maxsize=2)
def photo_paths(surfaces: bool = False) -> tuple[Path, ...]:
    """Sample photos shipped by installed packages (missing packages are skipped): object photos, or
    self-similar surface photos (bricks, grass, gravel) that are kept for floors and walls."""
    paths = []
    for package, rel, surface in _PHOTOS:
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations or surface != surfaces:
            continue
        path = Path(list(spec.submodule_search_locations)[0]) / rel
        if path.is_file():
            paths.append(path)
    return tuple(paths)


@lru_cache(maxsize=32)
def _load_photo(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random RGB colours (float 0-255) with varied hue, saturation and brightness."""
    hsv = np.stack([rng.uniform(0, 180, n), rng.uniform(70, 255, n), rng.uniform(60, 255, n)], -1)
    hsv[rng.integers(n), 2] = rng.uniform(10, 60)  # one dark and one light colour for contrast
    hsv[rng.integers(n), 1:] = (rng.uniform(0, 40), rng.uniform(215, 255))
    return cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float32)


def _noise(
    rng: np.random.Generator, h: int, w: int, octaves: int = 6, persistence: float = 0.6
) -> np.ndarray:
    """Multi-scale value noise in [0, 1], shape (h, w)."""
    out = np.zeros((h, w), np.float32)
    amplitude = 1.0
    for o in range(octaves):
        cells = 2.0 * 2**o / max(h, w)
        small = rng.random((max(2, round(h * cells)), max(2, round(w * cells)))).astype(np.float32)
        out += amplitude * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        amplitude *= persistence
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _colormap(values: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] through a piecewise-linear gradient of colours (256-entry lookup table)."""
    stops, levels = np.linspace(0, 1, len(colors)), np.linspace(0, 1, 256)
    lut = np.stack([np.interp(levels, stops, colors[:, c]) for c in range(3)], -1).astype(np.float32)
    return lut[np.clip(values * 255 + 0.5, 0, 255).astype(np.uint8)]


def photo_texture(rng: np.random.Generator, h: int, w: int, surfaces: bool = False) -> np.ndarray:
    """Random crop of a shipped photo with colour jitter (greyscale ones get a random duotone),
    (h, w, 3) float32."""
    paths = photo_paths(surfaces) or photo_paths(not surfaces)
    photo = _load_photo(paths[rng.integers(len(paths))])
    ph, pw = photo.shape[:2]
    aspect = w / h
    ch = rng.uniform(0.45, 1.0) * min(ph, pw / aspect)
    cw = ch * aspect
    y0, x0 = rng.uniform(0, ph - ch), rng.uniform(0, pw - cw)
    crop = photo[int(y0) : int(y0 + ch), int(x0) : int(x0 + cw)]
    image = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA if ch > h else cv2.INTER_CUBIC).astype(
        np.float32
    )
    if np.abs(image - image.mean(-1, keepdims=True)).max() < 10:
        hue = rng.uniform(0, 180)
        dark = [hue, rng.uniform(120, 255), rng.uniform(10, 50)]
        light = [(hue + rng.uniform(-30, 30)) % 180, rng.uniform(30, 150), rng.uniform(200, 255)]
        duotone = cv2.cvtColor(np.array([[dark, light]], np.uint8), cv2.COLOR_HSV2RGB)[0].astype(np.float32)
        image = _colormap(image[..., 0] / 255, duotone)
    gain = rng.uniform(0.85, 1.15, 3) * rng.uniform(0.9, 1.1)
    return np.clip(image * gain, 0, 255)


def _draw_shapes(rng: np.random.Generator, image: np.ndarray, colors: np.ndarray, n: int) -> None:
    """Draw n random ellipses, polygons, rectangles and lines of many sizes in place."""
    h, w = image.shape[:2]
    for _ in range(n):
        color = colors[rng.integers(len(colors))].tolist()
        center = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        size = np.exp(rng.uniform(np.log(0.006), np.log(0.1))) * max(h, w)
        thickness = -1 if rng.random() < 0.7 else max(1, int(size * rng.uniform(0.05, 0.2)))
        kind = rng.integers(4)
        if kind == 0:
            axes = tuple(int(a) for a in size * rng.uniform(0.3, 1.0, 2))
            cv2.ellipse(
                image,
                tuple(int(c) for c in center),
                axes,
                rng.uniform(0, 180),
                0,
                360,
                color,
                thickness,
                cv2.LINE_AA,
            )
        elif kind == 1:
            pts = center + rng.normal(0, size, (int(rng.integers(3, 7)), 2))
            cv2.fillPoly(image, [pts.astype(np.int32)], color, cv2.LINE_AA)
        elif kind == 2:
            half = size * rng.uniform(0.3, 1.0, 2)
            p0, p1 = (center - half).astype(int), (center + half).astype(int)
            cv2.rectangle(
                image, tuple(int(c) for c in p0), tuple(int(c) for c in p1), color, thickness, cv2.LINE_AA
            )
        else:
            end = center + rng.normal(0, 2 * size, 2)
            thick = max(1, int(size * rng.uniform(0.03, 0.15)))
            cv2.line(
                image, tuple(int(c) for c in center), tuple(int(c) for c in end), color, thick, cv2.LINE_AA
            )


def procedural_texture(rng: np.random.Generator, h: int, w: int, shapes: bool = True) -> np.ndarray:
    """Coloured (optionally posterised) multi-scale noise, under shapes of many sizes, (h, w, 3) float32."""
    colors = _palette(rng, 6)
    values = _noise(rng, h, w, persistence=rng.uniform(0.5, 0.75))
    if rng.random() < 0.5:
        levels = int(rng.integers(3, 7))
        values = np.minimum(np.floor(values * levels), levels - 1) / (levels - 1)
    image = _colormap(values, colors)
    image += (_noise(rng, h, w, octaves=8, persistence=0.85)[..., None] - 0.5) * rng.uniform(20, 50)
    if shapes:
        _draw_shapes(rng, image, colors, int(rng.uniform(30, 90) * h * w / 512**2) + 2)
    return np.clip(image, 0, 255)


def _draw_text(rng: np.random.Generator, image: np.ndarray, colors: np.ndarray, n: int) -> None:
    """Draw n random words (letters and digits) in place (uint8), upright or sideways."""
    alphabet = list(string.ascii_letters + string.digits)
    canvas = np.ascontiguousarray(np.rot90(image)) if rng.random() < 0.3 else image
    h, w = canvas.shape[:2]
    for _ in range(n):
        word = "".join(rng.choice(alphabet, int(rng.integers(3, 12))))
        font = int(rng.choice([0, 1, 2, 3, 4, 6, 7])) | (cv2.FONT_ITALIC if rng.random() < 0.2 else 0)
        scale = np.exp(rng.uniform(np.log(0.02), np.log(0.12))) * min(h, w) / 22
        thickness = max(1, int(scale * rng.uniform(1, 3)))
        org = (int(rng.uniform(-0.1, 0.9) * w), int(rng.uniform(0.05, 1.0) * h))
        cv2.putText(
            canvas, word, org, font, scale, colors[rng.integers(len(colors))].tolist(), thickness, cv2.LINE_AA
        )
    if canvas is not image:
        image[:] = np.rot90(canvas, -1)


def make_texture(
    rng: np.random.Generator, h: int, w: int, photo_prob: float = 0.5, text: bool = True
) -> np.ndarray:
    """Well-textured RGB uint8 image (h, w): a photo crop or a procedural pattern,
    with shapes and text on top."""
    h, w = max(int(h), 16), max(int(w), 16)
    colors = _palette(rng, 5)
    if rng.random() < photo_prob and photo_paths():
        image = photo_texture(rng, h, w)
        if rng.random() < 0.5:
            _draw_shapes(rng, image, colors, int(rng.uniform(5, 25) * h * w / 512**2) + 1)
    else:
        image = procedural_texture(rng, h, w)
    image = np.ascontiguousarray(np.clip(image, 0, 255).astype(np.uint8))
    if text and rng.random() < 0.8:
        _draw_text(rng, image, colors, int(rng.uniform(4, 16) * np.sqrt(h * w) / 512) + 1)
    return image
