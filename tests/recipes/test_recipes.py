"""Each recipe end to end with a tiny budget, on the real env: files, resume, load_run, errors."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import swarm_rl
from swarm_rl import checkpoint as ckpt

# 6 robots, 2 envs, updates every 5 actions, 4 updates, 2 evaluation episodes of 10 actions.
TINY = ["--n-agents", "6", "--num-envs", "2", "--steps-per-batch", "5", "--total-steps", "40",
        "--final-eval-episodes", "2", "--final-eval-steps", "10", "--final-eval-envs", "2",
        "--checkpoint-every", "2", "--render-every", "2", "--render-frames", "2",
        "--render-stride", "2", "--eval-steps", "6", "--eval-every", "2", "--no-progress"]


@pytest.fixture(scope="module")
def rotation_run(recipe, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rotation") / "run"
    summary = recipe("rotation").main(["quick", *TINY, "--episode-length", "8",
                                       "--run-dir", str(run_dir)])
    return run_dir, summary


def test_rotation_recipe_writes_logs_config_checkpoint_and_evaluation(rotation_run):
    run_dir, summary = rotation_run
    assert summary["episodes"] == 2 and "abs_omega" in summary and "torque" in summary
    for name in ("config.json", "checkpoint.pt", "eval.json", "eval.csv"):
        assert (run_dir / name).is_file(), name
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["task"] == "rotation" and config["recipe"]["reward"] == "counterfactual"
    assert config["train"]["ppo"]["gamma"] == 0.99  # resolved and written
    state = ckpt.load_checkpoint(run_dir)
    assert state["counters"]["frames"] == 40 and state["counters"]["updates"] == 4


def test_load_run_round_trips(rotation_run):
    run_dir, _ = rotation_run
    policy, env_options = swarm_rl.load_run(run_dir)
    assert env_options == {"task": "rotation", "n_agents": 6, "physics": "reference", "max_steps": 8}
    state = ckpt.load_checkpoint(run_dir)
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(value, state["policy"][name])
    from swarm_rl.envs import make_env

    env = make_env(**{**env_options, "n_agents": 11}, num_envs=2, seed=0)  # any swarm size
    td = policy(env.reset())
    assert td["agents", "action"].shape == (2, 11)
    obs = TensorDict({"agents": TensorDict({"observation": torch.zeros(1, 3, 10)}, [1, 3])}, [1])
    assert policy(obs)["agents", "action"].shape == (1, 3)
    with pytest.raises(ckpt.CheckpointError, match="obs_dim=10.*obs_dim=30"):
        swarm_rl.load_run(run_dir, expect={"obs_dim": 30})


def test_resumed_run_continues_its_counters(recipe, rotation_run, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(rotation_run[0], run_dir)
    args = ["quick", *TINY, "--episode-length", "8", "--run-dir", str(run_dir)]
    with pytest.raises(FileExistsError):
        recipe("rotation").main(args)
    args[args.index("--total-steps") + 1] = "60"
    recipe("rotation").main([*args, "--resume"])
    counters = ckpt.load_checkpoint(run_dir)["counters"]
    assert (counters["frames"], counters["updates"], counters["restarts"]) == (60, 6, 1)


def test_evaluate_recipe_at_another_size_with_malfunctions(recipe, rotation_run, tmp_path):
    run_dir, _ = rotation_run
    out = tmp_path / "eval-small"
    summary = recipe("evaluate").main([str(run_dir), "--episodes", "3", "--max-steps", "5",
                                       "--n-agents", "4", "--malfunction", "0.5",
                                       "--num-envs", "2", "--out", str(out)])
    assert summary["episodes"] == 3 and summary["length"] == 5
    payload = json.loads(Path(f"{out}.json").read_text())
    assert payload["info"]["env_options"]["n_agents"] == 4 and len(payload["episodes"]) == 3
    assert len(Path(f"{out}.csv").read_text().splitlines()) == 4  # header + 3 episodes


def test_a_corrupt_checkpoint_fails_cleanly(recipe, rotation_run, tmp_path):
    bad = tmp_path / "checkpoint.pt"
    data = (rotation_run[0] / "checkpoint.pt").read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(ckpt.CheckpointError, match="truncated or corrupt"):
        recipe("evaluate").main([str(bad)])
    with pytest.raises(ckpt.CheckpointError, match="truncated or corrupt"):
        recipe("rotation").main(["quick", *TINY, "--run-dir", str(tmp_path), "--resume"])


def test_resuming_a_rotation_run_as_transport_is_refused(recipe, rotation_run, tmp_path):
    import shutil

    shutil.copytree(rotation_run[0], tmp_path / "run")
    with pytest.raises(ckpt.CheckpointError, match="task='rotation'.*task='transport'"):
        recipe("transport").main(["quick", *TINY, "--run-dir", str(tmp_path / "run"), "--resume"])


def test_transport_recipe_end_to_end(recipe, tmp_path):
    summary = recipe("transport").main(["quick", *TINY, "--episode-length", "8", "--reward", "team",
                                        "--algorithm", "mappo", "--run-dir", str(tmp_path)])
    assert "success" in summary and "time_to_success" in summary
    assert ckpt.load_checkpoint(tmp_path, expect={"task": "transport", "obs_dim": 30})


def test_rotation_with_two_worker_processes(recipe, tmp_path):
    args = [a for a in TINY]
    args[args.index("--total-steps") + 1] = "20"  # 2 workers x 2 envs x 5 actions = 1 update
    recipe("rotation").main(["quick", *args, "--collector", "multisync", "--num-workers", "2",
                             "--reward", "team", "--run-dir", str(tmp_path)])
    assert ckpt.load_checkpoint(tmp_path)["counters"]["frames"] == 20


@pytest.mark.parametrize("name, preset, config", [("rotation", "quick", "RotationRecipeConfig"),
                                                  ("transport", "paper", "TransportRecipeConfig"),
                                                  ("evaluate", None, "EvaluateConfig")])
def test_help_lists_every_setting(recipe, name, preset, config, capsys):
    module = recipe(name)
    with pytest.raises(SystemExit):
        module.main(([preset] if preset else []) + ["--help"])
    text = capsys.readouterr().out.replace("\n", " ").lower()

    def fields(cls):
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(f.default_factory() if callable(f.default_factory) else f.default):
                yield from fields(f.default_factory().__class__)
            else:
                yield f.name

    for field in fields(getattr(module, config)):
        flag = field.replace("_", "-")
        assert flag in text, f"{name}: --{flag} missing from --help"
