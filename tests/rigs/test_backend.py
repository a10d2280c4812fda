"""RigConfig: TOML and JSON files (nested spot and tracking tables, relative paths), refusal of
unknown or invalid settings, the scanner's peak power and amplitude resolution reaching the
laser driver (dry run and stream), and a dry run of the whole loop on recorded frames from a file."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
import torch

from swarm_rl import keys as K
from swarm_rl.rigs.backend import RigConfig, rig_parts
from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import MicroscopeCamera
from swarm_rl.rigs.drivers import ScannerRejected, replay
from swarm_rl.rigs.env import make_rig_env
from swarm_rl.rigs.scanner_stub import ScannerServer
from swarm_rl.rigs.spots import ScannerLimits, SpotConfig, SpotPattern

TOML = """
calibration_file = "cal.json"
source = "folder"
source_address = "frames"
source_fps = {fps}
driver = "dry_run"
laser_log = "laser.jsonl"
action_period_s = 1.5
field_size_um = [150.0, 150.0]
max_total_uw = 100.0

[spots]
bright_side_turns = "toward"
forward_power_uw = 2.5
"""


def test_toml_and_json_files_load_with_relative_paths(tmp_path):
    (tmp_path / "rig.toml").write_text(TOML.format(fps=3.0))
    cfg = RigConfig.load(tmp_path / "rig.toml")
    assert cfg.calibration_file == str(tmp_path / "cal.json")
    assert cfg.source_address == str(tmp_path / "frames")
    assert cfg.laser_log == str(tmp_path / "laser.jsonl")
    assert cfg.spots == SpotConfig(bright_side_turns="toward", forward_power_uw=2.5)
    assert cfg.control().field_size_um == (150.0, 150.0) and cfg.control().action_period_s == 1.5
    data = {"calibration_file": "/lab/cal.json", "spots": {"turn_bright_uw": 1.8}, "scanner_port": 6000}
    (tmp_path / "rig.json").write_text(json.dumps(data))
    cfg = RigConfig.load(tmp_path / "rig.json")
    assert cfg.calibration_file == "/lab/cal.json" and cfg.scanner_port == 6000
    assert cfg.spots.turn_bright_uw == 1.8 and cfg.driver == "stream"


@pytest.mark.parametrize("data, error, match", [
    ({"calibration_file": "c.json", "laser_pwer": 3}, ValueError, "laser_pwer"),
    ({"calibration_file": "c.json", "spots": {"forward_power": 2}}, ValueError, "forward_power"),
    ({"calibration_file": "c.json", "spots": 2.7}, TypeError, "table"),
    ({"calibration_file": "c.json", "source": "webcam"}, ValueError, "source"),
    ({"calibration_file": "c.json", "source": "folder"}, ValueError, "source_fps"),
    ({"calibration_file": "c.json", "scanner_port": 70000}, ValueError, "scanner_port"),
    ({"calibration_file": "c.json", "margin_um": 400.0}, ValueError, "margin"),
    ({"calibration_file": "c.json", "tracking": {"cap_trails": False}}, ValueError, "cap_trails"),
    ({"calibration_file": "c.json", "peak_power_uw": 0.0}, ValueError, "peak_power_uw"),
    ({"calibration_file": "c.json", "peak_power_uw": "1 mW"}, ValueError, "peak_power_uw"),
    ({"calibration_file": "c.json", "peak_power_uw": 400.0}, ValueError, "max_total_uw.*peak_power_uw"),
    ({"calibration_file": "c.json", "amplitude_bits": 0}, ValueError, "amplitude_bits"),
    ({"calibration_file": "c.json", "amplitude_bits": 12.0}, ValueError, "amplitude_bits"),
    ({"calibration_file": "c.json", "amplitude_bits": True}, ValueError, "amplitude_bits"),
    ({}, TypeError, "calibration_file"),
])
def test_invalid_settings_are_refused_by_name(data, error, match):
    with pytest.raises(error, match=match):
        RigConfig.from_dict(data)


def test_a_broken_file_is_a_clear_error(tmp_path):
    (tmp_path / "rig.toml").write_text("calibration_file = \n")
    with pytest.raises(ValueError, match="TOML"):
        RigConfig.load(tmp_path / "rig.toml")


SCANNER_TOML = """
calibration_file = "cal.json"
source = "folder"
source_address = "frames"
source_fps = 3.0
max_total_uw = 100.0
peak_power_uw = 250.0
amplitude_bits = 8
"""

SPOTS = SpotPattern([[0.0, 0.0], [5.0, 1.0], [-3.0, 4.0]], [2.7, 1.7, 1.1])


def _recording(tmp_path, driver_lines: str = 'driver = "dry_run"'):
    """A rig file with the scanner settings above and one recorded frame."""
    Calibration(0.6).save(tmp_path / "cal.json")
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "frame_000.png"), np.zeros((32, 32), np.uint8))
    (tmp_path / "rig.toml").write_text(SCANNER_TOML + driver_lines + "\n")
    return RigConfig.load(tmp_path / "rig.toml")


def test_the_files_peak_power_and_amplitude_bits_set_the_drivers_schedule(tmp_path):
    cfg = _recording(tmp_path)
    assert cfg.scanner() == ScannerLimits(peak_power_uw=250.0, amplitude_bits=8)
    parts = rig_parts(cfg)
    driver = parts["driver"]
    try:
        assert driver.device == cfg.scanner()
        driver.send(SPOTS)
        schedule = driver.schedule
        assert schedule.peak_power_uw == 250.0
        levels = schedule.amplitude * 255  # 8 bits: multiples of 1/255
        assert np.allclose(levels, np.rint(levels), rtol=0, atol=1e-9)  # 1e-9: float64 rounding
        # 5 %: the default power_tolerance, which binds with amplitude_bits
        assert schedule.power_uw == pytest.approx(SPOTS.power_uw, rel=0.05)
        assert schedule.power_fraction == pytest.approx(schedule.power_uw.sum() / 250.0, rel=1e-12)
    finally:
        driver.close()
        parts["source"].close()


@pytest.mark.parametrize("peak_power_uw, accepted", [(250.0, True), (1000.0, False)])
def test_a_stream_driver_schedules_for_the_files_peak_power(tmp_path, peak_power_uw, accepted):
    # the stub scanner (250 uW) refuses a pattern scheduled for another peak power (beyond 1 %)
    with ScannerServer(lifetime_s=20.0, peak_power_uw=250.0) as server:
        cfg = _recording(tmp_path, f'driver = "stream"\nscanner_port = {server.address[1]}\n'
                                   "ack_timeout_s = 0.5")  # 0.5 s: a loaded 2-core machine's slack
        cfg = dataclasses.replace(cfg, peak_power_uw=peak_power_uw, amplitude_bits=None)
        parts = rig_parts(cfg)
        driver = parts["driver"]
        try:
            assert driver.device.peak_power_uw == peak_power_uw
            if accepted:
                driver.send(SPOTS)
                assert server.wait_for(lambda s: s.laser_on and len(s.spots) == 3)
            else:
                with pytest.raises(ScannerRejected, match="peak power of 1000.0 uW"):
                    driver.send(SPOTS)
                assert driver.last_pattern.is_off and not server.laser_on
        finally:
            driver.close()
            parts["source"].close()


def test_a_dry_run_on_recorded_frames_sends_patterns_to_the_log(tmp_path):
    cal = Calibration(0.6, offset_um=(-76.5, 76.5))
    cal.save(tmp_path / "cal.json")
    camera = MicroscopeCamera(cal, (256, 256), seed=3)
    robots = np.array([[30.0, 20.0, 0.3], [-35.0, -25.0, 2.0], [20.0, -40.0, -1.0]])
    (tmp_path / "frames").mkdir()
    for k in range(12):  # a recording: robots creep along +x
        frame = camera.render(robots + [0.1 * k, 0.0, 0.0], np.array([[0.0, 0.0, math.pi / 2]]))
        cv2.imwrite(str(tmp_path / "frames" / f"frame_{k:03d}.png"), frame)
    (tmp_path / "rig.toml").write_text(TOML.format(fps=1 / 0.3))
    env = make_rig_env("rotation", n_agents=3, backend=str(tmp_path / "rig.toml"), max_steps=5)
    td = env.reset()
    assert td[K.AGENTS, K.PRESENT].all()
    td[K.AGENTS, K.ACTION] = torch.ones(1, 3, dtype=torch.int64)
    nxt = env.step(td)["next"]
    assert nxt[K.AGENTS, K.PRESENT].all() and env.driver.last_pattern.is_off
    patterns = [e for e in replay(tmp_path / "laser.jsonl") if e.event == "pattern"]
    assert len(patterns) == 5  # frames at 0.3 .. 1.5 s after the first: 1.5 s = 5 periods
    first = patterns[0].pattern
    assert first.n_spots == 3 and np.allclose(first.power_uw, 2.5)  # the file's forward power
    tracked = td[K.ROBOTS][0].numpy()
    owners = tracked[first.owner, :2]
    assert np.all(np.hypot(*(first.pos_um - owners).T) == pytest.approx(1.5, abs=1e-9))  # on the cap
    env.close()
    assert [e.event for e in replay(tmp_path / "laser.jsonl")][-1] == "close"
