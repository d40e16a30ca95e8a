import numpy as np
import pytest

from onepose.core.bundle import (
    BUNDLE_VERSION,
    BundleError,
    bundle_from_bytes,
    bundle_to_bytes,
    load_bundle,
    save_bundle,
)
from tests.helpers.bundles import make_bundle


def test_round_trip(tmp_path):
    bundle = make_bundle()
    path = save_bundle(bundle, tmp_path / "b.safetensors")
    loaded = load_bundle(path)
    for name in (
        "points3d",
        "track_offsets",
        "descriptors",
        "keypoint_point3d",
        "image_T_cam_obj",
        "box_max",
    ):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(bundle, name))
        assert getattr(loaded, name).dtype == getattr(bundle, name).dtype
    assert loaded.meta == bundle.meta
    assert loaded.feature_name == "xfeat" and loaded.num_images == 3


def test_flipped_byte_is_detected():
    data = bytearray(bundle_to_bytes(make_bundle()))
    data[-100] ^= 0xFF  # inside the array data, which safetensors itself does not check
    with pytest.raises(BundleError, match="checksum"):
        bundle_from_bytes(bytes(data))


@pytest.mark.parametrize("cut", [0, 5, 100, -1])
def test_truncated_bundle_is_rejected(cut):
    data = bundle_to_bytes(make_bundle())
    with pytest.raises(BundleError, match="corrupt or truncated|checksum"):
        bundle_from_bytes(data[: cut if cut >= 0 else len(data) - 1], "upload")


def test_wrong_version_and_format_are_rejected(monkeypatch):
    import onepose.core.bundle as module

    monkeypatch.setattr(module, "BUNDLE_VERSION", BUNDLE_VERSION + 1)
    data = bundle_to_bytes(make_bundle())
    monkeypatch.undo()
    with pytest.raises(BundleError, match=f"unsupported bundle version '{BUNDLE_VERSION + 1}'"):
        bundle_from_bytes(data)
    monkeypatch.setattr(module, "BUNDLE_FORMAT", "something-else")
    data = bundle_to_bytes(make_bundle())
    monkeypatch.undo()
    with pytest.raises(BundleError, match="not an onepose-bundle"):
        bundle_from_bytes(data)


def test_not_a_bundle(tmp_path):
    path = tmp_path / "x.safetensors"
    path.write_bytes(b"PK\x03\x04 definitely a zip, not a bundle")
    with pytest.raises(BundleError, match="x.safetensors"):
        load_bundle(path)
    with pytest.raises(BundleError, match="missing"):
        load_bundle(tmp_path / "absent.safetensors")


def test_no_pickle_in_format():
    data = bundle_to_bytes(make_bundle())
    assert b"\x80\x04" not in data[:16]  # no pickle protocol header
    assert data[8:9] == b"{"  # safetensors: JSON header after its length
