"""Teams end to end: a multi-rod env with one agent group per team trains with one shared policy.

The collector acts on every group with the same weights (``models.group_policy``); the learner
merges the groups into one ``"agents"`` view, so GAE and the losses run over every robot.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch

from swarm_rl import load_run
from swarm_rl.envs import make_env
from swarm_rl.envs.model import SimModelFactory
from swarm_rl.models import group_policy, make_policy
from swarm_rl.training import RewardFactory, TrainConfig, _merge_groups, train

OPTIONS = {"n_agents": 5, "n_rods": 2, "group_map": "teams", "max_steps": 6}


def test_merged_batch_holds_every_group_in_order():
    env = make_env("multi_rod", **OPTIONS, num_envs=2, seed=0)
    policy = group_policy(make_policy(env.obs_dim), env)
    data = env.rollout(3, policy)  # [B, T]
    merged = _merge_groups(data, ("team0", "team1"))
    assert "team0" not in merged.keys() and "team1" not in merged["next"].keys()
    for key in (("agents", "observation"), ("agents", "action"), ("agents", "action_log_prob"),
                ("next", "agents", "reward"), ("next", "agents", "team")):
        parts = [data[(*key[:-2], g, key[-1])] if key[0] == "next" else data[(g, key[-1])]
                 for g in ("team0", "team1")]
        torch.testing.assert_close(merged[key], torch.cat(parts, dim=2))
    assert merged["agents", "observation"].shape[:3] == (2, 3, 5)
    assert merged["next", "agents", "team"][0, 0].tolist() == [0, 0, 0, 1, 1]  # teams of 3 and 2


@pytest.mark.parametrize("algorithm, reward", [("ippo", "counterfactual"), ("mappo", "team")])
def test_multi_rod_with_teams_trains_end_to_end(tmp_path, algorithm, reward):
    cfg = TrainConfig(algorithm=algorithm, num_envs=2, steps_per_batch=3, total_steps=12,
                      checkpoint_every=2, progress=False, histogram_every=1, eval_every=2,
                      eval_episodes=1, eval_steps=3)
    credit = RewardFactory(reward, {}, SimModelFactory() if reward == "counterfactual" else None)
    result = train(cfg, functools.partial(make_env, "multi_rod", **OPTIONS), run_dir=tmp_path,
                   task="multi_rod", env_options=OPTIONS, transform_factory=credit)
    assert result.counters["frames"] == 12 and result.counters["updates"] == 2
    row = result.history[-1]
    for key in ("rollout/reward", "rollout/touch_fraction", "rollout/performance",
                "train/loss_objective", "train/loss_critic", "train/entropy",
                "train/grad_norm_actor"):
        assert key in row and math.isfinite(row[key]), key
    # the checkpoint holds the one shared policy; it acts on every team of a teams env
    policy, env_options = load_run(tmp_path)
    assert env_options["group_map"] == "teams"
    env = make_env("multi_rod", **OPTIONS, num_envs=2, seed=1)
    td = group_policy(policy, env)(env.reset())
    assert td["team0", "action"].shape == (2, 3) and td["team1", "action"].shape == (2, 2)


def test_the_update_trains_on_every_group(tmp_path, monkeypatch):
    """Every robot of every team reaches the actor loss: the loss's batch has all N robots."""
    from swarm_rl import training

    seen = []
    original = training._Run._actor_phase

    def spy(self, flat, ppo, where):
        seen.append(tuple(flat.get(("agents", "observation")).shape))
        return original(self, flat, ppo, where)

    monkeypatch.setattr(training._Run, "_actor_phase", spy)
    cfg = TrainConfig(num_envs=2, steps_per_batch=3, total_steps=6, progress=False,
                      histogram_every=0)
    train(cfg, functools.partial(make_env, "multi_rod", **OPTIONS), run_dir=tmp_path,
          task="multi_rod", env_options=OPTIONS, transform_factory=RewardFactory("team"))
    assert seen and seen[0][1] == 5  # [B*T, N = 3 + 2, obs]


def test_metrics_and_evaluation_read_every_team():
    from swarm_rl.evaluation import evaluate
    from swarm_rl.monitoring import agent_entries, transition_metrics

    env = make_env("multi_rod", **OPTIONS, num_envs=2, seed=0)
    policy = group_policy(make_policy(env.obs_dim), env)
    data = env.rollout(2, policy)
    agents = agent_entries(data["next"])
    assert agents.batch_size == (2, 2, 5)  # [B, T, N = 3 + 2]
    torch.testing.assert_close(agents["reward"], torch.cat([data["next", "team0", "reward"],
                                                            data["next", "team1", "reward"]], 2))
    metrics = transition_metrics(data)
    assert {"reward", "touch_fraction", "rod_distance", "abs_omega"} <= set(metrics)
    summary = evaluate(policy, env, episodes=2, max_steps=3).summary()
    assert {"reward", "return", "touch_fraction", "rod_distance"} <= set(summary)
