"""The synthetic microscope: deterministic, the appearance the tracker relies on, fast inputs checks."""

import math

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


# ---------------------------------------------------------------------------------- fast path
EMU_CAL = Calibration(0.6, offset_um=(-76.5, 76.5))  # 256 px across 153 um, y down
SCENE = dict(
    robots=np.array([[0.0, 0.0, 0.5], [3.0, 4.0, 2.0], [-76.0, 10.0, 1.0],  # overlapping; at the left edge
                     [78.0, 78.0, -1.0], [40.0, -80.0, 0.2], [20.0, 30.0, 3.0]]),  # off the corner; half out
    rods=np.array([[10.0, 5.0, 0.3], [70.0, -70.0, 1.2]]),  # one across a robot, one through the corner
    obstacles=np.array([[30.0, -20.0], [31.5, -20.0], [-40.0, 40.0]]),
    driven=np.array([True, False, True, False, True, True]),
)


_grid = np.stack(np.meshgrid(np.linspace(-55, 55, 4), np.linspace(-55, 55, 3)), -1).reshape(-1, 2)
SPREAD = dict(robots=np.c_[_grid, np.linspace(0, 6, 12)], rods=np.zeros((0, 3)), obstacles=None,
              driven=np.arange(12) % 3 == 0)  # isolated robots: their patches go through as one stack


@pytest.mark.parametrize("config", [CameraConfig(), CameraConfig(halo_contrast=0.3, dust=12),
                                    CameraConfig(defocus_sigma_um=0.0, dtype="uint16"),
                                    CameraConfig(defocus_sigma_um=2.0)])
@pytest.mark.parametrize("s", [SCENE, SPREAD], ids=["crowded", "spread"])
def test_patch_rendering_equals_the_whole_frame_model(config, s):
    cam = MicroscopeCamera(EMU_CAL, (256, 256), config, seed=1)
    fast = cam.counts(s["robots"], s["rods"], s["obstacles"], s["driven"])
    ref = cam.reference_counts(s["robots"], s["rods"], s["obstacles"], s["driven"])
    # float32 sums of a few terms of ~full-scale counts: relative rounding ~1e-7 per operation
    np.testing.assert_allclose(fast, ref, rtol=0, atol=2e-6 * cam._full)
    assert np.abs(ref - cam.counts(np.zeros((0, 3)), obstacles_um=s["obstacles"])).max() > 10  # things drawn
    static = cam._static_for(np.zeros((0, 2)) if s["obstacles"] is None else s["obstacles"])
    stacked = [i for i, _ in cam._moving_counts(static, s["robots"], s["rods"], s["driven"])
               if not isinstance(i[0], slice)]
    assert len(stacked) == (s is SPREAD)
    frames = [cam.render(s["robots"], s["rods"], s["obstacles"], s["driven"]) for _ in range(2)]
    for k, frame in enumerate(frames):
        same_noise = cam.expose(ref, cam.normals(k))
        differ = frame != same_noise
        # a pixel differs only where the count sits within float rounding of a half level
        assert differ.mean() <= 1e-3 and np.abs(frame.astype(int) - same_noise)[differ].max(initial=0) <= 1


def test_noise_is_fresh_every_frame_with_the_shot_and_read_noise_statistics():
    cfg = CameraConfig(dtype="uint16", gradient=0.0, vignetting=0.0)  # uint16: rounding negligible
    cam = MicroscopeCamera(EMU_CAL, (256, 256), cfg, seed=2)
    frames = np.stack([cam.render(np.zeros((0, 3))).astype(np.float64) for _ in range(4)])
    mean = cam.counts(np.zeros((0, 3)))[0, 0]
    sigma = math.sqrt(cam._gain * mean + float(cam._read_var))
    noise = (frames - mean) / sigma
    n = noise[0].size
    for k in range(4):  # 65k pixels: mean within 5 standard errors, std within 2%
        assert abs(noise[k].mean()) < 5 / math.sqrt(n) and abs(noise[k].std() - 1) < 0.02
    for a in range(4):  # independent across frames (and not shifted copies of each other)
        for b in range(a + 1, 4):
            assert abs(np.corrcoef(noise[a].ravel(), noise[b].ravel())[0, 1]) < 5 / math.sqrt(n)
            shifted = np.corrcoef(noise[a, :, 1:].ravel(), noise[b, :, :-1].ravel())[0, 1]
            assert abs(shifted) < 5 / math.sqrt(n)
    # neighbouring pixels independent within a frame
    assert abs(np.corrcoef(noise[0, :, 1:].ravel(), noise[0, :, :-1].ravel())[0, 1]) < 5 / math.sqrt(n)


def test_frames_depend_on_the_seed_and_index_only(monkeypatch):
    s = SCENE
    a = MicroscopeCamera(EMU_CAL, (128, 128), seed=7)
    first = [a.render(s["robots"], s["rods"]) for _ in range(3)]
    b = MicroscopeCamera(EMU_CAL, (128, 128), seed=7)
    b.render(s["robots"], s["rods"], s["obstacles"])  # other obstacles for frame 0 (static redone)
    b.counts(s["robots"])  # consumes no noise
    import swarm_rl.rigs.camera as camera_module

    monkeypatch.setattr(camera_module.os, "getpid", lambda: -1)  # as in a forked child: redrawn
    assert np.array_equal(b.render(s["robots"], s["rods"]), first[1])
    assert np.array_equal(b.render(s["robots"], s["rods"]), first[2])
    assert np.array_equal(a.normals(1), b.normals(1)) and not np.array_equal(a.normals(1), a.normals(2))
    assert a.timings.frames == 3 and a.timings.render_s > 0 and a.timings.noise_cpu_s > 0


def test_a_forked_process_films_the_same_next_frame():
    import multiprocessing

    import threading

    import swarm_rl.rigs.camera as camera_module

    s = SCENE
    cam = MicroscopeCamera(EMU_CAL, (128, 128), seed=5)
    cam.render(s["robots"], s["rods"])
    busy = threading.Event()
    camera_module._worker().submit(busy.wait)  # the next frame's request waits behind this
    cam._prefetch(cam._static)
    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=lambda: send.send(cam.render(s["robots"], s["rods"])))
    child.start()  # the child has no noise thread, and the request it inherits never ends
    try:
        assert receive.poll(60), "the forked child gave no frame"  # generous: a loaded machine
        frame = receive.recv()
    finally:
        busy.set()
        child.join(10)
    assert child.exitcode == 0 and np.array_equal(frame, cam.render(s["robots"], s["rods"]))
