"""Synthetic scans: textured objects rendered offscreen with pyrender (EGL) under random scenes and lights.

Everything is deterministic from a seed and needs nothing from the network: photo textures come from
images shipped inside installed packages (scikit-image's and matplotlib's sample data), the rest is
procedural (multi-scale noise, colour blobs, shapes and text drawn with OpenCV).

Object frame: metres, z up, mesh centred on its bounding-box centre; the object rests on the plane
z = mesh minimum (the floor of the "room" background). Poses are object-to-camera in OpenCV axes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import cv2
import numpy as np
import trimesh

from onepose.core.geometry import inverse
from onepose.core.scan import BoardSpec
from onepose.core.sequence import DataError, PosedSequence
from onepose.readers.scan import read_scan, write_scan_manifest
from onepose.synthetic.cameras import camera_matrix, orbit_poses
from onepose.synthetic.meshes import SyntheticObject, make_object, quad_part
from onepose.synthetic.textures import make_texture, photo_texture, procedural_texture

if TYPE_CHECKING:
    import pyrender

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@cache
def _pyrender() -> ModuleType:
    """pyrender, imported on first render: OpenGL reads its platform at import, headless EGL unless the caller
    chose another (importing this module changes nothing)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    return pyrender


@dataclass(frozen=True)
class FloorBoard:
    """A printed ChArUco board lying on the room's floor (for metric scale), with a white paper margin."""

    spec: BoardSpec
    centre: tuple[float, float]  # object frame x, y, metres
    yaw_deg: float = 0.0
    margin_squares: float = 0.5


@dataclass(frozen=True)
class BackgroundConfig:
    """kind "room": textured floor (the object rests on it, with its shadows) and walls, consistent in 3D.
    kind "image": a fresh photo or procedural image composited behind the object in every frame.
    kind "still": one photo behind every frame, as seen by a camera that does not move; drawn from
    `still_seed` when given (a scan and a video taken by one camera share it), else from the scene's seed."""

    kind: str = "room"
    still_seed: int | None = None
    room_half_size: tuple[float, float] = (1.5, 2.5)  # metres from the object to each wall
    floor_texels_per_metre: float = 800.0
    photo_prob: float = 0.6
    floor_board: FloorBoard | None = None  # room only


@dataclass(frozen=True)
class LightingConfig:
    """Random lights fixed in the object frame for a whole sequence."""

    ambient: tuple[float, float] = (0.15, 0.4)  # share of the floor irradiance that is ambient
    directional: tuple[int, int] = (1, 2)  # inclusive range of counts
    directional_elevation_deg: tuple[float, float] = (30.0, 80.0)
    point: tuple[int, int] = (0, 2)
    exposure: tuple[float, float] = (
        0.8,
        1.3,
    )  # irradiance of the floor under the object; 1 shows textures as they are
    shadows: bool = True  # object shadows and contact occlusion on the floor
    # lights fixed to the camera as placed for the first frame, instead of to the object: with a still
    # camera, room lights, and a moving object's shading changes as it turns
    follow_camera: bool = False
    roughness: tuple[float, float] = (0.35, 0.85)  # of the object's material: lower gives sharper highlights


@dataclass(frozen=True)
class SensorConfig:
    """Per-frame image degradations (0 disables)."""

    blur_sigma: tuple[float, float] = (0.0, 0.7)  # Gaussian blur sigma range, pixels
    noise_std: float = 2.0  # Gaussian pixel noise, 0-255 units


@dataclass(frozen=True)
class _Light:
    """Directional (direction: unit vector towards the light) or point (position) light;
    radiance in pyrender units."""

    radiance: np.ndarray  # (3,) linear RGB
    direction: np.ndarray | None = None
    position: np.ndarray | None = None


def _irradiance(lights: list[_Light], points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(..., 3) diffuse irradiance (pyrender's Lambert term, no shadows) at points (..., 3)
    sharing a normal."""
    out = np.zeros(points.shape, np.float32)
    for light in lights:
        if light.direction is not None:
            out += np.float32(max(0.0, float(normal @ light.direction)) / np.pi) * light.radiance.astype(
                np.float32
            )
        else:
            d = light.position.astype(np.float32) - points
            dist = np.sqrt(np.einsum("...i,...i->...", d, d))
            cos_over_d2 = np.clip(d @ normal.astype(np.float32), 0, None) / dist**3
            out += cos_over_d2[..., None] * (light.radiance / np.pi).astype(np.float32)
    return out


def _random_lights(
    rng: np.random.Generator, config: LightingConfig, floor: np.ndarray
) -> tuple[np.ndarray, list[_Light]]:
    """Ambient colour and lights scaled so that the floor point `floor` receives the drawn exposure."""

    def tint() -> np.ndarray:  # warm to cool white of random relative strength
        t = rng.uniform(-1, 1)
        return (
            np.array([1 + 0.12 * t, 1.0, 1 - 0.12 * t]) * rng.uniform(0.95, 1.05, 3) * rng.uniform(0.3, 1.0)
        )

    lights = []
    for _ in range(rng.integers(config.directional[0], config.directional[1] + 1)):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*config.directional_elevation_deg))
        lights.append(
            _Light(tint(), direction=np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
        )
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
    mirrored: bool = False,
) -> pyrender.Mesh:
    """Opaque textured PBR mesh (RGB uint8 texture)."""
    pyrender = _pyrender()
    wrap = pyrender.GLTF.MIRRORED_REPEAT if mirrored else pyrender.GLTF.REPEAT
    if image.shape[1] * 3 % 4:  # OpenGL unpacks texture rows 4-byte aligned: pad RGB rows by going RGBA
        image = np.concatenate([image, np.full(image.shape[:2] + (1,), 255, np.uint8)], -1)
    channels = "RGBA" if image.shape[2] == 4 else "RGB"
    texture = pyrender.Texture(
        source=image, source_channels=channels, sampler=pyrender.Sampler(wrapS=wrap, wrapT=wrap)
    )
    material = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=roughness, alphaMode="OPAQUE"
    )
    primitive = pyrender.Primitive(
        positions=vertices, normals=normals, texcoord_0=uv, indices=faces, material=material
    )
    mesh = pyrender.Mesh([primitive])
    mesh._bounds = primitive.bounds  # pyrender 0.1.45 computes Mesh.bounds with np.infty, gone in NumPy 2
    return mesh


def _pyrender_camera(K: np.ndarray) -> pyrender.IntrinsicsCamera:
    # pyrender puts pixel centres at half-integers, OpenCV at integers
    pyrender = _pyrender()
    return pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.01, zfar=50.0)


def _object_scene(
    obj: SyntheticObject, ambient: np.ndarray, lights: list[_Light], roughness: float
) -> tuple[pyrender.Scene, pyrender.Node, pyrender.Node]:
    """Scene (transparent background) with the object and its lights; returns it, the object node,
    the camera node."""
    pyrender = _pyrender()
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=ambient)
    mesh = obj.mesh
    image = np.asarray(mesh.visual.material.image.convert("RGB"))
    obj_node = scene.add(
        _pyrender_mesh(mesh.vertices, mesh.vertex_normals, mesh.faces, mesh.visual.uv, image, roughness)
    )
    for k, light in enumerate(lights):
        strength = float(light.radiance.max())
        if light.direction is not None:
            source = pyrender.DirectionalLight(color=light.radiance / strength, intensity=strength)
            scene.add_node(
                _light_node_type()(k, light=source, matrix=_light_pose(light.direction, np.zeros(3)))
            )
        else:
            source = pyrender.PointLight(color=light.radiance / strength, intensity=strength)
            scene.add_node(
                _light_node_type()(k, light=source, matrix=_light_pose(light.position, np.zeros(3)))
            )
    return scene, obj_node, scene.add(_pyrender_camera(np.eye(3)))


@cache
def _light_node_type() -> type:
    class LightNode(_pyrender().Node):
        """pyrender sums the lights in the order of a set; hashing by index makes that order, and so the
        floating-point rounding of the image, the same in every run."""

        def __init__(self, index: int, **kwargs):
            super().__init__(**kwargs)
            self._index = index

        def __hash__(self) -> int:
            return self._index

    return LightNode


def _floor_loss(
    obj: SyntheticObject,
    lights: list[_Light],
    ambient: np.ndarray,
    rng: np.random.Generator,
    res: float = 0.002,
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
    shadows.append(
        (vertices[:, :2], 0.5 * lit, 0.3 * float(np.ptp(vertices[:, :2], 0).min()) + 0.01)
    )  # contact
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
    quads = [
        quad_part(np.array([-half, -half, floor_z]), np.array([2 * half, 0, 0]), np.array([0, 2 * half, 0]))
    ]
    for k in range(4):  # the wall at x = +half, turned by k quarter turns, facing inwards
        c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        quads.append(quad_part(Rz @ [half, half, floor_z], Rz @ [0, -2 * half, 0], height * up))
    meshes = []
    for k, part in enumerate(quads):
        side = 1024 if k == 0 else 512  # the walls are far
        if rng.random() < config.photo_prob:
            image = photo_texture(rng, side, side, surfaces=k == 0 or rng.random() < 0.5)
        else:
            image = procedural_texture(rng, side, side, shapes=k > 0)  # calm floors, walls with posters
        if k > 0:  # walls: bake the light at the wall centre
            center = part.vertices.mean(0, keepdims=True)
            light = ambient + _irradiance(lights, center, part.normals[0])[0]
            image = np.clip(image * light.astype(np.float32) ** (1 / 2.2), 0, 255)
        density = config.floor_texels_per_metre * (1.0 if k == 0 else 0.5)
        uv = part.uv * np.array(part.extent) * density / side
        image = image.astype(np.uint8)
        mesh = _pyrender_mesh(part.vertices, part.normals, part.faces, uv, image, 1.0, mirrored=True)
        mesh.is_visible = False
        scene.add(mesh)
        meshes.append(mesh)
    if config.floor_board is not None:
        meshes.append(_board_mesh(config.floor_board, floor_z))
        scene.add(meshes[-1])
    floor_light = ambient + _irradiance(directional, np.zeros((1, 3)), up)[0]
    loss, origin, res = _floor_loss(obj, lights, ambient, rng) if shadows else (None, np.zeros(2), 1.0)
    return _Room(
        meshes, floor_z, half, lights, floor_light.astype(np.float32), loss, origin.astype(np.float32), res
    )


def _board_mesh(board: FloorBoard, floor_z: float, texels_per_square: int = 64) -> pyrender.Mesh:
    """The board as a (hidden) textured quad just above the floor, lit with the floor."""
    spec = board.spec
    margin = board.margin_squares * spec.square_length_m
    size = np.array([spec.squares_x, spec.squares_y]) * spec.square_length_m + 2 * margin
    pixels = np.round(size / spec.square_length_m * texels_per_square).astype(int)
    inner = np.array([spec.squares_x, spec.squares_y]) * texels_per_square
    image = spec.board().generateImage(tuple(int(v) for v in inner))
    pad = (pixels - inner) // 2
    image = cv2.copyMakeBorder(image, pad[1], pad[1], pad[0], pad[0], cv2.BORDER_CONSTANT, value=255)
    yaw = np.radians(board.yaw_deg)
    a = size[0] * np.array([np.cos(yaw), np.sin(yaw), 0.0])  # along the board's x (its image columns)
    b = size[1] * np.array([np.sin(yaw), -np.cos(yaw), 0.0])  # along its image rows, so that it faces up
    origin = np.array([*board.centre, floor_z + 2e-4]) - (a + b) / 2
    part = quad_part(origin, a, b)
    part_normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    faces = part.faces if np.cross(a, b)[2] > 0 else part.faces[:, ::-1]
    uv = np.column_stack([part.uv[:, 0], 1 - part.uv[:, 1]])  # texture v = 0 is the image's bottom
    rgb = np.repeat(image[..., None], 3, -1)
    mesh = _pyrender_mesh(part.vertices, part_normals, faces, uv, rgb, 1.0)
    mesh.is_visible = False
    return mesh


def mask_box(mask: np.ndarray) -> np.ndarray:
    """Tight box [x0, y0, x1, y1] of a mask in pixel-edge coordinates (pixel i spans i-0.5..i+0.5);
    NaN if empty."""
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
    pyrender = _pyrender()
    if lighting.follow_camera and background.kind == "room":
        raise ValueError("lights that follow the camera would light the room's baked floor wrongly")
    if background.kind not in ("room", "image", "still"):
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
    light_poses = {node: node.matrix.copy() for node in scene.light_nodes}
    room = (
        _make_room(scene, scene_rng, obj, ambient, lights, background, lighting.shadows)
        if background.kind == "room"
        else None
    )

    still = (
        make_texture(
            scene_rng if background.still_seed is None else np.random.default_rng(background.still_seed),
            height,
            width,
            photo_prob=1.0,
            text=False,
        ).astype(np.float32)
        if background.kind == "still"
        else None
    )
    names, boxes = [], []
    renderer = pyrender.OffscreenRenderer(width, height)
    try:
        for i, (T, K_i) in enumerate(zip(poses, Ks, strict=True)):
            camera.camera = _pyrender_camera(K_i)
            scene.set_pose(camera, inverse(T) @ _GL_FROM_CV)
            if lighting.follow_camera:
                for node, pose in light_poses.items():
                    scene.set_pose(node, inverse(T) @ poses[0] @ pose)
            color = renderer.render(scene, pyrender.RenderFlags.RGBA)[0].astype(np.float32)
            # single-sample pass: exactly the pixels whose centre the object covers
            mask = (
                renderer.render(scene, pyrender.RenderFlags.SEG, {obj_node: (255, 255, 255)})[0][..., 0] > 127
            )
            if room is not None:  # second pass: the room alone, flat-shaded, then lit on the CPU
                for mesh in [obj_node.mesh, *room.meshes]:
                    mesh.is_visible = not mesh.is_visible
                back = renderer.render(scene, pyrender.RenderFlags.FLAT)[0].astype(np.float32)
                for mesh in [obj_node.mesh, *room.meshes]:
                    mesh.is_visible = not mesh.is_visible
                room.shade_floor(back, T, K_i)
            elif still is not None:
                back = still
            else:
                back = make_texture(
                    frame_rng, height, width, background.photo_prob, text=frame_rng.random() < 0.3
                )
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
    write_scan_manifest(
        out_dir, obj.name, obj.box, names, Ks, poses, boxes, mesh="mesh/model.obj", diameter=obj.diameter
    )
    return read_scan(out_dir)


def render_depth(
    obj: SyntheticObject, poses: np.ndarray, K: np.ndarray, image_size: tuple[int, int] = (640, 480)
) -> np.ndarray:
    """(N, H, W) float32 depth (metres along the optical axis) of the object alone at `poses`;
    0 off the object.

    Used for visibility: a 3D point is seen by a view when its depth matches the rendered surface.
    """
    pyrender = _pyrender()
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
        for T, K_i in zip(poses, Ks, strict=True):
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
    path.with_suffix(".mtl").write_text(
        f"newmtl texture\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture.name}\n"
    )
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
        n_query,
        (0.9 * reach, 1.15 * reach),
        (25, 45),
        rings=1,
        waves=2,
        azimuth_offset_deg=97.0,
        elevation_jitter_deg=4,
        roll_deg=15,
        look_jitter=0.02,
        seed=seed + 1,
    )
    render_sequence(out_root / "scan", obj, scan, K, seed=2 * seed)
    render_sequence(out_root / "query", obj, query, K, seed=2 * seed + 1)
    return out_root / "scan", out_root / "query"
