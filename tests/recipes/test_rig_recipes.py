"""The recipes on the rig emulator: a policy trained in simulation evaluated zero-shot."""

from __future__ import annotations

import json

import pytest


def test_evaluate_on_the_emulator(recipe, tiny_rotation_run, tmp_path):
    out = tmp_path / "rig"
    summary = recipe("evaluate").main([str(tiny_rotation_run), "--backend", "emulator", "--emulator-px",
                                       "256", "--episodes", "1", "--max-steps", "2", "--out", str(out)])
    assert summary["episodes"] == 1.0 and summary["abs_omega"] >= 0.0
    info = json.loads((tmp_path / "rig.json").read_text())["info"]
    assert info["backend"] == "emulator"


def test_evaluate_refuses_a_video_or_an_unknown_backend_on_the_rig(recipe, tmp_path):
    config = recipe("evaluate").EvaluateConfig
    with pytest.raises(ValueError, match="video"):
        config(tmp_path, backend="emulator", video="x.mp4")
    with pytest.raises(ValueError, match="backend"):
        config(tmp_path, backend="microscope")
