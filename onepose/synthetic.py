"""Synthetic scans: textured objects rendered offscreen with pyrender (EGL) under random scenes and lights.

Everything is deterministic from a seed and needs nothing from the network: photo textures come from
images shipped inside installed packages (scikit-image's and matplotlib's sample data), the rest is
procedural (multi-scale noise, colour blobs, shapes and text drawn with OpenCV).

Object frame: metres, z up, mesh centred on its bounding-box centre; the object rests on the plane
z = mesh minimum (the floor of the "room" background). Poses are object-to-camera in OpenCV axes.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before pyrender/OpenGL are imported

import importlib.util
import string
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pyrender
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from .geometry import inverse
from .readers.scan import read_scan, write_scan_manifest
from .sequence import Box3D, DataError, PosedSequence

PROCEDURAL_KINDS = ("box", "cylinder", "sphere", "capsule", "bottle", "composite")
YCB_MESH = "textured_simple_reoriented.obj"
BOX_PADDING = 0.005  # metres added on each side of the tight mesh box
TEXELS_PER_METRE = 2500.0
MAX_ATLAS_TEXELS = 2048 * 2048
MAX_TEXTURE_SIDE = 2048
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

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


def default_data_root() -> Path:
    """ONEPOSE_SHARED_DATA, else ../shared/data next to the repository."""
    env = os.environ.get("ONEPOSE_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


# ----------------------------------------------------------------------------------------------
# Textures
# ----------------------------------------------------------------------------------------------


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


def _noise(rng: np.random.Generator, h: int, w: int, octaves: int = 6, persistence: float = 0.6) -> np.ndarray:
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


def _photo_texture(rng: np.random.Generator, h: int, w: int, surfaces: bool = False) -> np.ndarray:
    """Random crop of a shipped photo with colour jitter (greyscale ones get a random duotone), (h, w, 3) float32."""
    paths = photo_paths(surfaces) or photo_paths(not surfaces)
    photo = _load_photo(paths[rng.integers(len(paths))])
    ph, pw = photo.shape[:2]
    aspect = w / h
    ch = rng.uniform(0.45, 1.0) * min(ph, pw / aspect)
    cw = ch * aspect
    y0, x0 = rng.uniform(0, ph - ch), rng.uniform(0, pw - cw)
    crop = photo[int(y0) : int(y0 + ch), int(x0) : int(x0 + cw)]
    image = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA if ch > h else cv2.INTER_CUBIC).astype(np.float32)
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
            cv2.ellipse(image, tuple(int(c) for c in center), axes, rng.uniform(0, 180), 0, 360, color, thickness, cv2.LINE_AA)
        elif kind == 1:
            pts = center + rng.normal(0, size, (int(rng.integers(3, 7)), 2))
            cv2.fillPoly(image, [pts.astype(np.int32)], color, cv2.LINE_AA)
        elif kind == 2:
            half = size * rng.uniform(0.3, 1.0, 2)
            p0, p1 = (center - half).astype(int), (center + half).astype(int)
            cv2.rectangle(image, tuple(int(c) for c in p0), tuple(int(c) for c in p1), color, thickness, cv2.LINE_AA)
        else:
            end = center + rng.normal(0, 2 * size, 2)
            thick = max(1, int(size * rng.uniform(0.03, 0.15)))
            cv2.line(image, tuple(int(c) for c in center), tuple(int(c) for c in end), color, thick, cv2.LINE_AA)


def _procedural_texture(rng: np.random.Generator, h: int, w: int, shapes: bool = True) -> np.ndarray:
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
        cv2.putText(canvas, word, org, font, scale, colors[rng.integers(len(colors))].tolist(), thickness, cv2.LINE_AA)
    if canvas is not image:
        image[:] = np.rot90(canvas, -1)


def make_texture(rng: np.random.Generator, h: int, w: int, photo_prob: float = 0.5, text: bool = True) -> np.ndarray:
    """Well-textured RGB uint8 image (h, w): a photo crop or a procedural pattern, with shapes and text on top."""
    h, w = max(int(h), 16), max(int(w), 16)
    colors = _palette(rng, 5)
    if rng.random() < photo_prob and photo_paths():
        image = _photo_texture(rng, h, w)
        if rng.random() < 0.5:
            _draw_shapes(rng, image, colors, int(rng.uniform(5, 25) * h * w / 512**2) + 1)
    else:
        image = _procedural_texture(rng, h, w)
    image = np.ascontiguousarray(np.clip(image, 0, 255).astype(np.uint8))
    if text and rng.random() < 0.8:
        _draw_text(rng, image, colors, int(rng.uniform(4, 16) * np.sqrt(h * w) / 512) + 1)
    return image


# ----------------------------------------------------------------------------------------------
# Meshes
# ----------------------------------------------------------------------------------------------


@dataclass
class _Part:
    """One UV-mapped surface patch: local uv in [0, 1]^2, physical size of the uv square (metres)."""

    vertices: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3), counter-clockwise seen from outside
    uv: np.ndarray  # (V, 2)
    extent: tuple[float, float]  # (width along u, height along v), metres

    def transformed(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> _Part:
        extent = (scale * self.extent[0], scale * self.extent[1])
        return _Part(scale * self.vertices @ R.T + t, self.normals @ R.T, self.faces, self.uv, extent)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of a (nu+1) x (nv+1) vertex grid indexed i * (nv+1) + j; normal = d/du x d/dv."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + nv + 1, a + nv + 2, a + 1
    return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])


def _quad(origin: np.ndarray, a: np.ndarray, b: np.ndarray) -> _Part:
    """Rectangle origin + s*a + t*b, facing a x b."""
    uv = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], np.float64)
    vertices = origin + uv[:, :1] * a + uv[:, 1:] * b
    normal = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
    return _Part(vertices, np.tile(normal, (4, 1)), _grid_faces(1, 1), uv, (float(np.linalg.norm(a)), float(np.linalg.norm(b))))


def _box_parts(size: np.ndarray) -> list[_Part]:
    """Six faces of a box centred at the origin; side faces have v pointing up (+z)."""
    half = np.asarray(size, float) / 2
    e = np.eye(3)
    parts = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = sign * e[axis]
            b = e[2] if axis < 2 else e[1]
            a = np.cross(b, n)
            a, b = a * (2 * half @ np.abs(a)), b * (2 * half @ np.abs(b))
            parts.append(_quad(n * half[axis] - (a + b) / 2, a, b))
    return parts


def _revolution_part(r: np.ndarray, z: np.ndarray, segments: int = 72) -> _Part:
    """Surface of revolution about z of the profile (r, z), ordered bottom to top."""
    theta = np.linspace(0, 2 * np.pi, segments + 1)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    vertices = np.stack([r * c, r * s, np.broadcast_to(z, c.shape[:1] + z.shape)], -1).reshape(-1, 3)
    dr, dz = np.gradient(r), np.gradient(z)
    length = np.hypot(dr, dz) + 1e-12
    nr, nz = dz / length, -dr / length
    normals = np.stack([nr * c, nr * s, np.broadcast_to(nz, c.shape[:1] + z.shape)], -1).reshape(-1, 3)
    arc = np.concatenate([[0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
    u, v = np.meshgrid(theta / (2 * np.pi), arc / arc[-1], indexing="ij")
    uv = np.stack([u, v], -1).reshape(-1, 2)
    return _Part(vertices, normals, _grid_faces(segments, len(r) - 1), uv, (2 * np.pi * float(r.max()), float(arc[-1])))


def _disc_part(radius: float, z: float, up: bool, segments: int = 72) -> _Part:
    """Flat disc at height z facing +z (up) or -z, with planar uv."""
    theta = np.linspace(0, 2 * np.pi, segments + 1)
    rho = np.array([0.0, 0.5, 1.0]) * radius
    x, y = np.cos(theta)[:, None] * rho, np.sin(theta)[:, None] * rho
    vertices = np.stack([x, y, np.full_like(x, z)], -1).reshape(-1, 3)
    faces = _grid_faces(segments, len(rho) - 1)  # d/dtheta x d/drho points down
    if up:
        faces = faces[:, ::-1]
    normals = np.tile([0.0, 0.0, 1.0 if up else -1.0], (len(vertices), 1))
    uv = 0.5 + vertices[:, :2] / (2 * radius)
    if not up:
        uv[:, 0] = 1 - uv[:, 0]  # seen from below: keep the texture unmirrored
    return _Part(vertices, normals, faces, uv, (2 * radius, 2 * radius))


def _cylinder_parts(radius: float, height: float) -> list[_Part]:
    z = np.array([-height / 2, height / 2])
    return [
        _revolution_part(np.array([radius, radius]), z),
        _disc_part(radius, height / 2, True),
        _disc_part(radius, -height / 2, False),
    ]


def _sphere_parts(radius: float) -> list[_Part]:
    phi = np.linspace(0, np.pi, 37)
    return [_revolution_part(radius * np.sin(phi), -radius * np.cos(phi))]


def _capsule_parts(radius: float, length: float) -> list[_Part]:
    """Capsule along z with total length `length` (>= 2 * radius)."""
    phi = np.linspace(0, np.pi / 2, 13)
    half = max(length / 2 - radius, 0.0)
    r = np.concatenate([radius * np.sin(phi), radius * np.cos(phi)])
    z = np.concatenate([-half - radius * np.cos(phi), half + radius * np.sin(phi)])
    return [_revolution_part(r, z)]


def _bottle_parts(rng: np.random.Generator, height: float, max_radius: float) -> list[_Part]:
    """Smooth random profile of revolution with flat bottom and top."""
    knots = np.linspace(0, 1, 6)
    radii = max_radius * rng.uniform(0.35, 1.0, 6)
    radii[0] = max(radii[0], 0.7 * max_radius)  # stable base
    t = np.linspace(0, 1, 40)
    r = np.interp(t, knots, radii)
    r = np.convolve(np.pad(r, 3, mode="edge"), np.ones(7) / 7, mode="valid")
    z = (t - 0.5) * height
    return [_revolution_part(r, z), _disc_part(float(r[-1]), height / 2, True), _disc_part(float(r[0]), -height / 2, False)]


def _primitive_parts(rng: np.random.Generator, kind: str, lo: float = 0.08, hi: float = 0.30, yaw: bool = False) -> list[_Part]:
    """Parts of one primitive whose largest extent lies in [lo, hi] metres, centred at the origin.

    Round primitives stand on their axis (z) or lie along x; yaw turns the result randomly about z.
    """
    if kind == "box":
        size = rng.uniform(0.4, 1.0, 3)
        parts = _box_parts(size * rng.uniform(lo, hi) / size.max())
    elif kind == "cylinder":
        d, h = rng.uniform(lo, min(hi, 0.24)), rng.uniform(lo, hi)
        parts = _cylinder_parts(d / 2, h)
    elif kind == "sphere":
        parts = _sphere_parts(rng.uniform(lo, hi) / 2)
    elif kind == "capsule":
        length = rng.uniform(lo, hi)
        parts = _capsule_parts(length * rng.uniform(0.15, 0.4), length)
    elif kind == "bottle":
        h = rng.uniform(max(lo, 0.12), hi)
        parts = _bottle_parts(rng, h, rng.uniform(0.12, 0.3) * h)
    else:
        raise ValueError(f"unknown primitive kind {kind!r}")
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]) if kind != "box" and rng.random() < 0.35 else np.eye(3)
    if yaw:
        a = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ R
    return [p.transformed(R, np.zeros(3)) for p in parts]


def _composite_parts(rng: np.random.Generator) -> list[_Part]:
    """2-4 overlapping primitives, scaled so that the whole fits in 8-30 cm."""
    parts = _primitive_parts(rng, str(rng.choice(["box", "cylinder"])), 0.08, 0.2)
    for _ in range(int(rng.integers(1, 4))):
        # centre the new primitive on a surface point of the others, so that they overlap
        vertices = np.concatenate([p.vertices for p in parts])
        candidates = vertices[rng.integers(len(vertices), size=8)]
        anchor = candidates[np.argmax(candidates[:, 2])] if rng.random() < 0.5 else candidates[0]
        new = _primitive_parts(rng, str(rng.choice(["box", "cylinder", "sphere", "capsule"])), 0.04, 0.14, yaw=True)
        nlo, nhi = _bounds(new)
        parts += [p.transformed(np.eye(3), anchor - (nlo + nhi) / 2) for p in new]
    lo, hi = _bounds(parts)
    scale = rng.uniform(0.1, 0.3) / float((hi - lo).max())
    return [p.transformed(np.eye(3), -scale * (lo + hi) / 2, scale) for p in parts]


def _bounds(parts: list[_Part]) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.concatenate([p.vertices for p in parts])
    return vertices.min(0), vertices.max(0)


def _pack(sizes: list[tuple[int, int]], pad: int) -> tuple[list[tuple[int, int]], tuple[int, int]]:
    """Shelf-pack (w, h) rectangles (each grown by pad on all sides); returns top-left corners and atlas (w, h)."""
    area = sum((w + 2 * pad) * (h + 2 * pad) for w, h in sizes)
    width = max(max(w for w, _ in sizes) + 2 * pad, int(np.sqrt(area) * 1.15))
    order = sorted(range(len(sizes)), key=lambda i: -sizes[i][1])
    corners = [(0, 0)] * len(sizes)
    x = y = shelf = 0
    for i in order:
        w, h = sizes[i][0] + 2 * pad, sizes[i][1] + 2 * pad
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        corners[i] = (x + pad, y + pad)
        x, shelf = x + w, max(shelf, h)
    return corners, (width, y + shelf)


def _textured_mesh(
    rng: np.random.Generator, parts: list[_Part], photo_prob: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Image.Image]:
    """Concatenate parts into (vertices, faces, normals, uv, atlas image), a distinct texture per part."""
    density = TEXELS_PER_METRE
    area = sum(p.extent[0] * p.extent[1] for p in parts) * density**2
    density *= min(1.0, np.sqrt(MAX_ATLAS_TEXELS / 1.3 / area))
    sizes = [tuple(int(np.clip(e * density, 16, MAX_TEXTURE_SIDE)) for e in p.extent) for p in parts]
    pad = 4
    corners, (aw, ah) = _pack(sizes, pad)
    atlas = np.zeros((ah, aw, 3), np.uint8)
    uvs, offset, faces = [], 0, []
    for part, (w, h), (x, y) in zip(parts, sizes, corners):
        tile = make_texture(rng, h, w, photo_prob)
        atlas[y - pad : y + h + pad, x - pad : x + w + pad] = cv2.copyMakeBorder(tile, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        # uv (0, 0) is the tile's bottom-left texel corner; image rows grow downwards, texture v upwards
        uvs.append(np.stack([(x + part.uv[:, 0] * w) / aw, 1 - (y + (1 - part.uv[:, 1]) * h) / ah], -1))
        faces.append(part.faces + offset)
        offset += len(part.vertices)
    vertices, normals = np.concatenate([p.vertices for p in parts]), np.concatenate([p.normals for p in parts])
    return vertices, np.concatenate(faces), normals, np.concatenate(uvs), Image.fromarray(atlas)


@dataclass(frozen=True)
class SyntheticObject:
    """A textured mesh in metres (z up, centred on its bounding box) and its padded 3D box."""

    name: str
    mesh: trimesh.Trimesh
    box: Box3D

    @property
    def diameter(self) -> float:
        """Largest distance between two mesh vertices, metres."""
        vertices = self.mesh.vertices
        if len(vertices) > 4:
            vertices = vertices[ConvexHull(vertices).vertices]
        return float(pdist(vertices).max())

    @property
    def floor_z(self) -> float:
        """Height of the plane the object rests on."""
        return float(self.mesh.vertices[:, 2].min())


def _finish(
    name: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, uv: np.ndarray, image: Image.Image
) -> SyntheticObject:
    """Object with its mesh centred on its bounding box."""
    lo, hi = vertices.min(0), vertices.max(0)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    mesh = trimesh.Trimesh(vertices - (lo + hi) / 2, faces, vertex_normals=normals, visual=visual, process=False)
    half = (hi - lo) / 2 + BOX_PADDING
    return SyntheticObject(name, mesh, Box3D(-half, half))


def list_object_kinds(data_root: Path | str | None = None) -> list[str]:
    """Procedural kinds, then "ycb:NAME" for each YCB mesh found under data_root/meshes/ycb."""
    ycb = Path(data_root or default_data_root()) / "meshes" / "ycb"
    found = sorted(d.name for d in ycb.glob("*") if (d / YCB_MESH).is_file()) if ycb.is_dir() else []
    return list(PROCEDURAL_KINDS) + [f"ycb:{name}" for name in found]


def make_object(kind: str, seed: int = 0, data_root: Path | str | None = None) -> SyntheticObject:
    """A textured object of `kind` (see list_object_kinds), deterministic for (kind, seed).

    Procedural kinds get random sizes (largest extent 8-30 cm) and a distinct photo or procedural
    texture on each face; "ycb:NAME" loads data_root/meshes/ycb/NAME with its own texture.
    """
    if kind.startswith("ycb:"):
        return load_ycb(kind[4:], data_root)
    if kind not in PROCEDURAL_KINDS:
        raise ValueError(f"unknown object kind {kind!r}; choose from {list_object_kinds(data_root)}")
    rng = np.random.default_rng([seed, zlib.crc32(kind.encode())])
    parts = _composite_parts(rng) if kind == "composite" else _primitive_parts(rng, kind)
    return _finish(f"{kind}-{seed}", *_textured_mesh(rng, parts))


def load_ycb(name: str, data_root: Path | str | None = None) -> SyntheticObject:
    """A YCB mesh from data_root/meshes/ycb/NAME (texture downscaled to at most 2048 px)."""
    path = Path(data_root or default_data_root()) / "meshes" / "ycb" / name / YCB_MESH
    if not path.is_file():
        raise DataError(f"{path}: YCB mesh not found (set ONEPOSE_SHARED_DATA to the folder holding meshes/)")
    mesh = trimesh.load(path, process=False, force="mesh")
    image = mesh.visual.material.image.convert("RGB")
    if max(image.size) > MAX_TEXTURE_SIDE:
        factor = MAX_TEXTURE_SIDE / max(image.size)
        image = image.resize((round(image.size[0] * factor), round(image.size[1] * factor)), Image.LANCZOS)
    return _finish(name, mesh.vertices, mesh.faces, mesh.vertex_normals, mesh.visual.uv, image)


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------


def camera_matrix(image_size: tuple[int, int] = (640, 480), fov_deg: float = 60.0) -> np.ndarray:
    """Pinhole K (OpenCV, pixel centres at integers) with the given horizontal field of view."""
    w, h = image_size
    f = w / 2 / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def look_at(
    eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Object-to-camera pose (OpenCV axes) of a camera at `eye` looking at `target`, image up ~ `up`, then rolled."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    roll = np.radians(roll_deg)
    x, y = np.cos(roll) * x + np.sin(roll) * y, -np.sin(roll) * x + np.cos(roll) * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def orbit_poses(
    n: int,
    radius: float | tuple[float, float] = 0.6,
    elevation_deg: tuple[float, float] = (20.0, 50.0),
    rings: int = 2,
    waves: float = 2.0,
    azimuth_offset_deg: float = 0.0,
    elevation_jitter_deg: float = 0.0,
    roll_deg: float = 0.0,
    look_jitter: float = 0.0,
    center: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    seed: int = 0,
) -> np.ndarray:
    """(n, 4, 4) object-to-camera poses on orbits around `center`, each ring a full 360 deg turn.

    rings >= 2: rings at elevations evenly spaced over the elevation_deg range, frames split evenly and
    interleaved in azimuth. rings == 1: one turn whose elevation oscillates over the range `waves` times.
    Per frame: radius uniform in the range (or fixed), elevation jitter, roll uniform in +-roll_deg, and
    a look-at point offset by up to look_jitter metres per axis.
    """
    rng = np.random.default_rng(seed)
    lo, hi = elevation_deg
    counts = [n // rings + (r < n % rings) for r in range(rings)]
    azimuth, elevation = [], []
    for r, m in enumerate(counts):
        turn = np.arange(m) / m
        azimuth.append(360 * turn + azimuth_offset_deg + r * 360 / max(m, 1) / rings)
        if rings == 1:
            elevation.append((lo + hi) / 2 + (hi - lo) / 2 * np.sin(2 * np.pi * waves * turn))
        else:
            elevation.append(np.full(m, lo + (hi - lo) * r / (rings - 1)))
    azimuth, elevation = np.radians(np.concatenate(azimuth)), np.concatenate(elevation)
    elevation = np.radians(np.clip(elevation + rng.uniform(-1, 1, n) * elevation_jitter_deg, -85, 85))
    dist = np.full(n, float(radius)) if np.ndim(radius) == 0 else rng.uniform(*radius, n)
    center = np.asarray(center, float)
    direction = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1)
    targets = center + rng.uniform(-1, 1, (n, 3)) * look_jitter
    rolls = rng.uniform(-1, 1, n) * roll_deg
    return np.stack([look_at(center + d * direction[i], targets[i], rolls[i]) for i, d in enumerate(dist)])


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackgroundConfig:
    """kind "room": textured floor (the object rests on it, with its shadows) and walls, consistent in 3D.
    kind "image": a fresh photo or procedural image composited behind the object in every frame."""

    kind: str = "room"
    room_half_size: tuple[float, float] = (1.5, 2.5)  # metres from the object to each wall
    floor_texels_per_metre: float = 800.0
    photo_prob: float = 0.6


@dataclass(frozen=True)
class LightingConfig:
    """Random lights fixed in the object frame for a whole sequence."""

    ambient: tuple[float, float] = (0.15, 0.4)  # share of the floor irradiance that is ambient
    directional: tuple[int, int] = (1, 2)  # inclusive range of counts
    directional_elevation_deg: tuple[float, float] = (30.0, 80.0)
    point: tuple[int, int] = (0, 2)
    exposure: tuple[float, float] = (0.8, 1.3)  # irradiance of the floor under the object; 1 shows textures as they are
    shadows: bool = True  # object shadows and contact occlusion on the floor
    roughness: tuple[float, float] = (0.35, 0.85)  # of the object's material: lower gives sharper highlights


@dataclass(frozen=True)
class SensorConfig:
    """Per-frame image degradations (0 disables)."""

    blur_sigma: tuple[float, float] = (0.0, 0.7)  # Gaussian blur sigma range, pixels
    noise_std: float = 2.0  # Gaussian pixel noise, 0-255 units


@dataclass(frozen=True)
class _Light:
    """Directional (direction: unit vector towards the light) or point (position) light; radiance in pyrender units."""

    radiance: np.ndarray  # (3,) linear RGB
    direction: np.ndarray | None = None
    position: np.ndarray | None = None


def _irradiance(lights: list[_Light], points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(..., 3) diffuse irradiance (pyrender's Lambert term, no shadows) at points (..., 3) sharing a normal."""
    out = np.zeros(points.shape, np.float32)
    for light in lights:
        if light.direction is not None:
            out += np.float32(max(0.0, float(normal @ light.direction)) / np.pi) * light.radiance.astype(np.float32)
        else:
            d = light.position.astype(np.float32) - points
            dist = np.sqrt(np.einsum("...i,...i->...", d, d))
            cos_over_d2 = np.clip(d @ normal.astype(np.float32), 0, None) / dist**3
            out += cos_over_d2[..., None] * (light.radiance / np.pi).astype(np.float32)
    return out


def _random_lights(rng: np.random.Generator, config: LightingConfig, floor: np.ndarray) -> tuple[np.ndarray, list[_Light]]:
    """Ambient colour and lights scaled so that the floor point `floor` receives the drawn exposure."""

    def tint() -> np.ndarray:  # warm to cool white of random relative strength
        t = rng.uniform(-1, 1)
        return np.array([1 + 0.12 * t, 1.0, 1 - 0.12 * t]) * rng.uniform(0.95, 1.05, 3) * rng.uniform(0.3, 1.0)

    lights = []
    for _ in range(rng.integers(config.directional[0], config.directional[1] + 1)):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*config.directional_elevation_deg))
        lights.append(_Light(tint(), direction=np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])))
    for _ in range(rng.integers(config.point[0], config.point[1] + 1)):
        az, el, dist = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(20, 70)), rng.uniform(0.6, 1.5)
        position = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        lights.append(_Light(tint() * dist**2 * 0.5, position=position))
    exposure, ambient_share = rng.uniform(*config.exposure), rng.uniform(*config.ambient)
    direct = float(_irradiance(lights, floor[None], np.array([0.0, 0.0, 1.0])).mean())
    scale = (1 - ambient_share) * exposure / max(direct, 1e-6)
    lights = [_Light(light.radiance * scale, light.direction, light.position) for light in lights]
    return np.full(3, ambient_share * exposure), lights


def _light_pose(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """pyrender node pose at `source` whose -z axis points at `target`."""
    z = source - target
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    pose[:3, 3] = source
    return pose


def _pyrender_mesh(
    vertices: np.ndarray,
    normals: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    image: np.ndarray,
    roughness: float,
    wrap: int = pyrender.GLTF.REPEAT,
) -> pyrender.Mesh:
    """Opaque textured PBR mesh (RGB uint8 texture)."""
    if image.shape[1] * 3 % 4:  # OpenGL unpacks texture rows 4-byte aligned: pad RGB rows by going RGBA
        image = np.concatenate([image, np.full(image.shape[:2] + (1,), 255, np.uint8)], -1)
    channels = "RGBA" if image.shape[2] == 4 else "RGB"
    texture = pyrender.Texture(source=image, source_channels=channels, sampler=pyrender.Sampler(wrapS=wrap, wrapT=wrap))
    material = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=roughness, alphaMode="OPAQUE"
    )
    primitive = pyrender.Primitive(positions=vertices, normals=normals, texcoord_0=uv, indices=faces, material=material)
    mesh = pyrender.Mesh([primitive])
    mesh._bounds = primitive.bounds  # pyrender 0.1.45 computes Mesh.bounds with np.infty, gone in NumPy 2
    return mesh


def _pyrender_camera(K: np.ndarray) -> pyrender.IntrinsicsCamera:
    # pyrender puts pixel centres at half-integers, OpenCV at integers
    return pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.01, zfar=50.0)


def _object_scene(
    obj: SyntheticObject, ambient: np.ndarray, lights: list[_Light], roughness: float
) -> tuple[pyrender.Scene, pyrender.Node, pyrender.Node]:
    """Scene (transparent background) with the object and its lights; returns it, the object node, the camera node."""
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=ambient)
    mesh = obj.mesh
    image = np.asarray(mesh.visual.material.image.convert("RGB"))
    obj_node = scene.add(_pyrender_mesh(mesh.vertices, mesh.vertex_normals, mesh.faces, mesh.visual.uv, image, roughness))
    for k, light in enumerate(lights):
        strength = float(light.radiance.max())
        if light.direction is not None:
            source = pyrender.DirectionalLight(color=light.radiance / strength, intensity=strength)
            scene.add_node(_LightNode(k, light=source, matrix=_light_pose(light.direction, np.zeros(3))))
        else:
            source = pyrender.PointLight(color=light.radiance / strength, intensity=strength)
            scene.add_node(_LightNode(k, light=source, matrix=_light_pose(light.position, np.zeros(3))))
    return scene, obj_node, scene.add(_pyrender_camera(np.eye(3)))


class _LightNode(pyrender.Node):
    """pyrender sums the lights in the order of a set; hashing by index makes that order, and so the
    floating-point rounding of the image, the same in every run."""

    def __init__(self, index: int, **kwargs):
        super().__init__(**kwargs)
        self._index = index

    def __hash__(self) -> int:
        return self._index


def _floor_loss(
    obj: SyntheticObject, lights: list[_Light], ambient: np.ndarray, rng: np.random.Generator, res: float = 0.002
) -> tuple[np.ndarray, np.ndarray, float]:
    """Irradiance lost on the floor around the object: its shadows and a contact occlusion under it.

    Returns (loss raster (H, W, 3), floor (x, y) of raster pixel (0, 0), metres per pixel).
    """
    vertices, faces = obj.mesh.vertices, obj.mesh.faces
    floor = obj.floor_z
    height = vertices[:, 2] - floor
    shadows = []  # (floor xy of every vertex, irradiance it blocks, blur sigma in metres)
    for light in lights:
        if light.direction is not None and light.direction[2] > 0.25:  # lower lights: long, faint shadows
            xy = vertices[:, :2] - height[:, None] * light.direction[:2] / light.direction[2]
            shadows.append((xy, light.direction[2] * light.radiance / np.pi, rng.uniform(0.002, 0.008)))
    lit = ambient + _irradiance(lights, np.array([[0.0, 0.0, floor]]), np.array([0.0, 0.0, 1.0]))[0]
    shadows.append((vertices[:, :2], 0.5 * lit, 0.3 * float(np.ptp(vertices[:, :2], 0).min()) + 0.01))  # contact
    lo = np.min([xy.min(0) - 3 * s for xy, _, s in shadows], 0)
    hi = np.max([xy.max(0) + 3 * s for xy, _, s in shadows], 0)
    size = np.ceil((hi - lo) / res).astype(int) + 1
    loss = np.zeros((size[1], size[0], 3), np.float32)
    low = height[faces].max(1) < 0.01  # faces touching the floor make the contact footprint
    for k, (xy, blocked, sigma) in enumerate(shadows):
        mask = np.zeros(loss.shape[:2], np.uint8)
        tris = np.round((xy[faces[low] if k == len(shadows) - 1 else faces] - lo) / res * 16).astype(np.int32)
        for tri in tris:
            cv2.fillConvexPoly(mask, tri, 255, cv2.LINE_8, 4)
        mask = cv2.GaussianBlur(mask.astype(np.float32) / 255, (0, 0), sigma / res)
        loss += mask[..., None] * blocked.astype(np.float32)
    return loss, lo, res


@dataclass
class _Room:
    """Floor and four walls around the object, drawn flat-shaded (fast) with lighting applied on the CPU:
    baked into the wall textures, per pixel on the floor (point-light falloff, shadows, contact occlusion)."""

    meshes: list[pyrender.Mesh]
    floor_z: float
    half: float
    lights: list[_Light]
    floor_light: np.ndarray  # (3,) ambient + directional irradiance of the unshadowed floor
    loss: np.ndarray | None
    loss_origin: np.ndarray
    loss_res: float

    def shade_floor(self, image: np.ndarray, T_cam_obj: np.ndarray, K: np.ndarray) -> None:
        """Multiply the floor pixels of a flat-shaded view (float32 RGB, in place) by their lighting.

        The lighting is smooth, so it is computed at half resolution and interpolated."""
        h, w = (image.shape[0] + 1) // 2, (image.shape[1] + 1) // 2
        K_half = np.diag([0.5, 0.5, 1.0]) @ K + np.array([[0, 0, -0.25], [0, 0, -0.25], [0, 0, 0]])
        rays = _pixel_grid(w, h) @ (np.linalg.inv(K_half).T @ T_cam_obj[:3, :3]).astype(np.float32)
        center = inverse(T_cam_obj)[:3, 3].astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (self.floor_z - center[2]) / rays[..., 2]
            hit = center + s[..., None] * rays
        floor = (s > 0) & (np.abs(hit[..., 0]) < self.half) & (np.abs(hit[..., 1]) < self.half)
        hit[~floor] = 0
        point_lights = [light for light in self.lights if light.position is not None]
        light = self.floor_light + _irradiance(point_lights, hit, np.array([0.0, 0.0, 1.0]))
        if self.loss is not None:
            grid = (hit[..., :2] - self.loss_origin) / self.loss_res
            grid[~floor] = -1
            light -= cv2.remap(self.loss, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderValue=0)
        factor = np.where(floor[..., None], np.clip(light, 0.02, None) ** np.float32(1 / 2.2), np.float32(1))
        image *= cv2.resize(factor, image.shape[1::-1], interpolation=cv2.INTER_LINEAR)


@lru_cache(maxsize=4)
def _pixel_grid(w: int, h: int) -> np.ndarray:
    """(h, w, 3) homogeneous pixel coordinates (x, y, 1), float32."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return np.stack([u, v, np.ones_like(u)], -1)


def _make_room(
    scene: pyrender.Scene,
    rng: np.random.Generator,
    obj: SyntheticObject,
    ambient: np.ndarray,
    lights: list[_Light],
    config: BackgroundConfig,
    shadows: bool,
) -> _Room:
    """Add a random room (hidden) to the scene."""
    half = rng.uniform(*config.room_half_size)
    height = rng.uniform(2.0, 3.0)
    floor_z = obj.floor_z
    up = np.array([0.0, 0.0, 1.0])
    directional = [light for light in lights if light.direction is not None]
    quads = [_quad(np.array([-half, -half, floor_z]), np.array([2 * half, 0, 0]), np.array([0, 2 * half, 0]))]
    for k in range(4):  # the wall at x = +half, turned by k quarter turns, facing inwards
        c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        quads.append(_quad(Rz @ [half, half, floor_z], Rz @ [0, -2 * half, 0], height * up))
    meshes = []
    for k, part in enumerate(quads):
        side = 1024 if k == 0 else 512  # the walls are far
        if rng.random() < config.photo_prob:
            image = _photo_texture(rng, side, side, surfaces=k == 0 or rng.random() < 0.5)
        else:
            image = _procedural_texture(rng, side, side, shapes=k > 0)  # calm floors, walls with posters
        if k > 0:  # walls: bake the light at the wall centre
            center = part.vertices.mean(0, keepdims=True)
            light = ambient + _irradiance(lights, center, part.normals[0])[0]
            image = np.clip(image * light.astype(np.float32) ** (1 / 2.2), 0, 255)
        density = config.floor_texels_per_metre * (1.0 if k == 0 else 0.5)
        uv = part.uv * np.array(part.extent) * density / side
        image = image.astype(np.uint8)
        mesh = _pyrender_mesh(part.vertices, part.normals, part.faces, uv, image, 1.0, pyrender.GLTF.MIRRORED_REPEAT)
        mesh.is_visible = False
        scene.add(mesh)
        meshes.append(mesh)
    floor_light = ambient + _irradiance(directional, np.zeros((1, 3)), up)[0]
    loss, origin, res = _floor_loss(obj, lights, ambient, rng) if shadows else (None, np.zeros(2), 1.0)
    return _Room(meshes, floor_z, half, lights, floor_light.astype(np.float32), loss, origin.astype(np.float32), res)


def mask_box(mask: np.ndarray) -> np.ndarray:
    """Tight box [x0, y0, x1, y1] of a mask in pixel-edge coordinates (pixel i spans i-0.5..i+0.5); NaN if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.full(4, np.nan)
    return np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])


def render_sequence(
    out_dir: Path | str,
    obj: SyntheticObject,
    poses: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int] = (640, 480),
    background: BackgroundConfig = BackgroundConfig(),
    lighting: LightingConfig = LightingConfig(),
    sensor: SensorConfig = SensorConfig(),
    seed: int = 0,
) -> PosedSequence:
    """Render `obj` at object-to-camera `poses` with intrinsics K ((3, 3) or (N, 3, 3)) into a scan.

    Writes out_dir/images/NNNNNN.png, the masks of the object's pixels out_dir/masks/NNNNNN.png, the mesh
    as out_dir/mesh/model.obj (+ material and texture) and scan.json, whose 2D boxes are the tight boxes
    of the masks; returns read_scan(out_dir). The object is PBR-shaded by pyrender under random lights
    and composited (anti-aliased) over the background; its mask is the pixels whose centre it covers.
    """
    if background.kind not in ("room", "image"):
        raise ValueError(f"unknown background kind {background.kind!r}")
    out_dir = Path(out_dir)
    poses = np.asarray(poses, float)
    Ks = np.broadcast_to(np.asarray(K, float), (len(poses), 3, 3)).copy()
    width, height = image_size
    scene_rng, frame_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    for sub in ("images", "masks", "mesh"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)

    ambient, lights = _random_lights(scene_rng, lighting, np.array([0.0, 0.0, obj.floor_z]))
    scene, obj_node, camera = _object_scene(obj, ambient, lights, scene_rng.uniform(*lighting.roughness))
    room = _make_room(scene, scene_rng, obj, ambient, lights, background, lighting.shadows) if background.kind == "room" else None

    names, boxes = [], []
    renderer = pyrender.OffscreenRenderer(width, height)
    try:
        for i, (T, K_i) in enumerate(zip(poses, Ks)):
            camera.camera = _pyrender_camera(K_i)
            scene.set_pose(camera, inverse(T) @ _GL_FROM_CV)
            color = renderer.render(scene, pyrender.RenderFlags.RGBA)[0].astype(np.float32)
            # single-sample pass: exactly the pixels whose centre the object covers
            mask = renderer.render(scene, pyrender.RenderFlags.SEG, {obj_node: (255, 255, 255)})[0][..., 0] > 127
            if room is not None:  # second pass: the room alone, flat-shaded, then lit on the CPU
                for mesh in [obj_node.mesh, *room.meshes]:
                    mesh.is_visible = not mesh.is_visible
                back = renderer.render(scene, pyrender.RenderFlags.FLAT)[0].astype(np.float32)
                for mesh in [obj_node.mesh, *room.meshes]:
                    mesh.is_visible = not mesh.is_visible
                room.shade_floor(back, T, K_i)
            else:
                back = make_texture(frame_rng, height, width, background.photo_prob, text=frame_rng.random() < 0.3)
            image = color[..., :3] + back * (1 - color[..., 3:] / 255)  # colour is premultiplied by coverage
            sigma = frame_rng.uniform(*sensor.blur_sigma)
            if sigma > 0.05:
                image = cv2.GaussianBlur(image, (0, 0), sigma)
            if sensor.noise_std > 0:
                image += frame_rng.standard_normal(image.shape, np.float32) * sensor.noise_std
            name = f"{i:06d}.png"
            image = np.clip(image + 0.5, 0, 255).astype(np.uint8)
            cv2.imwrite(str(out_dir / "images" / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(out_dir / "masks" / name), mask.astype(np.uint8) * 255)
            names.append(f"images/{name}")
            boxes.append(mask_box(mask))
    finally:
        renderer.delete()

    write_obj(obj.mesh, out_dir / "mesh" / "model.obj")
    boxes = np.stack(boxes)
    write_scan_manifest(out_dir, obj.name, obj.box, names, Ks, poses, boxes, mesh="mesh/model.obj", diameter=obj.diameter)
    return read_scan(out_dir)


def render_depth(obj: SyntheticObject, poses: np.ndarray, K: np.ndarray, image_size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """(N, H, W) float32 depth (metres along the optical axis) of the object alone at `poses`; 0 off the object.

    Used for visibility: a 3D point is seen by a view when its depth matches the rendered surface.
    """
    poses = np.asarray(poses, float)
    Ks = np.broadcast_to(np.asarray(K, float), (len(poses), 3, 3))
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=np.ones(3))
    mesh = obj.mesh
    image = np.asarray(mesh.visual.material.image.convert("RGB"))
    scene.add(_pyrender_mesh(mesh.vertices, mesh.vertex_normals, mesh.faces, mesh.visual.uv, image, 0.5))
    camera = scene.add(_pyrender_camera(np.eye(3)))
    renderer = pyrender.OffscreenRenderer(*image_size)
    try:
        depths = []
        for T, K_i in zip(poses, Ks):
            camera.camera = _pyrender_camera(K_i)
            scene.set_pose(camera, inverse(T) @ _GL_FROM_CV)
            depths.append(renderer.render(scene, pyrender.RenderFlags.DEPTH_ONLY).astype(np.float32))
    finally:
        renderer.delete()
    return np.stack(depths)


def write_obj(mesh: trimesh.Trimesh, path: Path) -> None:
    """Write a textured mesh as OBJ + MTL + PNG texture (faster than trimesh's PNG encoding)."""
    path = Path(path)
    texture = path.with_suffix(".png")
    image = np.asarray(mesh.visual.material.image.convert("RGB"))
    cv2.imwrite(str(texture), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    path.with_suffix(".mtl").write_text(f"newmtl texture\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture.name}\n")
    f = mesh.faces + 1
    lines = [f"mtllib {path.with_suffix('.mtl').name}", "usemtl texture"]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.7g} {v:.7g}" for u, v in mesh.visual.uv]
    lines += [f"vn {x:.5g} {y:.5g} {z:.5g}" for x, y, z in mesh.vertex_normals]
    lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def load_mask(seq: PosedSequence, i: int) -> np.ndarray:
    """Boolean object mask of frame i of a sequence written by render_sequence."""
    path = seq.image_paths[i].parent.parent / "masks" / seq.image_paths[i].name
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise DataError(f"{path}: mask is missing or unreadable")
    return mask > 127


def render_demo(
    out_root: Path | str, seed: int = 0, n_scan: int = 60, n_query: int = 30, kind: str = "box"
) -> tuple[Path, Path]:
    """Render a scan (out_root/scan) and a separate test sequence (out_root/query) of one textured object.

    The scan circles the object twice (elevations 20 and 50 deg); the query flies a wavy orbit between
    them with another radius, azimuth phase and roll, in another room under other lights.
    """
    out_root = Path(out_root)
    obj = make_object(kind, seed)
    K = camera_matrix((640, 480), 60.0)
    reach = max(0.3, 1.9 * obj.diameter)
    scan = orbit_poses(n_scan, reach, (20, 50), rings=2, roll_deg=3, look_jitter=0.01, seed=seed)
    query = orbit_poses(
        n_query, (0.9 * reach, 1.15 * reach), (25, 45), rings=1, waves=2, azimuth_offset_deg=97.0,
        elevation_jitter_deg=4, roll_deg=15, look_jitter=0.02, seed=seed + 1,
    )
    render_sequence(out_root / "scan", obj, scan, K, seed=2 * seed)
    render_sequence(out_root / "query", obj, query, K, seed=2 * seed + 1)
    return out_root / "scan", out_root / "query"
