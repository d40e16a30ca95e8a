import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from onepose.core.geometry import camera_center, project, rotation_angle_deg
from onepose.core.sequence import DataError
from onepose.readers.scan import read_scan
from onepose.synthetic.cameras import camera_matrix, orbit_poses
from onepose.synthetic.meshes import PROCEDURAL_KINDS, list_object_kinds, make_object
from onepose.synthetic.render import (
    BackgroundConfig,
    SensorConfig,
    load_mask,
    mask_box,
    render_demo,
    render_sequence,
)

K = camera_matrix((640, 480), 60.0)
NO_DEGRADATION = SensorConfig(blur_sigma=(0.0, 0.0), noise_std=0.0)


@pytest.fixture(scope="module")
def box_scan(tmp_path_factory):
    obj = make_object("box", 1)
    poses = orbit_poses(4, 2 * obj.diameter, (20, 50), roll_deg=20, look_jitter=0.03, seed=0)
    seq = render_sequence(tmp_path_factory.mktemp("box") / "scan", obj, poses, K, seed=3)
    return obj, poses, seq


def _on_mask(mask: np.ndarray, K: np.ndarray, T: np.ndarray, vertices: np.ndarray) -> float:
    """Fraction of vertices projecting onto the mask (grown by a pixel for vertices on the silhouette)."""
    uv, depth = project(K, T, vertices)
    assert np.all(depth > 0)
    x, y = np.round(uv).astype(int).T
    return float(cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8))[y, x].mean())


def _pixel_centres(h: int, w: int) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs.ravel(), ys.ravel()], -1).astype(float)


def test_mask_is_the_projected_silhouette(box_scan):
    """A box's silhouette is the convex hull of its projected corners: pixel centres at integers."""
    obj, _, seq = box_scan
    pixels = _pixel_centres(480, 640)
    for i in range(len(seq)):
        mask = load_mask(seq, i)
        uv, _ = project(seq.K[i], seq.T_cam_obj[i], obj.mesh.vertices)
        hull = ConvexHull(uv).equations
        inside = np.all(pixels @ hull[:, :2].T + hull[:, 2] <= 0, 1).reshape(mask.shape)
        assert (inside & mask).sum() / (inside | mask).sum() > 0.995
        # half a pixel off would move the centroid by 0.5 px
        offset = np.array(np.nonzero(mask)).mean(1) - np.array(np.nonzero(inside)).mean(1)
        assert np.abs(offset).max() < 0.1


def test_scan_round_trip(box_scan):
    obj, poses, seq = box_scan
    again = read_scan(seq.image_paths[0].parents[1])
    assert len(again) == len(poses) == 4
    np.testing.assert_allclose(again.T_cam_obj, poses, atol=1e-12)
    np.testing.assert_allclose(again.K, np.broadcast_to(K, (4, 3, 3)))
    np.testing.assert_allclose(again.box.min, obj.box.min)
    assert again.diameter == pytest.approx(obj.diameter)
    assert np.all(again.box.contains(obj.mesh.vertices))
    for i in range(len(again)):
        assert again.load_image(i).shape == (480, 640, 3)
        np.testing.assert_allclose(again.boxes2d[i], mask_box(load_mask(again, i)))
    # the saved mesh is the rendered one: all its vertices project onto the object mask
    mesh = trimesh.load(again.mesh_path, force="mesh")
    np.testing.assert_allclose(mesh.bounds, obj.mesh.bounds, atol=1e-6)
    assert mesh.visual.uv is not None and mesh.visual.material.image is not None
    for i in range(len(again)):
        assert _on_mask(load_mask(again, i), again.K[i], again.T_cam_obj[i], mesh.vertices) == 1.0


def test_rendering_is_deterministic(tmp_path):
    obj = make_object("cylinder", 5)
    poses = orbit_poses(2, 0.6, (30, 30), rings=1, seed=1)
    a = render_sequence(tmp_path / "a", obj, poses, K, seed=7)
    b = render_sequence(tmp_path / "b", make_object("cylinder", 5), poses, K, seed=7)
    c = render_sequence(tmp_path / "c", obj, poses, K, seed=8)
    for i in range(2):
        assert a.image_paths[i].read_bytes() == b.image_paths[i].read_bytes()
        assert not np.array_equal(a.load_image(i), c.load_image(i))
    assert (tmp_path / "a" / "scan.json").read_text() == (tmp_path / "b" / "scan.json").read_text()


@pytest.mark.parametrize("kind", PROCEDURAL_KINDS)
def test_procedural_objects(kind):
    obj = make_object(kind, 2)
    mesh = obj.mesh
    extent = np.ptp(mesh.vertices, 0)
    assert 0.08 - 1e-9 <= extent.max() <= 0.30 + 1e-9
    np.testing.assert_allclose(mesh.bounds.mean(0), 0, atol=1e-9)
    assert np.all(obj.box.contains(mesh.vertices))
    assert mesh.volume > 0  # faces wound counter-clockwise seen from outside
    assert mesh.visual.uv.min() >= 0 and mesh.visual.uv.max() <= 1
    texture = np.asarray(mesh.visual.material.image)
    assert texture.std() > 20  # textured, not flat
    again = make_object(kind, 2)
    np.testing.assert_array_equal(again.mesh.vertices, mesh.vertices)
    np.testing.assert_array_equal(np.asarray(again.mesh.visual.material.image), texture)
    assert not np.array_equal(np.asarray(make_object(kind, 3).mesh.visual.material.image), texture)


def test_unknown_objects(tmp_path):
    with pytest.raises(ValueError, match="unknown object kind"):
        make_object("teapot", 0)
    with pytest.raises(DataError, match="YCB mesh not found"):
        make_object("ycb:YcbBanana", 0, data_root=tmp_path)
    assert list_object_kinds(tmp_path) == list(PROCEDURAL_KINDS)


def test_orbit_poses_look_at_the_object():
    poses = orbit_poses(24, 0.5, (20, 50), rings=2, seed=0)
    centres = np.stack([camera_center(T) for T in poses])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 0.5)
    elevation = np.degrees(np.arcsin(centres[:, 2] / 0.5))
    np.testing.assert_allclose(np.unique(elevation.round(6)), [20, 50])
    azimuth = np.sort(np.degrees(np.arctan2(centres[:, 1], centres[:, 0])) % 360)
    assert np.diff(np.concatenate([azimuth, azimuth[:1] + 360])).max() <= 15 + 1e-6  # a full turn
    uv, depth = project(K, poses[0], np.zeros((1, 3)))
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-6)
    assert depth[0] == pytest.approx(0.5)
    # image "up" stays up: the object's +z axis points to the top of the image
    top, _ = project(K, poses[0], np.array([[0, 0, 0.05]]))
    assert top[0, 1] < K[1, 2]


def test_demo_sequences(tmp_path):
    scan_dir, query_dir = render_demo(tmp_path, seed=0, n_scan=12, n_query=5)
    scan, query = read_scan(scan_dir), read_scan(query_dir)
    assert (len(scan), len(query)) == (12, 5)
    assert scan.mesh_path.is_file() and query.mesh_path.is_file()
    for T in query.T_cam_obj:
        nearest = min(
            (
                np.linalg.norm(camera_center(T) - camera_center(T_scan)),
                rotation_angle_deg(T[:3, :3], T_scan[:3, :3]),
            )
            for T_scan in scan.T_cam_obj
        )
        assert nearest[0] > 0.01 or nearest[1] > 2  # a new viewpoint...
        direction = camera_center(T) / np.linalg.norm(camera_center(T))
        assert 15 <= np.degrees(np.arcsin(direction[2])) <= 55  # ...within the scanned elevations
    assert not np.array_equal(scan.load_image(0), query.load_image(0))
    assert np.all(np.isfinite(scan.boxes2d)) and np.all(np.isfinite(query.boxes2d))


def test_image_background(tmp_path):
    obj = make_object("composite", 4)
    poses = orbit_poses(2, 0.6, (40, 40), rings=1, seed=2)
    seq = render_sequence(
        tmp_path, obj, poses, K, background=BackgroundConfig(kind="image"), sensor=NO_DEGRADATION
    )
    a, b = seq.load_image(0), seq.load_image(1)
    mask = load_mask(seq, 0) | load_mask(seq, 1)
    assert np.abs(a.astype(int) - b.astype(int))[~mask].mean() > 20  # a fresh background per frame
    with pytest.raises(ValueError, match="background"):
        render_sequence(tmp_path, obj, poses, K, background=BackgroundConfig(kind="sky"))


@pytest.mark.shared_data
@pytest.mark.parametrize("name", ["YcbBanana", "YcbScissors"])
def test_ycb_mesh_renders(shared_data, tmp_path, name):
    obj = make_object(f"ycb:{name}", data_root=shared_data)
    assert f"ycb:{name}" in list_object_kinds(shared_data)
    assert 0.1 < obj.diameter < 0.3
    poses = orbit_poses(2, 2 * obj.diameter, (35, 35), rings=1, seed=0)
    seq = render_sequence(tmp_path, obj, poses, K, sensor=NO_DEGRADATION)
    mesh = trimesh.load(seq.mesh_path, force="mesh")
    for i in range(len(seq)):
        mask = load_mask(seq, i)
        assert mask.sum() > 2000
        assert _on_mask(mask, seq.K[i], seq.T_cam_obj[i], mesh.vertices) > 0.999
        colours = seq.load_image(i)[mask].astype(float)
        assert colours.std(0).mean() > 10  # the photo texture shows
    if name == "YcbBanana":
        r, g, b = colours.mean(0)
        assert r > b + 30 and g > b + 30  # yellow
