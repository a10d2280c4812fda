"""The one training loop of every recipe: TorchRL collectors, MultiAgentGAE and IPPO/MAPPO losses.

Recipes build a :class:`TrainConfig` and an env factory (the env plus its credit transform) and
call :func:`train`. The loop collects ``steps_per_batch`` actions per env, estimates advantages
with ``MultiAgentGAE``, updates the actor and then the critic with TorchRL's ``IPPOLoss`` or
``MAPPOLoss``, logs to TensorBoard and checkpoints. B = envs, T = steps, N = robots.

Scaling out: ``collector="multisync"`` runs ``num_workers`` local processes
(``MultiSyncCollector``); ``collector="distributed"`` hands the same env factories to TorchRL's
distributed collectors (``Collector(backend=...)``: ``"distributed"`` = torch.distributed,
``"rpc"`` = torch RPC, ``"ray"``). With ``distributed_launcher="mp"`` the workers are local
processes (what the tests run); with ``"submitit"`` each worker is a SLURM job (TorchRL's
``DEFAULT_SLURM_CONF``; needs ``submitit``), and the learner must be reachable on
``distributed_port`` from the nodes. Ray connects to the cluster named by ``RAY_ADDRESS``.
Every worker builds its own env (and credit transform) from the picklable factories.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.objectives.multiagent import IPPOLoss, MAPPOLoss
from torchrl.objectives.value import MultiAgentGAE

from swarm_rl import keys as K
from swarm_rl import checkpoint as ckpt
from swarm_rl.config import ModelConfig, PPOConfig, TrainConfig
from swarm_rl.models import (ACTION_KEY, LOG_PROB_KEY, OBS_KEY, VALUE_KEY,
                             UniformBonusCategorical, group_policy, make_critic,
                             make_logits_module, make_policy)
from swarm_rl.monitoring import masked_mean

EnvFactory = Callable[..., EnvBase]
"""``env_factory(num_envs=..., seed=...) -> env``: builds one batched env (in this process or a
worker), e.g. ``functools.partial(swarm_rl.envs.make_env, "rotation", n_agents=30)``. Must be
picklable for worker processes (a module-level function or a partial of one)."""
TransformFactory = Callable[[EnvBase], Any]
"""``env -> Transform``: e.g. a credit transform built with a model for that env."""
ModelFactory = Callable[[EnvBase], Any]
"""``env -> model`` of the physics for the credit transform (a ``swarm_rl.credit.ResimModel``),
injected by whoever builds the transform (the recipe): e.g. ``swarm_rl.envs.model.SimModelFactory()``
for the simulator, or the rig backend's own. Must be picklable for worker processes."""


@dataclass(frozen=True)
class RewardFactory:
    """Picklable ``env -> transform`` for the reward schemes of ``swarm_rl.credit``
    ("counterfactual", "team", "torque"), over every agent group of the env. The counterfactual
    scheme re-simulates with ``model_factory(env)``, which the caller injects."""

    scheme: str
    options: Mapping[str, Any] = field(default_factory=dict)
    model_factory: ModelFactory | None = None

    def __post_init__(self) -> None:
        if self.scheme == "counterfactual" and self.model_factory is None:
            raise ValueError("the 'counterfactual' reward needs model_factory (env -> model), e.g. "
                             "swarm_rl.envs.model.SimModelFactory()")

    def __call__(self, env: EnvBase):
        from swarm_rl.credit import make_reward

        model = self.model_factory(env) if self.scheme == "counterfactual" else None
        groups = K.agent_groups(env.full_action_spec)
        options = {"group": groups[0] if len(groups) == 1 else groups, **dict(self.options)}
        return make_reward(self.scheme, model=model, **options)


ADVANTAGE_KEY = (K.AGENTS, "advantage")
VALUE_TARGET_KEY = (K.AGENTS, "value_target")
VALID_KEY = (K.AGENTS, "valid")
_MC_ADVANTAGE_KEY = (K.AGENTS, "mc_advantage")
_REWARD_KEY = (K.AGENTS, K.REWARD)


class NonFiniteError(RuntimeError):
    """NaN or inf in the data or a loss; training stops and the last good checkpoint is kept."""


@dataclass
class TrainResult:
    """What a finished run leaves behind."""

    run_dir: Path
    checkpoint: Path
    counters: dict[str, int]
    history: list[dict[str, float]]
    """One row per update: counters plus the rollout/ and train/ scalars."""


def train(
    config: TrainConfig,
    env_factory: EnvFactory,
    *,
    run_dir: str | os.PathLike,
    task: str,
    env_options: Mapping[str, Any] | None = None,
    transform_factory: TransformFactory | None = None,
    eval_env_factory: EnvFactory | None = None,
    resume: bool = False,
    recipe_config: Any = None,
) -> TrainResult:
    """Train a policy; see the module docstring.

    ``env_factory(num_envs=, seed=)`` builds the training env; ``transform_factory(env)``, if
    given, wraps it (the credit transform). Evaluation and rendering use ``eval_env_factory``
    (default: ``env_factory`` without the transform, i.e. the env's own team reward, which is
    cheaper). ``task`` and ``env_options`` are recorded for ``load_run`` and checked on resume;
    ``recipe_config`` is written to the run's ``config.json`` next to ``config``. With ``resume``,
    the run continues from ``run_dir/checkpoint.pt`` with its counters.
    """
    if not config.ppo.resolved:
        raise ValueError("config.ppo has gamma or lr_critic left at None: build it with "
                         f"config.ppo.resolve(task, reward) first (task={task!r})")
    run = _Run(config, env_factory, Path(run_dir), task, dict(env_options or {}),
               transform_factory, eval_env_factory, recipe_config)
    return run.execute(resume)


# --------------------------------------------------------------------------------------------
# Internals


@dataclass(frozen=True)
class _EnvBuilder:
    """Picklable ``() -> env`` for collector workers: the env factory plus the transform."""

    env_factory: EnvFactory
    transform_factory: TransformFactory | None
    num_envs: int
    seed: int

    def __call__(self) -> EnvBase:
        env = self.env_factory(num_envs=self.num_envs, seed=self.seed)
        if self.transform_factory is not None:
            env = TransformedEnv(env, self.transform_factory(env))
        return env


def seed_everything(seed: int) -> None:
    """The one place global RNGs are seeded (torch, numpy, random)."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _env_seed(seed: int, worker: int, restart: int) -> int:
    # Distinct streams per worker and per (re)start, so a resumed run does not replay episodes.
    return seed + 10_007 * worker + 1_000_003 * restart


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return repr(obj)


def find_non_finite(td: TensorDictBase, keys) -> str | None:
    """Name the first non-finite entry among ``keys`` of ``td`` (with its first bad index)."""
    for key in keys:
        value = td.get(key, None)
        if value is None or not value.dtype.is_floating_point:
            continue
        bad = ~torch.isfinite(value)
        if bad.any():
            index = tuple(int(i) for i in bad.nonzero()[0])
            name = "/".join(key) if isinstance(key, tuple) else key
            return f"{name} at index {index} (value {value[index].item()})"
    return None


_DATA_KEYS = (OBS_KEY, ("next", *OBS_KEY), ("next", *_REWARD_KEY))


class FiniteObservationGuard(TensorDictModuleBase):
    """Raises :class:`NonFiniteError` naming the entry when an observation reaching the policy
    holds NaN or inf (the policy's Categorical would fail with a cryptic message otherwise).
    ``groups``: the agent groups whose observations are checked."""

    def __init__(self, groups: tuple[str, ...] = (K.AGENTS,)) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [(g, K.OBSERVATION) for g in groups], []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bad = find_non_finite(tensordict, self.in_keys)
        if bad is not None:
            raise NonFiniteError(f"non-finite {bad} in an observation reaching the policy")
        return tensordict


class _Run:
    """State of one training run (kept in one object so the steps stay short)."""

    def __init__(self, config, env_factory, run_dir, task, env_options, transform_factory,
                 eval_env_factory, recipe_config):
        self.cfg, self.run_dir, self.task = config, run_dir, task
        self.env_factory, self.transform_factory = env_factory, transform_factory
        self.eval_env_factory = eval_env_factory or env_factory
        self.env_options, self.recipe_config = env_options, recipe_config
        self.counters = {"frames": 0, "updates": 0, "episodes": 0, "restarts": 0}
        self.history: list[dict[str, float]] = []
        self._eval_env = None

    # -- setup -----------------------------------------------------------------------------

    def _build(self, probe: EnvBase) -> None:
        cfg = self.cfg
        # One policy and one critic shared by every agent group; the learner sees the groups
        # merged into one "agents" group (_merge_groups), the collector acts on each group.
        self.groups = K.agent_groups(probe.full_action_spec)
        obs_specs = [probe.observation_spec[(g, K.OBSERVATION)] for g in self.groups]
        dims = {int(spec.shape[-1]) for spec in obs_specs}
        if len(dims) != 1:
            raise ValueError(f"agent groups {self.groups} have observations of different sizes "
                             f"{sorted(dims)}; one shared policy needs one size")
        self.obs_dim = dims.pop()
        self.n_agents = sum(int(spec.shape[-2]) for spec in obs_specs)
        self.use_present = (self.groups[0], K.PRESENT) in probe.observation_spec.keys(True)
        logits = make_logits_module(self.obs_dim, cfg.model)
        self.policy = make_policy(self.obs_dim, cfg.model, logits_module=logits)
        self.actor = group_policy(self.policy, probe)  # the same weights, acting on each group
        self.critic = make_critic(self.obs_dim, cfg.model, centralised=cfg.algorithm == "mappo",
                                  use_present=self.use_present)
        ppo = cfg.ppo
        loss_actor = self.policy
        if ppo.bonus == "uniform":
            # Same weights, a distribution whose entropy() is the authors' bonus (models.py).
            loss_actor = make_policy(self.obs_dim, cfg.model, logits_module=logits,
                                     distribution_class=UniformBonusCategorical)
        loss_cls = MAPPOLoss if cfg.algorithm == "mappo" else IPPOLoss
        # critic_coeff=0: the loss's forward (the actor phase) leaves the critic loss out; the
        # critic phase calls loss.loss_critic, which then returns it unscaled.
        self.loss = loss_cls(loss_actor, self.critic, clip_epsilon=ppo.clip_epsilon,
                             entropy_coeff=ppo.bonus_coeff, critic_coeff=0.0,
                             loss_critic_type=ppo.loss_critic_type, normalize_advantage=False)
        self.loss.set_keys(action=ACTION_KEY, sample_log_prob=LOG_PROB_KEY, value=VALUE_KEY,
                           advantage=ADVANTAGE_KEY, value_target=VALUE_TARGET_KEY,
                           reward=_REWARD_KEY, done="done", terminated="terminated")
        self.loss.loss_mask_key = VALID_KEY  # absent and overridden robots do not train
        self.gae = MultiAgentGAE(gamma=ppo.gamma, lmbda=ppo.lmbda, value_network=self.critic,
                                 average_gae=False)
        self.gae.set_keys(advantage=ADVANTAGE_KEY, value_target=VALUE_TARGET_KEY,
                          value=VALUE_KEY, reward=_REWARD_KEY, done="done", terminated="terminated")
        self.mc = MultiAgentGAE(gamma=ppo.gamma, lmbda=1.0, value_network=None, average_gae=False)
        self.mc.set_keys(advantage=_MC_ADVANTAGE_KEY, value_target=VALUE_TARGET_KEY,
                         value=VALUE_KEY, reward=_REWARD_KEY, done="done", terminated="terminated")
        self.opt_actor = torch.optim.Adam(self.policy.parameters(), lr=ppo.lr_actor, eps=ppo.adam_eps)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=ppo.lr_critic,
                                           eps=ppo.adam_eps)

    def _meta(self) -> dict:
        return {"task": self.task, "obs_dim": self.obs_dim, "n_agents": self.n_agents,
                "algorithm": self.cfg.algorithm, "model": _jsonable(self.cfg.model),
                "use_present": self.use_present, "env_options": _jsonable(self.env_options)}

    def _resolved_config(self) -> dict:
        return {"task": self.task, "env_options": _jsonable(self.env_options),
                "train": _jsonable(self.cfg), "recipe": _jsonable(self.recipe_config)}

    def _make_collector(self, restart: int):
        from torchrl.collectors import Collector, MultiSyncCollector

        cfg = self.cfg
        builders = [_EnvBuilder(self.env_factory, self.transform_factory, cfg.num_envs,
                                _env_seed(cfg.seed, w, restart)) for w in range(cfg.collectors)]
        remaining = cfg.total_steps - self.counters["frames"]
        total = max(1, math.ceil(remaining / cfg.frames_per_batch)) * cfg.frames_per_batch
        common = dict(frames_per_batch=cfg.frames_per_batch, total_frames=total)
        local = dict(auto_register_policy_transforms=False)  # the env needs no policy transforms
        policy = TensorDictSequential(FiniteObservationGuard(self.groups), self.actor)  # same weights
        if cfg.collector == "batched":
            return Collector(builders[0](), policy, **common, **local)
        if cfg.collector == "multisync":
            return MultiSyncCollector(builders, policy, cat_results=0, **common, **local)
        options: dict[str, Any] = {"collector_kwargs": local}
        if cfg.distributed_backend in ("distributed", "rpc"):
            options["launcher"] = cfg.distributed_launcher
            if cfg.distributed_port is not None:
                options["tcp_port"] = cfg.distributed_port
        return Collector(builders, policy, backend=cfg.distributed_backend,
                         num_collectors=cfg.num_workers, sync=True, backend_options=options,
                         **common)

    def _restore(self) -> None:
        state = ckpt.load_checkpoint(self.run_dir, expect={
            "task": self.task, "obs_dim": self.obs_dim, "algorithm": self.cfg.algorithm,
            "model": _jsonable(self.cfg.model), "use_present": self.use_present})
        try:
            self.policy.load_state_dict(state["policy"])
            self.critic.load_state_dict(state["critic"])
            self.opt_actor.load_state_dict(state["optim_actor"])
            self.opt_critic.load_state_dict(state["optim_critic"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise ckpt.CheckpointError(f"{self.run_dir}: checkpoint does not fit this model: {e}") from e
        self.counters.update({k: int(v) for k, v in state["counters"].items()})
        self.counters["restarts"] += 1
        ckpt.set_rng_state(state["rng"])

    def _save(self) -> Path:
        return ckpt.save_checkpoint(self.run_dir, {
            "policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
            "optim_actor": self.opt_actor.state_dict(), "optim_critic": self.opt_critic.state_dict(),
            "counters": dict(self.counters), "rng": ckpt.rng_state(),
            "config": self._resolved_config(), "meta": self._meta()})

    # -- main loop -------------------------------------------------------------------------

    def execute(self, resume: bool) -> TrainResult:
        from swarm_rl.monitoring import EpisodeTracker, RunLogger

        cfg = self.cfg
        torch.set_num_threads(cfg.torch_threads)
        seed_everything(cfg.seed)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if not resume and ckpt.resolve_path(self.run_dir).exists():
            raise FileExistsError(f"{self.run_dir} already holds a checkpoint; pass resume=True "
                                  "(--resume) to continue it, or choose another run directory")
        probe = self.eval_env_factory(num_envs=1, seed=cfg.seed)
        self._build(probe)
        if resume:
            self._restore()
        (self.run_dir / "config.json").write_text(json.dumps(self._resolved_config(), indent=2))
        self.logger = RunLogger(self.run_dir, purge_step=self.counters["frames"] if resume else None)
        self.episodes = EpisodeTracker()
        collector = self._make_collector(self.counters["restarts"])
        try:
            self._loop(collector)
        finally:
            collector.shutdown()
            self.logger.close()
        path = self._save()
        return TrainResult(self.run_dir, path, dict(self.counters), self.history)

    def _loop(self, collector) -> None:
        cfg = self.cfg
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=min(self.counters["frames"], cfg.total_steps),
                       unit="frame", dynamic_ncols=True)
        t0, frames0 = time.perf_counter(), self.counters["frames"]
        batches = iter(collector)
        while self.counters["frames"] < cfg.total_steps:
            where = f"update {self.counters['updates'] + 1}"
            data = self._next_batch(batches, where)
            if data is None:
                break
            if data.ndim > 2:  # distributed collectors stack the workers: [W, B, T] -> [W*B, T]
                data = data.reshape(-1, data.shape[-1])
            data = _merge_groups(data, self.groups)
            bad = find_non_finite(data, _DATA_KEYS)
            if bad is not None:
                raise NonFiniteError(f"non-finite {bad} in the collected batch before {where}; "
                                     f"stopped, the last good checkpoint is kept in {self.run_dir}")
            rollout = self._rollout_metrics(data)
            train_stats = self._update(data, where)
            collector.update_policy_weights_()
            self.counters["frames"] += data.numel()
            self.counters["updates"] += 1
            self._log(data, rollout, train_stats)
            u = self.counters["updates"]
            if cfg.checkpoint_every and u % cfg.checkpoint_every == 0:
                self._save()
            if bar is not None:
                fps = (self.counters["frames"] - frames0) / max(time.perf_counter() - t0, 1e-9)
                bar.update(data.numel())
                key = rollout.get(cfg.key_metric, float("nan"))
                bar.set_postfix({"fps": f"{fps:.0f}", cfg.key_metric: f"{key:.4g}"})
        if bar is not None:
            bar.close()

    def _next_batch(self, batches, where: str):
        try:
            return next(batches)
        except StopIteration:
            return None
        except Exception as e:  # a worker's NonFiniteError arrives wrapped, so match the text
            if isinstance(e, NonFiniteError) or "non-finite" in str(e):
                raise NonFiniteError(f"{e} (while collecting the batch for {where}); stopped, "
                                     f"the last good checkpoint is kept in {self.run_dir}") from e
            raise

    # -- update ----------------------------------------------------------------------------

    def _advantages(self, data: TensorDictBase) -> TensorDictBase:
        ppo = self.cfg.ppo
        nxt = data.get("next")
        valid = data.get((K.AGENTS, K.PRESENT), None)
        valid = torch.ones(data.get(ACTION_KEY).shape, dtype=torch.bool) if valid is None else valid
        overridden = nxt.get((K.AGENTS, K.OVERRIDDEN), None)
        if overridden is not None:  # the step that produced next overrode these robots' actions
            valid = valid & ~overridden
        data.set(VALID_KEY, valid)
        if ppo.bootstrap_terminal:
            nxt.set("terminated", torch.zeros_like(nxt.get("terminated")))
        with torch.no_grad():
            self.gae(data)
            if ppo.critic_target == "discounted_return":
                self.mc(data)
        adv = data.get(ADVANTAGE_KEY)
        if ppo.normalize_advantage:
            m = valid.unsqueeze(-1).expand_as(adv)
            mean, std = adv[m].mean(), adv[m].std()
            if std > ppo.advantage_min_std:
                data.set(ADVANTAGE_KEY, (adv - mean) / std.clamp_min(1e-8))
        return data

    def _update(self, data: TensorDictBase, where: str) -> dict[str, float]:
        ppo = self.cfg.ppo
        data = self._advantages(data)
        stats = {"advantage_std": float(data.get(ADVANTAGE_KEY).std()),
                 "explained_variance": _explained_variance(data)}
        flat = data.reshape(-1)  # [B*T]; agents [B*T, N]
        stats.update(self._actor_phase(flat, ppo, where))
        stats.update(self._critic_phase(flat, ppo, where))
        stats["lr_actor"] = self.opt_actor.param_groups[0]["lr"]
        stats["lr_critic"] = self.opt_critic.param_groups[0]["lr"]
        return stats

    def _actor_phase(self, flat, ppo: PPOConfig, where: str) -> dict[str, float]:
        acc: dict[str, list[float]] = {}
        epochs = 0
        for epoch in range(ppo.actor_epochs):
            kls = []
            for idx in _minibatches(flat.shape[0], ppo.actor_minibatch):
                out = self.loss(flat[idx])
                loss = out["loss_objective"] + out["loss_entropy"]
                _check_loss(loss, f"actor loss (loss_objective + loss_entropy), epoch {epoch + 1}"
                            f" of {where}", self.run_dir)
                self.opt_actor.zero_grad()
                loss.backward()
                gn = _clip(self.policy.parameters(), ppo.max_grad_norm)
                self.opt_actor.step()
                kls.append(float(out["kl_approx"].detach()))
                for name in ("loss_objective", "loss_entropy", "clip_fraction", "kl_approx"):
                    acc.setdefault(name, []).append(float(out[name].detach()))
                acc.setdefault("grad_norm_actor", []).append(gn)
            epochs += 1
            if ppo.kl_stop is not None and float(np.mean(kls)) > ppo.kl_stop:
                break
        stats = {k: float(np.mean(v)) for k, v in acc.items()}
        stats["actor_epochs"] = epochs
        stats["entropy"] = self._entropy(flat)
        return stats

    def _critic_phase(self, flat, ppo: PPOConfig, where: str) -> dict[str, float]:
        losses, norms = [], []
        for epoch in range(ppo.critic_epochs):
            for idx in _minibatches(flat.shape[0], ppo.critic_minibatch):
                mb = flat[idx]
                value_loss, _, _ = self.loss.loss_critic(mb)  # [mb, N, 1], unreduced
                loss = masked_mean(value_loss, mb.get(VALID_KEY))
                _check_loss(loss, f"critic loss, epoch {epoch + 1} of {where}", self.run_dir)
                self.opt_critic.zero_grad()
                loss.backward()
                norms.append(_clip(self.critic.parameters(), ppo.max_grad_norm))
                self.opt_critic.step()
                losses.append(float(loss.detach()))
        return {"loss_critic": float(np.mean(losses)), "grad_norm_critic": float(np.mean(norms))}

    def _entropy(self, flat) -> float:
        """Shannon entropy of the current policy (base e) over valid robot-steps."""
        with torch.no_grad():
            ent = self.policy.get_dist(flat.select(OBS_KEY).clone()).entropy()
        return float(masked_mean(ent, flat.get(VALID_KEY)))

    # -- logging ---------------------------------------------------------------------------

    def _rollout_metrics(self, data: TensorDictBase) -> dict[str, float]:
        from swarm_rl.monitoring import credit_statistics, transition_metrics

        out = {k: float(v.mean()) for k, v in transition_metrics(data).items()}
        out.update({k: float(v) for k, v in credit_statistics(data).items()})
        reward = data.get(("next", *_REWARD_KEY))
        out["reward_std"] = float(reward.std())
        finished = self.episodes.update(data)
        self.counters["episodes"] += len(finished["length"])
        if finished["length"]:
            out["episode_length"] = float(np.mean(finished["length"]))
            out["episode_return"] = float(np.mean(finished["return"]))
        if finished["success"]:
            out["success_rate"] = float(np.mean(finished["success"]))
        return out

    def _log(self, data, rollout: dict, train_stats: dict) -> None:
        from swarm_rl.monitoring import positions_along_rod, rig_statistics

        cfg, step, u = self.cfg, self.counters["frames"], self.counters["updates"]
        self.logger.scalars("rollout", {**rollout, "episodes": self.counters["episodes"]}, step)
        self.logger.scalars("train", train_stats, step)
        rig = {k: float(v) for k, v in rig_statistics(data).items()}
        if rig:  # a rig backend's own metrics (swarm_rl.monitoring.RIG)
            self.logger.scalars("rig", rig, step)
        self.history.append({**self.counters, **{f"rollout/{k}": v for k, v in rollout.items()},
                             **{f"train/{k}": v for k, v in train_stats.items()}})
        if cfg.histogram_every and u % cfg.histogram_every == 0:
            self.logger.histogram("rollout/robot_position_along_rod", positions_along_rod(data), step)
        want_eval = cfg.eval_every and u % cfg.eval_every == 0
        want_render = cfg.render_every and u % cfg.render_every == 0
        if want_eval or want_render:
            self._evaluate(step, want_eval, want_render)

    def _evaluate(self, step: int, scalars: bool, frames: bool) -> None:
        from swarm_rl.evaluation import evaluate

        cfg = self.cfg
        if self._eval_env is None:
            self._eval_env = self.eval_env_factory(num_envs=max(1, cfg.eval_episodes),
                                                   seed=cfg.seed + 7)
        result = evaluate(group_policy(self.policy, self._eval_env), self._eval_env,
                          episodes=cfg.eval_episodes,
                          max_steps=cfg.eval_steps, render_frames=cfg.render_frames if frames else 0,
                          render_stride=cfg.render_stride)
        if scalars:
            self.logger.scalars("eval", result.summary(), step)
        if frames:
            self.logger.frames("eval/frames", result.frames, step)
            self.logger.video("eval/video", result.frames, step)


def _minibatches(n: int, size: int | None):
    if size is None or size >= n:
        yield slice(None)
        return
    perm = torch.randperm(n)
    for start in range(0, n, size):
        yield perm[start:start + size]


def _merge_groups(data: TensorDictBase, groups: tuple[str, ...]) -> TensorDictBase:
    """The batch with its agent groups merged into one ``"agents"`` group, robots concatenated in
    group order (root and ``"next"``): the shared policy and critic, the advantages, the losses
    and the metrics then run over every group's robots at once."""
    if groups == (K.AGENTS,):
        return data
    dim = data.batch_dims  # the robot dimension of the group sub-TensorDicts
    nxt = data.get("next")
    nxt = nxt.exclude(*groups).set(K.AGENTS, torch.cat([nxt.get(g) for g in groups], dim))
    data = data.exclude(*groups, "next").set(K.AGENTS, torch.cat([data.get(g) for g in groups], dim))
    return data.set("next", nxt)


def _explained_variance(data: TensorDictBase) -> float:
    value, target = data.get(VALUE_KEY), data.get(VALUE_TARGET_KEY)
    mask = data.get(VALID_KEY).unsqueeze(-1).expand_as(value)
    v, t = value[mask], target[mask]
    var = t.var()
    return float(1 - (t - v).var() / var) if var > 0 else float("nan")


def _clip(params, max_norm: float | None) -> float:
    params = [p for p in params if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(params, math.inf if max_norm is None else max_norm)
    return float(norm)


def _check_loss(loss: torch.Tensor, where: str, run_dir: Path) -> None:
    if not torch.isfinite(loss).all():
        raise NonFiniteError(f"non-finite {where}: {float(loss.detach())}; stopped, the last good "
                             f"checkpoint is kept in {run_dir}")
