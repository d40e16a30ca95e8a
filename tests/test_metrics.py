import numpy as np
import pytest

from onepose.core.sequence import DataError
from onepose.evaluation.metrics import (
    accuracy_curve,
    add_error,
    adds_error,
    cmdeg_success,
    load_model_points,
    percentiles,
    pose_errors,
    summarize,
)


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


IDENTITY = np.eye(3)


def pose(R=IDENTITY, t=(0, 0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


GT = pose(rot("x", 20) @ rot("y", -35), (0.1, -0.05, 0.8))


def ring(n: int = 3600, radius: float = 0.05) -> np.ndarray:
    """Points on a circle about z: symmetric under any rotation about z."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], 1)


def test_rotation_error_90_deg_about_z():
    t_err, R_err = pose_errors(pose(rot("z", 90)), pose())
    assert t_err == 0 and R_err == pytest.approx(90)


def test_rotation_error_is_relative_and_clipped():
    pred = GT.copy()
    pred[:3, :3] = GT[:3, :3] @ rot("y", 33)
    assert pose_errors(pred, GT)[1] == pytest.approx(33)
    assert pose_errors(GT, GT) == (0.0, 0.0)  # cosine can round above 1: clipped, not NaN
    assert pose_errors(pose(rot("x", 180)), pose())[1] == pytest.approx(180)


def test_translation_error_in_cm():
    pred = GT.copy()
    pred[:3, 3] += [0, 0.02, 0]
    assert pose_errors(pred, GT) == pytest.approx((2.0, 0.0))


def test_failed_prediction_has_nan_errors():
    assert np.isnan(pose_errors(None, GT)).all()
    assert np.isnan(pose_errors(np.full((4, 4), np.nan), GT)).all()


def test_cmdeg_threshold_is_strict():
    assert cmdeg_success(4.999, 4.999, 5)
    assert not cmdeg_success(5.0, 1.0, 5)
    assert not cmdeg_success(1.0, 5.0, 5)
    assert not cmdeg_success(None, None, 5) and not cmdeg_success(np.nan, 0.0, 5)
    np.testing.assert_array_equal(
        cmdeg_success([1, 2, None, 0.5], [1, 0.5, None, np.nan], 2), [True, False, False, False]
    )


def test_add_of_translation_offset_is_the_offset():
    points = np.random.default_rng(1).normal(size=(500, 3)) * 0.05
    pred = GT.copy()
    pred[:3, 3] += [0.003, 0.004, 0]
    assert add_error(pred, GT, points) == pytest.approx(0.005)
    assert adds_error(pred, GT, points) <= 0.005 + 1e-12
    assert np.isnan(add_error(None, GT, points)) and np.isnan(adds_error(None, GT, points))


def test_adds_of_symmetric_object_rotated_about_its_axis_is_zero():
    points = ring()
    pred = GT.copy()
    pred[:3, :3] = GT[:3, :3] @ rot("z", 47)
    assert add_error(pred, GT, points) > 0.03  # ADD sees a 47 deg rotation of a 5 cm ring
    assert adds_error(pred, GT, points) < 1e-4


def test_summarize_counts_failures_in_the_denominator():
    def offset(t_cm=0.0, R_deg=0.0):
        T = GT.copy()
        T[:3, :3] = GT[:3, :3] @ rot("z", R_deg)
        T[0, 3] += t_cm / 100
        return T

    records = [(offset(), GT), (offset(t_cm=2), GT), (None, GT), (offset(R_deg=4), GT)]
    points = ring(360)
    summary = summarize(records, diameter=0.1, points=points)
    assert summary["frames"] == 4 and summary["failures"] == 1
    m = summary["metrics"]
    assert (m["1cm1deg"], m["3cm3deg"], m["5cm5deg"]) == pytest.approx((0.25, 0.5, 0.75))
    # ADD < 1 cm: identity, 4 deg of a 5 cm ring (3.5 mm); not the 2 cm offset, not the failure
    assert m["add_0.1d"] == pytest.approx(0.5)
    assert summary["median_t_err_cm"] == pytest.approx(0.0)  # median over the 3 frames with a pose
    assert summary["median_R_err_deg"] == pytest.approx(0.0)


def test_summarize_uses_adds_for_symmetric_objects_and_none_without_points():
    pred = GT.copy()
    pred[:3, :3] = GT[:3, :3] @ rot("z", 90)
    records = [(pred, GT)]
    assert summarize(records, 0.1, points=ring(), symmetric=False)["metrics"]["add_0.1d"] == 0.0
    assert summarize(records, 0.1, points=ring(), symmetric=True)["metrics"]["add_0.1d"] == 1.0
    summary = summarize(records, 0.1)
    assert summary["metrics"]["add_0.1d"] is None and summary["median_add_cm"] is None
    assert set(summarize(records, 0.1, thresholds=(2, 10))["metrics"]) == {"2cm2deg", "10cm10deg", "add_0.1d"}


def test_accuracy_curve_and_percentiles():
    np.testing.assert_allclose(accuracy_curve([0.5, 2.0, np.nan, None], [1, 2, 3]), [0.25, 0.25, 0.5])
    assert percentiles(list(range(1, 11))) == pytest.approx({"p50": 5.5, "p90": 9.1})
    assert percentiles([]) == {"p50": None, "p90": None}


PLY = (
    "ply\nformat ascii 1.0\nelement vertex {n}\n"
    "property float x\nproperty float y\nproperty float z\nend_header\n"
)


def test_load_model_points_scales_and_subsamples_deterministically(tmp_path):
    path = tmp_path / "obj.ply"
    vertices = np.arange(300, dtype=float).reshape(100, 3)
    path.write_text(PLY.format(n=100) + "\n".join(" ".join(map(str, v)) for v in vertices) + "\n")
    np.testing.assert_allclose(load_model_points(path, 0.001), vertices * 0.001)
    a, b = load_model_points(path, 0.001, max_points=10), load_model_points(path, 0.001, max_points=10)
    assert a.shape == (10, 3) and len(np.unique(a, axis=0)) == 10
    np.testing.assert_array_equal(a, b)


def test_load_model_points_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="missing.ply"):
        load_model_points(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("garbage")
    with pytest.raises(DataError, match="bad.ply"):
        load_model_points(bad)


@pytest.mark.shared_data
def test_load_bop_model(lmo_root):
    points = load_model_points(lmo_root / "models" / "obj_000005.ply", 0.001, max_points=2000)
    assert points.shape == (2000, 3)
    np.testing.assert_allclose(
        points.max(0) - points.min(0), [0.1008, 0.1818, 0.1937], atol=0.005
    )  # models_info sizes
