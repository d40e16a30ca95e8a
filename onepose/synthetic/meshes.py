"""Synthetic objects: procedural textured meshes (boxes, cylinders, bottles, composites)
and the shared YCB meshes.

Object frame: metres, z up, mesh centred on its bounding-box centre;
the object rests on the plane z = mesh minimum."""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from onepose.core.sequence import Box3D, DataError
from onepose.synthetic.textures import make_texture

PROCEDURAL_KINDS = ("box", "cylinder", "sphere", "capsule", "bottle", "composite")
YCB_MESH = "textured_simple_reoriented.obj"
BOX_PADDING = 0.005  # metres added on each side of the tight mesh box
TEXELS_PER_METRE = 2500.0
MAX_ATLAS_TEXELS = 2048 * 2048
MAX_TEXTURE_SIDE = 2048


def default_data_root() -> Path:
    """ONEPOSE_SHARED_DATA, else ../shared/data from the working directory
    (never relative to the installed code)."""
    env = os.environ.get("ONEPOSE_SHARED_DATA")
    return Path(env) if env else Path("..", "shared", "data")


@dataclass
class MeshPart:
    """One UV-mapped surface patch: local uv in [0, 1]^2, physical size of the uv square (metres)."""

    vertices: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3), counter-clockwise seen from outside
    uv: np.ndarray  # (V, 2)
    extent: tuple[float, float]  # (width along u, height along v), metres

    def transformed(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> MeshPart:
        extent = (scale * self.extent[0], scale * self.extent[1])
        return MeshPart(scale * self.vertices @ R.T + t, self.normals @ R.T, self.faces, self.uv, extent)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of a (nu+1) x (nv+1) vertex grid indexed i * (nv+1) + j;
    normal = d/du x d/dv."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + nv + 1, a + nv + 2, a + 1
    return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])


def quad_part(origin: np.ndarray, a: np.ndarray, b: np.ndarray) -> MeshPart:
    """Rectangle origin + s*a + t*b, facing a x b."""
    uv = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], np.float64)
    vertices = origin + uv[:, :1] * a + uv[:, 1:] * b
    normal = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
    return MeshPart(
        vertices,
        np.tile(normal, (4, 1)),
        _grid_faces(1, 1),
        uv,
        (float(np.linalg.norm(a)), float(np.linalg.norm(b))),
    )


def _box_parts(size: np.ndarray) -> list[MeshPart]:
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
            parts.append(quad_part(n * half[axis] - (a + b) / 2, a, b))
    return parts


def _revolution_part(r: np.ndarray, z: np.ndarray, segments: int = 72) -> MeshPart:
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
    return MeshPart(
        vertices, normals, _grid_faces(segments, len(r) - 1), uv, (2 * np.pi * float(r.max()), float(arc[-1]))
    )


def _disc_part(radius: float, z: float, up: bool, segments: int = 72) -> MeshPart:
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
    return MeshPart(vertices, normals, faces, uv, (2 * radius, 2 * radius))


def _cylinder_parts(radius: float, height: float) -> list[MeshPart]:
    z = np.array([-height / 2, height / 2])
    return [
        _revolution_part(np.array([radius, radius]), z),
        _disc_part(radius, height / 2, True),
        _disc_part(radius, -height / 2, False),
    ]


def _sphere_parts(radius: float) -> list[MeshPart]:
    phi = np.linspace(0, np.pi, 37)
    return [_revolution_part(radius * np.sin(phi), -radius * np.cos(phi))]


def _capsule_parts(radius: float, length: float) -> list[MeshPart]:
    """Capsule along z with total length `length` (>= 2 * radius)."""
    phi = np.linspace(0, np.pi / 2, 13)
    half = max(length / 2 - radius, 0.0)
    r = np.concatenate([radius * np.sin(phi), radius * np.cos(phi)])
    z = np.concatenate([-half - radius * np.cos(phi), half + radius * np.sin(phi)])
    return [_revolution_part(r, z)]


def _bottle_parts(rng: np.random.Generator, height: float, max_radius: float) -> list[MeshPart]:
    """Smooth random profile of revolution with flat bottom and top."""
    knots = np.linspace(0, 1, 6)
    radii = max_radius * rng.uniform(0.35, 1.0, 6)
    radii[0] = max(radii[0], 0.7 * max_radius)  # stable base
    t = np.linspace(0, 1, 40)
    r = np.interp(t, knots, radii)
    r = np.convolve(np.pad(r, 3, mode="edge"), np.ones(7) / 7, mode="valid")
    z = (t - 0.5) * height
    return [
        _revolution_part(r, z),
        _disc_part(float(r[-1]), height / 2, True),
        _disc_part(float(r[0]), -height / 2, False),
    ]


def _primitive_parts(
    rng: np.random.Generator, kind: str, lo: float = 0.08, hi: float = 0.30, yaw: bool = False
) -> list[MeshPart]:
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


def _composite_parts(rng: np.random.Generator) -> list[MeshPart]:
    """2-4 overlapping primitives, scaled so that the whole fits in 8-30 cm."""
    parts = _primitive_parts(rng, str(rng.choice(["box", "cylinder"])), 0.08, 0.2)
    for _ in range(int(rng.integers(1, 4))):
        # centre the new primitive on a surface point of the others, so that they overlap
        vertices = np.concatenate([p.vertices for p in parts])
        candidates = vertices[rng.integers(len(vertices), size=8)]
        anchor = candidates[np.argmax(candidates[:, 2])] if rng.random() < 0.5 else candidates[0]
        new = _primitive_parts(
            rng, str(rng.choice(["box", "cylinder", "sphere", "capsule"])), 0.04, 0.14, yaw=True
        )
        nlo, nhi = _bounds(new)
        parts += [p.transformed(np.eye(3), anchor - (nlo + nhi) / 2) for p in new]
    lo, hi = _bounds(parts)
    scale = rng.uniform(0.1, 0.3) / float((hi - lo).max())
    return [p.transformed(np.eye(3), -scale * (lo + hi) / 2, scale) for p in parts]


def _bounds(parts: list[MeshPart]) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.concatenate([p.vertices for p in parts])
    return vertices.min(0), vertices.max(0)


def _pack(sizes: list[tuple[int, int]], pad: int) -> tuple[list[tuple[int, int]], tuple[int, int]]:
    """Shelf-pack (w, h) rectangles (each grown by pad on all sides);
    returns top-left corners and atlas (w, h)."""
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
    rng: np.random.Generator, parts: list[MeshPart], photo_prob: float = 0.5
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
    for part, (w, h), (x, y) in zip(parts, sizes, corners, strict=True):
        tile = make_texture(rng, h, w, photo_prob)
        atlas[y - pad : y + h + pad, x - pad : x + w + pad] = cv2.copyMakeBorder(
            tile, pad, pad, pad, pad, cv2.BORDER_REPLICATE
        )
        # uv (0, 0) is the tile's bottom-left texel corner; image rows grow downwards, texture v upwards
        uvs.append(np.stack([(x + part.uv[:, 0] * w) / aw, 1 - (y + (1 - part.uv[:, 1]) * h) / ah], -1))
        faces.append(part.faces + offset)
        offset += len(part.vertices)
    vertices, normals = (
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.normals for p in parts]),
    )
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
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    uv: np.ndarray,
    image: Image.Image,
) -> SyntheticObject:
    """Object with its mesh centred on its bounding box."""
    lo, hi = vertices.min(0), vertices.max(0)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    mesh = trimesh.Trimesh(
        vertices - (lo + hi) / 2, faces, vertex_normals=normals, visual=visual, process=False
    )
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
