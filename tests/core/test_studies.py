"""Study building blocks: learning-curve statistics, sweeps that change only what they claim,
fixed-start rollouts, density maps, success within a budget."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from swarm_rl import studies
from swarm_rl.models import ModelConfig, make_policy


def test_episode_curve_assigns_updates_to_episodes():
    # 2 envs, updates of 5 actions per env (10 frames), episodes of 10 actions
    history = [{"frames": 10 * (u + 1), "rollout/abs_omega": float(u)} for u in range(6)]
    assert studies.episode_curve(history, "abs_omega", 10, 2) == [0.5, 2.5, 4.5]
    history[3]["rollout/abs_omega"] = math.nan  # a missing value is skipped, not averaged
    assert studies.episode_curve(history, "abs_omega", 10, 2) == [0.5, 2.0, 4.5]


def test_curve_milestones():
    curve = [0, 0, 0, 0.1, 0.5, 0.9, 1.0, 1.0, 1.0, 1.0]
    m = studies.curve_milestones(curve, onset_fraction=0.25, final_fraction=0.2, window=1)
    assert m == {"final": 1.0, "episodes_to_onset": 4.0, "episodes_to_90": 5.0}
    smooth = studies.curve_milestones(curve, onset_fraction=0.25, final_fraction=0.2, window=3)
    # 3-episode means: 0, 0.033, 0.2, 0.5 (episodes 3-5, reported at its last episode 5), ...
    assert (smooth["episodes_to_onset"], smooth["episodes_to_90"]) == (5.0, 7.0)
    assert math.isnan(studies.curve_milestones([0.0, 0.0])["episodes_to_onset"])


@pytest.fixture(scope="module")
def rotation_policy():
    torch.manual_seed(0)
    return make_policy(10, ModelConfig())


def test_malfunction_sweep_replaces_the_stated_fraction(rotation_policy):
    from swarm_rl.envs import make_env
    from swarm_rl.envs.transforms import MalfunctionTransform

    def make_eval_env(p, seed):
        env = make_env("rotation", n_agents=20, num_envs=2, seed=seed, max_steps=50)
        return TransformedEnv(env, MalfunctionTransform(p, seed=seed)) if p > 0 else env

    rows = studies.malfunction_sweep(rotation_policy, make_eval_env, [0.0, 0.3, 1.0], episodes=2,
                                     max_steps=50)
    changed = [r["action_changed"] for r in rows]
    # round(p N) robots get a uniform action over 4: 3/4 of them change. 2000 robot-steps per
    # row: the binomial std of the share is <= 0.01, so 0.035 is > 3 std.
    assert changed[0] == 0.0
    assert changed[1] == pytest.approx(0.75 * 6 / 20, abs=0.035)
    assert changed[2] == pytest.approx(0.75, abs=0.035)
    assert [r["robots"] for r in rows] == [20.0] * 3  # nothing else changes
    assert rows[0]["normalised"] == pytest.approx(1.0) and rows[0]["normalised_to"] == 0.0


def test_size_sweep_builds_the_stated_number_of_robots(rotation_policy):
    from swarm_rl.envs import make_env

    seen = []

    def make_eval_env(n, seed):
        seen.append(n)
        return make_env("rotation", n_agents=n, num_envs=1, seed=seed, max_steps=5)

    rows = studies.size_sweep(rotation_policy, make_eval_env, [3, 7, 12], reference_size=7,
                              episodes=1, max_steps=5)
    assert seen == [3, 7, 12]
    assert [(r["n_agents"], r["robots"]) for r in rows] == [(3, 3.0), (7, 7.0), (12, 12.0)]
    assert rows[1]["normalised_to"] == 7 and rows[0]["action_changed"] == 0.0


def test_fixed_start_rollouts_all_start_from_the_given_state():
    from swarm_rl.envs import make_env

    env = make_env("transport", n_agents=5, num_envs=3, seed=1, max_steps=4)
    policy = make_policy(env.obs_dim, ModelConfig())
    start = studies.collinear_start(env.reset())
    trajectories, rows = studies.fixed_start_rollouts(policy, env, start, episodes=5, max_steps=4)
    assert len(trajectories) == len(rows) == 5
    for t in trajectories:  # [T + 1, 2]: the start, then 4 steps
        assert t.shape == (5, 2)
        np.testing.assert_allclose(t[0], [50.0, 0.0], atol=1e-9)  # collinear, 50 um ahead
    assert not np.allclose(trajectories[0], trajectories[1])  # each env's own noise
    hist, d_edges, a_edges = studies.density_map(trajectories)
    assert hist.sum() == pytest.approx(1.0) and hist.shape == (35, 18)


def test_success_within_budgets():
    rows = studies.success_within([10.0, 250.0, math.nan, 1000.0], [100, 500, 1000])
    assert [r["success_rate"] for r in rows] == [0.25, 0.5, 0.75]


def test_group_spread_and_mean_curve():
    rows = [{"reward": "a", "x": 1.0}, {"reward": "a", "x": 3.0}, {"reward": "b", "x": 2.0},
            {"reward": "b"}]
    (a, b) = studies.group_spread(rows, "reward", ["x"])
    assert (a["x_mean"], a["x_std"], a["x_n"], b["x_n"], b["runs"]) == (2.0, math.sqrt(2), 2, 1, 2)
    ep, mean, std = studies.mean_curve([[1.0, 2.0, 3.0], [3.0, 4.0]])
    assert list(ep) == [0, 1] and list(mean) == [2.0, 3.0] and list(std) == [math.sqrt(2)] * 2


class _UntrainableTask:
    """A task whose training fails at once (its training defaults raise): no env is built."""

    name = "rotation"

    @staticmethod
    def training_defaults(reward):
        raise ValueError(f"no training defaults for {reward!r}")


def _policy_run(tmp_path, run, retrain=()):
    from swarm_rl.config import TrainConfig
    from swarm_rl.sweep import SweepConfig

    def no_env(*args, **kwargs):
        raise AssertionError("policy_run built an env")

    return studies.policy_run(tmp_path / "study", run, task=_UntrainableTask, make_env=no_env,
                              model_factory=None, train=TrainConfig(), n_agents=4, episode_length=5,
                              eval_steps=5, sweep=SweepConfig(workers=0, max_attempts=1),
                              retrain=retrain)


def test_policy_run_uses_a_given_run_and_trains_nothing(tmp_path):
    assert _policy_run(tmp_path, tmp_path / "given") == tmp_path / "given"
    assert not (tmp_path / "study").exists()


def test_policy_run_trains_into_the_study_dir_and_reports_a_failed_training(tmp_path):
    with pytest.raises(RuntimeError, match="training the policy failed.*no training defaults"):
        _policy_run(tmp_path, None)
    assert (tmp_path / "study" / "runs.csv").exists()


def test_policy_run_leaves_failed_retrainings_to_the_caller(tmp_path):
    import csv

    assert _policy_run(tmp_path, tmp_path / "given", retrain=(4, 8)) == tmp_path / "given"
    with open(tmp_path / "study" / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["name"], r["status"]) for r in rows] == [("retrained-n4", "failed"),
                                                        ("retrained-n8", "failed")]


def test_outputs_line_names_the_png_or_how_to_get_it(tmp_path):
    assert studies.outputs_line(tmp_path / "a.csv", tmp_path / "a.png") == f"{tmp_path}/a.csv, {tmp_path}/a.png"
    assert studies.outputs_line("a.csv", None) == "a.csv (no PNG: pip install 'swarm-rl[plots]')"
