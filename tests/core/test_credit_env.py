"""The reward transforms on the real TorchRL env: specs, rollouts, collectors and batched envs.

B envs, N robots. Small swarms and short rollouts: each env step runs 900 physics substeps, and
CounterfactualCredit runs them again for every counterfactual world.
"""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from swarm_rl import keys as K
from swarm_rl.credit import COMPUTED, N_CANDIDATES, P_VIRTUAL, make_reward
from swarm_rl.envs import make_env

SCHEMES = ("counterfactual", "team", "torque")


def _credit_env(task="rotation", scheme="counterfactual", *, num_envs=2, n_agents=6, seed=0,
                **options):
    """Env factory for workers: builds the env and its reward transform in the worker."""
    base = make_env(task, n_agents=n_agents, num_envs=num_envs, seed=seed, **options)
    groups = tuple(base.group_map)
    if scheme == "counterfactual":
        reward = make_reward(scheme, model=base.sim_model(), group=groups, candidates="all")
    elif scheme == "torque":
        reward = make_reward(scheme, cones=base.config.cones, group=groups)
    else:
        reward = make_reward(scheme, group=groups)
    return TransformedEnv(base, reward)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("task,options", [
    ("rotation", {}),
    ("rotation", {"obstacles": "wall_close"}),
    ("transport", {}),
    ("transport", {"obstacles": "random"}),
    ("multi_rod", {}),
    ("multi_rod", {"group_map": "teams"}),
])
def test_check_env_specs(task, options, scheme):
    env = _credit_env(task, scheme, n_agents=6, max_steps=3, **options)
    check_env_specs(env, seed=0)
    td = env.rollout(2, break_when_any_done=False)
    for g in env.group_map:
        assert td["next", g, K.REWARD].dtype == torch.float32
        assert (g, K.TEAM_REWARD) in td["next"].keys(True)
    if scheme == "counterfactual":
        assert td["next", P_VIRTUAL].shape == (2, 2, env.base_env.n_rods)
        assert (td["next", N_CANDIDATES] <= 6).all()


def test_team_reward_reproduces_the_env_reward():
    env = _credit_env("rotation", "team", n_agents=6)
    td = env.rollout(3)
    torch.testing.assert_close(td["next", K.AGENTS, K.REWARD], td["next", K.AGENTS, K.TEAM_REWARD])


def test_credit_keeps_the_env_team_reward_and_differs_from_it():
    env = _credit_env("rotation", "counterfactual", n_agents=8)
    td = env.rollout(4, break_when_any_done=False)
    assert td["next", COMPUTED].any()
    team = td["next", K.AGENTS, K.TEAM_REWARD]
    perf = td["next", K.PERFORMANCE]
    torch.testing.assert_close(team[..., 0], 100.0 * perf.expand_as(team[..., 0]))


def test_collector_and_reset_stats():
    collector = Collector(functools.partial(_credit_env, "transport", n_agents=5, max_steps=3),
                          policy=None, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    b = batches[0]
    assert b["next", K.AGENTS, K.REWARD].shape == (2, 4, 5, 1)
    # the third step truncates; the reset state carries zeroed credit statistics
    assert (b["next", "truncated"][:, 2]).all()
    assert (b[P_VIRTUAL][:, 3] == 0).all() and not b[COMPUTED][:, 3].any()


def test_multisync_collector_builds_the_transform_in_each_worker():
    collector = MultiSyncCollector(
        [functools.partial(_credit_env, "rotation", num_envs=1, n_agents=4, seed=s) for s in (0, 1)],
        policy=None, frames_per_batch=4, total_frames=4, cat_results="stack")
    batch = next(iter(collector))
    collector.shutdown()
    assert (K.AGENTS, K.TEAM_REWARD) in batch["next"].keys(True)
    assert batch["next", P_VIRTUAL].numel() >= 2


def test_parallel_env():
    env = ParallelEnv(2, functools.partial(_credit_env, "rotation", num_envs=1, n_agents=4))
    try:
        td = env.rollout(2)
        assert td["next", K.AGENTS, K.REWARD].shape == (2, 1, 2, 4, 1)  # [workers, B, T, N, 1]
        assert td["next", P_VIRTUAL].shape == (2, 1, 2, 1)
    finally:
        env.close()


def test_transform_wraps_a_parallel_env():
    base = ParallelEnv(2, functools.partial(make_env, "rotation", n_agents=4, num_envs=1))
    try:
        model = make_env("rotation", n_agents=4).sim_model()
        env = TransformedEnv(base, make_reward("counterfactual", model=model, candidates="all"))
        td = env.rollout(2)
        assert td["next", COMPUTED].shape == (2, 1, 2)
    finally:
        base.close()


def test_team_groups_get_the_same_credit_as_one_group():
    one = _credit_env("multi_rod", n_agents=6, seed=4)
    teams = _credit_env("multi_rod", n_agents=6, seed=4, group_map="teams")
    td1, td2 = one.reset(), teams.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        actions = torch.randint(0, 4, (2, 6), generator=gen)
        td1[K.AGENTS, K.ACTION] = actions
        for g, idx in teams.group_map.items():
            td2[g, K.ACTION] = actions[:, idx]
        td1, td2 = one.step(td1), teams.step(td2)
        r1 = td1["next", K.AGENTS, K.REWARD]
        r2 = torch.cat([td2["next", g, K.REWARD] for g in teams.group_map], dim=1)
        torch.testing.assert_close(r1, r2)
        td1, td2 = td1["next"].clone(), td2["next"].clone()
