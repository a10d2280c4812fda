"""Calibration: round trips, the y-down sign, files and fitting."""

import json
import math

import numpy as np
import pytest

from swarm_rl.rigs.calibration import Calibration


def test_y_down_point_and_heading_signs():
    cal = Calibration(0.5)
    # a point up and to the right in um (off both symmetry axes) is up = smaller row in the image
    assert np.allclose(cal.um_to_px([3.0, 2.0]), [6.0, -4.0])
    # a heading of +30 deg (CCW) in um appears at -30 deg in a y-down image
    assert math.isclose(cal.angle_um_to_px(math.radians(30)), math.radians(-30))
    assert math.isclose(cal.angle_px_to_um(math.radians(-30)), math.radians(30))
    up = Calibration(0.5, y_down=False)
    assert np.allclose(up.um_to_px([3.0, 2.0]), [6.0, 4.0])
    assert math.isclose(up.angle_um_to_px(math.radians(30)), math.radians(30))


def test_heading_conversion_matches_point_conversion():
    cal = Calibration(0.37, rotation_rad=0.8, offset_um=(-12.0, 40.0))
    theta_um = 1.1
    p = np.array([5.0, -3.0])
    tip = p + [math.cos(theta_um), math.sin(theta_um)]
    a, b = cal.um_to_px(np.stack([p, tip]))
    angle_px = math.atan2(b[1] - a[1], b[0] - a[0])
    assert math.isclose(cal.angle_um_to_px(theta_um), angle_px, abs_tol=1e-12)


def test_round_trips():
    cal = Calibration(0.42, rotation_rad=-2.0, offset_um=(100.0, -7.5))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-500, 500, (4, 5, 2))
    assert np.allclose(cal.px_to_um(cal.um_to_px(xy)), xy, atol=1e-9)
    angles = rng.uniform(-np.pi, np.pi, 50)
    back = cal.angle_px_to_um(cal.angle_um_to_px(angles))
    assert np.allclose(np.angle(np.exp(1j * (back - angles))), 0.0, atol=1e-12)


def test_save_load(tmp_path):
    cal = Calibration(0.5, 0.1, (1.0, 2.0), True)
    cal.save(tmp_path / "cal.json")
    assert Calibration.load(tmp_path / "cal.json") == cal
    data = json.loads((tmp_path / "cal.json").read_text())
    data["um_per_pixel"] = 1.0
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="unknown calibration keys"):
        Calibration.load(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError):
        Calibration.load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        Calibration.load(tmp_path / "junk.json")


def test_fit_recovers_transform_and_residual():
    true = Calibration(0.51, rotation_rad=0.3, offset_um=(-20.0, 15.0))
    rng = np.random.default_rng(1)
    px = rng.uniform(0, 1000, (6, 2))
    um = true.px_to_um(px)
    fit = Calibration.fit(px, um)
    assert math.isclose(fit.um_per_px, 0.51, rel_tol=1e-9)
    assert math.isclose(fit.rotation_rad, 0.3, abs_tol=1e-9)
    assert fit.residual_um < 1e-9 and fit.n_points == 6
    noisy = um + rng.normal(0, 0.2, um.shape)
    fit = Calibration.fit(px, noisy)
    assert 0.05 < fit.residual_um < 0.4  # 0.2 um noise per axis, 4 dof used of 12


def test_fit_rejects_bad_input_and_wrong_handedness():
    with pytest.raises(ValueError, match="at least 3"):
        Calibration.fit([[0, 0], [1, 1]], [[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="coincide"):
        Calibration.fit([[1, 1]] * 3, [[0, 0], [1, 0], [0, 1]])
    mirrored = Calibration(0.5, y_down=False)
    px = np.array([[0, 0], [100, 0], [0, 100], [70, 30.0]])
    with pytest.raises(ValueError, match="y_down=False"):
        Calibration.fit(px, mirrored.px_to_um(px), y_down=True)


def test_bad_fields():
    with pytest.raises(ValueError, match="um_per_px"):
        Calibration(0.0)
    with pytest.raises(ValueError, match="finite"):
        Calibration(0.5, rotation_rad=float("nan"))
    with pytest.raises(TypeError, match="y_down"):
        Calibration(0.5, y_down=1)
    with pytest.raises(ValueError, match="shape"):
        Calibration(0.5).px_to_um([1.0, 2.0, 3.0])
