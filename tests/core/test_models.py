"""Policy and critic networks: the paper's sizes, any swarm size, permutation symmetry, init."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarm_rl.models import (LOG_PROB_KEY, LOGITS_KEY, VALUE_KEY, ModelConfig,
                             UniformBonusCategorical, init_glorot_, make_critic, make_policy)


def _td(obs, present=None):
    B, N = obs.shape[:2]
    agents = {"observation": obs}
    if present is not None:
        agents["present"] = present
    return TensorDict({"agents": TensorDict(agents, batch_size=(B, N))}, batch_size=(B,))


def _n_params(module):
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("obs_dim, actor, critic", [(10, 1220, 1169), (30, 1860, 1809)])
def test_parameter_counts_match_the_paper(obs_dim, actor, critic):
    # MODEL.md §6.1: 32-16-16 ReLU trunks, 4 logits / 1 value.
    assert _n_params(make_policy(obs_dim)) == actor
    assert _n_params(make_critic(obs_dim)) == critic


def test_policy_writes_action_and_log_prob_for_any_swarm_size():
    torch.manual_seed(0)
    policy = make_policy(10)
    for n in (1, 7, 300):
        out = policy(_td(torch.randn(2, n, 10)))
        action = out["agents", "action"]
        assert action.shape == (2, n) and action.dtype == torch.int64
        assert ((action >= 0) & (action < 4)).all()
        logp = torch.log_softmax(out[LOGITS_KEY], -1).gather(-1, action[..., None]).squeeze(-1)
        torch.testing.assert_close(out[LOG_PROB_KEY], logp)


def test_policy_samples_by_default_and_is_argmax_when_deterministic():
    torch.manual_seed(0)
    policy = make_policy(10)
    td = _td(torch.zeros(1, 2000, 10))  # identical robots: sampling must spread the actions
    assert torch.bincount(policy(td.clone())["agents", "action"].flatten(), minlength=4).min() > 100
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td.clone())
    assert (out["agents", "action"] == out[LOGITS_KEY].argmax(-1)).all()


def test_per_robot_networks_are_permutation_equivariant():
    torch.manual_seed(0)
    obs = torch.randn(3, 6, 10)
    perm = torch.randperm(6)
    logits = make_policy(10).module[0]
    ippo = make_critic(10)
    mappo = make_critic(10, centralised=True)
    for net, key in ((logits, LOGITS_KEY), (ippo, VALUE_KEY), (mappo, VALUE_KEY)):
        a = net(_td(obs))[key]
        b = net(_td(obs[:, perm]))[key]
        torch.testing.assert_close(a[:, perm], b)


def test_mappo_critic_depends_on_the_swarm_and_works_for_any_size():
    torch.manual_seed(0)
    critic = make_critic(10, centralised=True, use_present=True)
    obs = torch.randn(2, 5, 10)
    present = torch.ones(2, 5, dtype=torch.bool)
    value = critic(_td(obs, present))[VALUE_KEY]
    assert value.shape == (2, 5, 1)
    # Doubling the swarm with copies leaves the mean-pooled summary, hence every value, unchanged.
    doubled = critic(_td(obs.repeat(1, 2, 1), present.repeat(1, 2)))[VALUE_KEY]
    torch.testing.assert_close(doubled[:, :5], value)
    # Another robot's observation changes robot 0's value (it is centralised) ...
    other = obs.clone()
    other[:, 1] += 1.0
    assert not torch.allclose(critic(_td(other, present))[VALUE_KEY][:, 0], value[:, 0])
    # ... unless that robot is absent: absent robots are left out of the pool.
    present[:, 1] = False
    v_absent = critic(_td(obs, present))[VALUE_KEY]
    torch.testing.assert_close(critic(_td(other, present))[VALUE_KEY][:, 0], v_absent[:, 0])


def test_ippo_critic_is_local():
    torch.manual_seed(0)
    critic = make_critic(10)
    obs = torch.randn(2, 4, 10)
    other = obs.clone()
    other[:, 1:] = torch.randn(2, 3, 10)
    torch.testing.assert_close(critic(_td(obs))[VALUE_KEY][:, 0], critic(_td(other))[VALUE_KEY][:, 0])


def test_glorot_init_zero_biases_and_uniform_bound():
    torch.manual_seed(0)
    net = init_glorot_(torch.nn.Sequential(torch.nn.Linear(10, 32), torch.nn.Linear(32, 4)))
    for layer in net:
        assert (layer.bias == 0).all()
        bound = math.sqrt(6.0 / (layer.in_features + layer.out_features))
        assert layer.weight.abs().max() <= bound
        assert layer.weight.abs().max() > 0.8 * bound  # really uniform over the whole range
    torch_init = make_policy(10, ModelConfig(init="torch"))
    assert any((p != 0).any() for n, p in torch_init.named_parameters() if n.endswith("bias"))


def test_uniform_bonus_is_mean_log_prob_over_actions():
    logits = torch.randn(5, 3, 4)
    dist = UniformBonusCategorical(logits=logits)
    torch.testing.assert_close(dist.entropy(), torch.log_softmax(logits, -1).mean(-1))
    uniform = UniformBonusCategorical(logits=torch.zeros(4))
    torch.testing.assert_close(uniform.entropy(), torch.tensor(-math.log(4.0)))  # its maximum


@pytest.mark.parametrize("kwargs", [{"hidden": ()}, {"hidden": (8, 0)}, {"activation": "gelu"},
                                    {"init": "he"}, {"pool_embedding": 0}])
def test_model_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        ModelConfig(**kwargs)


def test_obs_dim_must_be_positive():
    with pytest.raises(ValueError, match="obs_dim"):
        make_policy(0)
