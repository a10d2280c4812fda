"""RigConfig: TOML and JSON files (nested spot and tracking tables, relative paths), refusal of
unknown or invalid settings, and a dry run of the whole loop on recorded frames from a file."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from swarm_rl import keys as K
from swarm_rl.rigs.backend import RigConfig
from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import MicroscopeCamera
from swarm_rl.rigs.drivers import replay
from swarm_rl.rigs.env import make_rig_env
from swarm_rl.rigs.spots import SpotConfig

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
    ({}, TypeError, "calibration_file"),
])
def test_invalid_settings_are_refused_by_name(data, error, match):
    with pytest.raises(error, match=match):
        RigConfig.from_dict(data)


def test_a_broken_file_is_a_clear_error(tmp_path):
    (tmp_path / "rig.toml").write_text("calibration_file = \n")
    with pytest.raises(ValueError, match="TOML"):
        RigConfig.load(tmp_path / "rig.toml")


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
