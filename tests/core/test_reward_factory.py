"""RewardFactory builds the recipe's reward transform with the injected model, over every group."""

from __future__ import annotations

import pickle

import pytest

from swarm_rl.credit import CounterfactualCredit, TeamReward
from swarm_rl.envs import make_env
from swarm_rl.envs.model import SimModelFactory
from swarm_rl.training import RewardFactory


def test_counterfactual_factory_uses_the_injected_model_factory():
    env = make_env("rotation", n_agents=3, num_envs=1, seed=0)
    exact = RewardFactory("counterfactual", {"scale": 10.0}, SimModelFactory())(env)
    coarse = RewardFactory("counterfactual", {"scale": 10.0}, SimModelFactory(50))(env)
    assert isinstance(exact, CounterfactualCredit) and isinstance(coarse, CounterfactualCredit)
    assert exact.model.params == env.params and exact.groups == ("agents",)
    assert coarse.model.params.n_substeps == 50
    # same action duration, 18x longer substeps (float rounding only)
    assert coarse.model.params.action_duration_s == pytest.approx(env.params.action_duration_s)
    assert isinstance(RewardFactory("team")(env), TeamReward)
    pickle.loads(pickle.dumps(RewardFactory("counterfactual", {}, SimModelFactory(50))))  # workers


def test_factory_covers_every_agent_group():
    env = make_env("multi_rod", n_agents=6, n_rods=2, group_map="teams", num_envs=1, seed=0)
    credit = RewardFactory("counterfactual", {}, SimModelFactory())(env)
    assert credit.groups == ("team0", "team1")
    assert RewardFactory("torque")(env).groups == ("team0", "team1")


def test_counterfactual_without_a_model_factory_is_an_error():
    with pytest.raises(ValueError, match="needs model_factory"):
        RewardFactory("counterfactual", {"scale": 10.0})


def test_sim_model_rejects_bad_substeps():
    env = make_env("rotation", n_agents=3, num_envs=1, seed=0)
    with pytest.raises(ValueError, match="n_substeps must be an integer >= 1"):
        env.sim_model(0)
    with pytest.raises(ValueError, match="n_substeps must be an integer >= 1"):
        SimModelFactory(0)
