"""The synthetic microscope: deterministic, the appearance the tracker relies on, fast inputs checks."""

import numpy as np
import pytest

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import CameraConfig, MicroscopeCamera

CAL = Calibration(0.5, offset_um=(-32.0, 32.0))


def test_deterministic_from_seed_and_dtypes():
    robots = np.array([[0.0, 0.0, 0.5], [12.0, -8.0, 2.0]])
    rods = np.array([[-5.0, 20.0, 0.1]])
    a = MicroscopeCamera(CAL, (128, 128), seed=3).render(robots, rods)
    b = MicroscopeCamera(CAL, (128, 128), seed=3).render(robots, rods)
    c = MicroscopeCamera(CAL, (128, 128), seed=4).render(robots, rods)
    assert a.dtype == np.uint8 and a.shape == (128, 128)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    d = MicroscopeCamera(CAL, (128, 128), CameraConfig(dtype="uint16"), seed=3).render(robots, rods)
    assert d.dtype == np.uint16 and d.max() > 255


def test_cap_side_is_dark_and_follows_cap_trails():
    clean = dict(background_e=1e8, read_noise_e=0.0, gradient=0.0, vignetting=0.0, size_jitter=0.0,
                 contrast_jitter=0.0)
    robot = np.array([[0.0, 0.0, np.radians(30)]])  # heading up-right in um: up-right in the image too
    for trails in (True, False):
        frame = MicroscopeCamera(CAL, (128, 128), CameraConfig(cap_trails=trails, **clean)).render(robot)
        c = CAL.um_to_px([0.0, 0.0])
        head = CAL.um_to_px([1.5 * np.cos(np.radians(30)), 1.5 * np.sin(np.radians(30))])
        tail = 2 * c - head
        ahead = float(frame[int(round(head[1])), int(round(head[0]))])
        behind = float(frame[int(round(tail[1])), int(round(tail[0]))])
        bg = float(frame[5, 5])
        dark, bright = (behind, ahead) if trails else (ahead, behind)
        assert dark < 0.6 * bg and bright > bg  # cap transmission 0.35; silica brighter than water


def test_rod_darkens_and_obstacles_and_halo_draw():
    cam = MicroscopeCamera(CAL, (128, 128), CameraConfig(halo_contrast=0.3, dust=3), seed=0)
    empty = cam.render(np.zeros((0, 3))).astype(float)
    rod = cam.render(np.zeros((0, 3)), np.array([[0.0, 0.0, 0.0]])).astype(float)
    c = CAL.um_to_px([0.0, 0.0]).astype(int)
    assert rod[c[1], c[0]] < 0.6 * empty[c[1], c[0]]
    obst = cam.render(np.zeros((0, 3)), obstacles_um=np.array([[10.0, 10.0]])).astype(float)
    o = CAL.um_to_px([10.0, 10.0]).astype(int)
    assert obst[o[1], o[0]] < 0.7 * empty[o[1], o[0]]
    robots = np.array([[0.0, 0.0, 0.0]])
    halo = cam.render(robots, driven=np.array([True])).astype(float)
    plain = cam.render(robots, driven=np.array([False])).astype(float)
    ring = CAL.um_to_px([0.0, 5.5]).astype(int)
    assert halo[ring[1], ring[0]] > plain[ring[1], ring[0]] + 10  # +30% on ~158 counts, noise ~3


def test_bad_inputs():
    cam = MicroscopeCamera(CAL, (64, 64))
    with pytest.raises(ValueError, match=r"robots_um must have shape"):
        cam.render(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        cam.render(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="driven"):
        cam.render(np.zeros((2, 3)), driven=np.array([1, 0]))
    with pytest.raises(ValueError, match="cap_transmission"):
        CameraConfig(cap_transmission=0.0)
    with pytest.raises(ValueError, match="dtype"):
        CameraConfig(dtype="float32")
    with pytest.raises(TypeError):
        CameraConfig(colour=True)
