"""Policy and critic networks: one network shared by every robot, valid for any swarm size.

Sits between the env's key contract (``swarm_rl.keys``) and the PPO losses in
``swarm_rl.training``. The actor reads ``("agents", "observation")`` [*, N, obs] and writes
``("agents", "action")`` [*, N] plus its log-probability; critics write
``("agents", "state_value")`` [*, N, 1]. Nothing here depends on N, so a policy trained on 30
robots runs on 9 or 300 (TorchRL's ``MultiAgentMLP`` fixes ``n_agents`` at construction, which
is why these are plain per-robot MLPs broadcast over the robot dimension).
"""

from __future__ import annotations

import torch
from tensordict.nn import (InteractionType, TensorDictModule, TensorDictModuleBase,
                            TensorDictSequential)
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor

from swarm_rl import keys as K
from swarm_rl.config import ModelConfig
from swarm_rl.keys import N_ACTIONS

OBS_KEY = (K.AGENTS, K.OBSERVATION)
ACTION_KEY = (K.AGENTS, K.ACTION)
LOGITS_KEY = (K.AGENTS, "logits")
LOG_PROB_KEY = (K.AGENTS, "action_log_prob")
VALUE_KEY = (K.AGENTS, "state_value")
PRESENT_KEY = (K.AGENTS, K.PRESENT)


class UniformBonusCategorical(torch.distributions.Categorical):
    """Categorical whose ``entropy()`` is the paper's exploration bonus, not Shannon's entropy.

    The authors' loss adds ``-c * mean_a log pi(a|s)`` over all 4 actions (MODEL.md §6.3): a
    cross-entropy-to-uniform penalty, CE(U||pi) = KL(U||pi) + log 4. TorchRL's PPO losses add
    ``-c * dist.entropy()``, so returning ``mean_a log pi(a|s)`` here makes TorchRL's loss term
    exactly the authors' one. Sampling and log-probabilities are those of a plain Categorical.
    Only the loss uses this class; collection and deployment use ``torch.distributions.Categorical``.
    """

    def entropy(self) -> torch.Tensor:  # noqa: D102  (see class docstring)
        return self.logits.mean(-1)  # logits are normalised log-probabilities


def _activation(name: str) -> type[nn.Module]:
    return {"relu": nn.ReLU, "tanh": nn.Tanh}[name]


def _mlp(in_features: int, out_features: int, cfg: ModelConfig, hidden=None) -> nn.Module:
    return MLP(in_features=in_features, out_features=out_features,
               num_cells=list(cfg.hidden if hidden is None else hidden),
               activation_class=_activation(cfg.activation))


def init_glorot_(module: nn.Module) -> nn.Module:
    """Glorot-uniform weights and zero biases for every Linear in ``module`` (in place)."""
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
    return module


def _maybe_init(module: nn.Module, cfg: ModelConfig) -> nn.Module:
    return init_glorot_(module) if cfg.init == "glorot" else module


def _check_obs_dim(obs_dim: int) -> int:
    if not isinstance(obs_dim, int) or obs_dim <= 0:
        raise ValueError(f"obs_dim must be a positive int, got {obs_dim!r}")
    return obs_dim


def make_logits_module(obs_dim: int, cfg: ModelConfig = ModelConfig(), *,
                       group: str = K.AGENTS) -> TensorDictModule:
    """Per-robot MLP ``(group, "observation")`` [*, N, obs] -> ``(group, "logits")`` [*, N, 4]."""
    net = _maybe_init(_mlp(_check_obs_dim(obs_dim), N_ACTIONS, cfg), cfg)
    return TensorDictModule(net, in_keys=[(group, K.OBSERVATION)], out_keys=[(group, "logits")])


def make_policy(
    obs_dim: int,
    cfg: ModelConfig = ModelConfig(),
    *,
    logits_module: TensorDictModule | None = None,
    distribution_class: type[torch.distributions.Distribution] = torch.distributions.Categorical,
    group: str = K.AGENTS,
) -> ProbabilisticActor:
    """Shared per-robot stochastic policy: ``(group, "observation")`` -> ``(group, "action")``.

    Writes ``(group, "logits")`` and the sampled action's ``(group, "action_log_prob")``.
    Pass ``logits_module`` (reading and writing the same group's keys) to build a second actor
    over the same weights (the loss's actor with ``UniformBonusCategorical``).
    """
    module = make_logits_module(obs_dim, cfg, group=group) if logits_module is None else logits_module
    return ProbabilisticActor(
        module=module,
        in_keys={"logits": (group, "logits")},
        out_keys=[(group, K.ACTION)],
        distribution_class=distribution_class,
        return_log_prob=True,
        log_prob_key=(group, "action_log_prob"),
        # Sample by default (the authors sampled in training and evaluation alike); collectors
        # and evaluate() set the exploration type explicitly anyway.
        default_interaction_type=InteractionType.RANDOM,
    )


def logits_module(policy: ProbabilisticActor) -> TensorDictModule:
    """The logits module (the weights) of a policy built by :func:`make_policy`."""
    return policy.module[0]


def group_policy(policy: ProbabilisticActor, env) -> TensorDictModuleBase:
    """``policy`` (the shared per-robot policy of the ``"agents"`` group) acting on every agent
    group of ``env`` (``swarm_rl.keys.agent_groups``): ``policy`` itself for one ``"agents"``
    group, else one actor per group over the same weights (e.g. the multi-rod task's
    ``"team0"``, ``"team1"``, ... with ``group_map="teams"``), run in the env's group order."""
    groups = K.agent_groups(env.full_action_spec)
    if groups == (K.AGENTS,):
        return policy
    net = logits_module(policy).module
    actors = [make_policy(0, logits_module=TensorDictModule(
        net, in_keys=[(g, K.OBSERVATION)], out_keys=[(g, "logits")]), group=g) for g in groups]
    return TensorDictSequential(*actors)


class PooledCritic(nn.Module):
    """Centralised critic valid for any N: V_i = head([e_i, mean_j e_j]) with e = phi(o).

    ``phi`` embeds each robot's observation; the swarm summary is the mean of the embeddings over
    present robots (permutation invariant, independent of N); each robot's value sees its own
    embedding next to the summary. obs [*, N, obs], present [*, N] bool -> value [*, N, 1].
    """

    def __init__(self, obs_dim: int, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        width = cfg.pool_embedding
        self.embed = _mlp(obs_dim, width, cfg, hidden=cfg.hidden[:1])
        self.act = _activation(cfg.activation)()
        self.head = _mlp(2 * width, 1, cfg, hidden=cfg.hidden[1:] or cfg.hidden)
        _maybe_init(self, cfg)

    def forward(self, obs: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
        e = self.act(self.embed(obs))  # [*, N, E]
        if present is None:
            pooled = e.mean(-2, keepdim=True)
        else:
            w = present.to(e.dtype).unsqueeze(-1)  # [*, N, 1]
            pooled = (e * w).sum(-2, keepdim=True) / w.sum(-2, keepdim=True).clamp_min(1.0)
        return self.head(torch.cat([e, pooled.expand_as(e)], dim=-1))


def make_critic(
    obs_dim: int,
    cfg: ModelConfig = ModelConfig(),
    *,
    centralised: bool = False,
    use_present: bool = False,
) -> TensorDictModule:
    """Critic writing ``("agents", "state_value")`` [*, N, 1].

    ``centralised=False``: the IPPO critic, the same per-robot MLP on the local observation (what
    the authors had). ``centralised=True``: the MAPPO critic, ``PooledCritic`` over the swarm;
    ``use_present`` also reads ``("agents", "present")`` so absent robots are left out of the pool.
    """
    _check_obs_dim(obs_dim)
    if not centralised:
        net = _maybe_init(_mlp(obs_dim, 1, cfg), cfg)
        return TensorDictModule(net, in_keys=[OBS_KEY], out_keys=[VALUE_KEY])
    in_keys = [OBS_KEY, PRESENT_KEY] if use_present else [OBS_KEY]
    return TensorDictModule(PooledCritic(obs_dim, cfg), in_keys=in_keys, out_keys=[VALUE_KEY])
