"""RewardFactory builds the recipe's reward transform, optionally with the cheaper credit model."""

from __future__ import annotations

import pytest

from swarm_rl.credit import CounterfactualCredit, TeamReward
from swarm_rl.envs import make_env
from swarm_rl.training import RewardFactory


def test_counterfactual_factory_uses_the_exact_or_the_coarse_model():
    env = make_env("rotation", n_agents=3, num_envs=1, seed=0)
    exact = RewardFactory("counterfactual", {"scale": 10.0})(env)
    coarse = RewardFactory("counterfactual", {"scale": 10.0}, resim_substeps=50)(env)
    assert isinstance(exact, CounterfactualCredit) and isinstance(coarse, CounterfactualCredit)
    assert exact.model.params.n_substeps == env.params.n_substeps
    assert coarse.model.params.n_substeps == 50
    # same action duration, 18x longer substeps (float rounding only)
    assert coarse.model.params.action_duration_s == pytest.approx(env.params.action_duration_s)
    assert isinstance(RewardFactory("team")(env), TeamReward)


def test_sim_model_rejects_bad_substeps():
    env = make_env("rotation", n_agents=3, num_envs=1, seed=0)
    with pytest.raises(ValueError, match="n_substeps must be an integer >= 1"):
        env.sim_model(0)
