"""The recipes on the rig emulator: a policy trained in simulation evaluated zero-shot, and a
short training run with counterfactual credit from tracked states that logs rig/ metrics."""

from __future__ import annotations

import dataclasses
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


def test_rotation_trains_on_the_emulator_and_logs_rig_metrics(recipe, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = tmp_path / "rig_run"
    summary = recipe("rotation").main(["emulator", "--emulator-px", "256", "--n-agents", "4",
                                       "--steps-per-batch", "2", "--total-steps", "4",
                                       "--episode-length", "3", "--final-eval-steps", "1",
                                       "--checkpoint-every", "0", "--histogram-every", "0",
                                       "--no-progress", "--run-dir", str(run_dir)])
    assert summary["episodes"] == 1.0
    events = EventAccumulator(str(next((run_dir / "tb").rglob("events*"))))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    for name in ("frame_rate_hz", "tracking_latency_s", "control_latency_s", "lost", "new",
                 "overrides", "laser_duty"):
        assert f"rig/{name}" in tags
    assert events.Scalars("rig/frame_rate_hz")[-1].value == pytest.approx(1 / 0.3, rel=1e-4)
    assert "rollout/credit/computed" in tags  # counterfactual credit ran on tracked states


def test_rotation_on_the_rig_refuses_what_one_rig_cannot_do(recipe):
    module = recipe("rotation")
    rig = module.PRESETS["emulator"][1]
    with pytest.raises(ValueError, match="num_envs"):
        dataclasses.replace(rig, train=dataclasses.replace(rig.train, num_envs=2))
    with pytest.raises(ValueError, match="experiment"):
        dataclasses.replace(rig, physics="reference")
    with pytest.raises(ValueError, match="backend"):
        dataclasses.replace(rig, backend="microscope")
