"""Reward transforms: counterfactual credit (MODEL.md §4.2), team rewards (§4.3), torque reward (§4.4).

They sit between the env and the collector. Each is a TorchRL ``Transform`` overriding ``_step``:
it reads the pre-step state from the root TensorDict and the post-step state from the next one,
writes ``("agents", "reward")`` and keeps the env's own reward under ``("agents", "team_reward")``.
The physics model used for re-simulation is injected (:class:`ResimModel`), never taken from the
env: the transform asks it for the performances of a :class:`CounterfactualRequest` (one start
state per env, these candidate removals), so the same transform runs on the simulator and the rig.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, Protocol, get_args, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from swarm_rl import keys as K
from swarm_rl.angles import wrap_angle

__all__ = [
    "ResimModel",
    "CounterfactualRequest",
    "CounterfactualWorlds",
    "CreditConfig",
    "CreditResult",
    "counterfactual_credit",
    "CounterfactualCredit",
    "TeamReward",
    "TorqueReward",
    "REWARD_SCHEMES",
    "make_reward",
    "N_CANDIDATES",
    "P_VIRTUAL",
    "RESCALED",
    "COMPUTED",
]

Candidates = Literal["touch", "near", "all"]
Removal = Literal["remove", "passive"]
NoiseMode = Literal["zero", "replay"]
Selection = Literal["team", "close", "touch"]

# Credit statistics, under the root sub-TensorDict ``"credit"`` (keys.CREDIT), batch [B].
N_CANDIDATES = (K.CREDIT, "n_candidates")  # int64 [B]: robots re-simulated without them
P_VIRTUAL = (K.CREDIT, "p_virtual")  # float32 [B, R]: noiseless re-simulated performance P^v
RESCALED = (K.CREDIT, "rescaled")  # bool [B, R]: c_i used the P/P^v rescaling (no guard fallback)
COMPUTED = (K.CREDIT, "computed")  # bool [B]: re-simulations ran (not success, not all stationary)

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class CounterfactualRequest:
    """What the credit transform asks a model for, for one step of A envs (those with credit to
    compute): each env's start state and the candidate removals. numpy arrays; N robots, R rods,
    K obstacle points, C removals.

    The model answers with the performance (MODEL.md §4.1) of each env's *virtual* world (the
    real step re-run noiselessly, or with the real step's noise under ``noise_keys``) and of each
    removal's world (the same with one robot removed or passive); see :class:`ResimModel`.
    """

    robots: np.ndarray
    """(A, N, 3) float64: the pre-step robots, x_um, y_um, theta_rad."""
    rods: np.ndarray
    """(A, R, 3) float64: the pre-step rods, X_um, Y_um, phi_rad."""
    actions: np.ndarray
    """(A, N) int64: the actions the physics ran."""
    present: np.ndarray
    """(A, N) bool: robots in the world (absent robots take no part)."""
    removed_env: np.ndarray
    """(C,) int64: the env (index into A) of each removal, ascending."""
    removed_robot: np.ndarray
    """(C,) int64: the robot of each removal (present in its env)."""
    removal: Removal = "remove"
    """``"remove"``: the robot leaves the world; ``"passive"``: it stays with action 0."""
    obstacles: np.ndarray | None = None
    """(A, K, 2) float64 fixed points, um, or None."""
    target: np.ndarray | None = None
    """(A, 3) float64 target segment (transport), or None."""
    sense: np.ndarray | None = None
    """(A, R) commanded rotation sense per rod (multi-rod), or None."""
    noise_keys: np.ndarray | None = None
    """(A,) the real step's noise keys to replay (uint64, or their int64 view), or None:
    noiseless re-simulations."""

    def __post_init__(self) -> None:
        a, n = self.present.shape
        if self.robots.shape[:2] != (a, n) or self.actions.shape != (a, n) or self.rods.shape[0] != a:
            raise ValueError(f"CounterfactualRequest: robots {self.robots.shape}, rods "
                             f"{self.rods.shape}, actions {self.actions.shape} and present "
                             f"{self.present.shape} must agree on (A, N)")
        if self.removed_env.shape != self.removed_robot.shape or self.removed_env.ndim != 1:
            raise ValueError("CounterfactualRequest: removed_env and removed_robot must be (C,) each")
        if len(self.removed_env) and (np.diff(self.removed_env) < 0).any():
            raise ValueError("CounterfactualRequest: removed_env must be ascending")
        if self.removal not in get_args(Removal):
            raise ValueError(f"removal must be one of {get_args(Removal)}, got {self.removal!r}")

    @property
    def n_worlds(self) -> int:
        """A virtual worlds plus C removal worlds."""
        return len(self.present) + len(self.removed_env)

    def worlds(self) -> CounterfactualWorlds:
        """The request laid out as W = A + C worlds, env by env (each env's virtual world, then
        its removals), so that worlds sharing a start state are adjacent."""
        n_env = len(self.present)
        counts = np.bincount(self.removed_env, minlength=n_env) + 1  # (A,) worlds per env
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # (A + 1,)
        env_of = np.repeat(np.arange(n_env), counts)  # (W,)
        virtual = np.zeros(len(env_of), bool)
        virtual[starts[:-1]] = True
        rows = np.flatnonzero(~virtual)  # removal c's world (removals are in env order)
        present = self.present[env_of]  # fancy indexing copies
        actions = np.asarray(self.actions[env_of], np.int64)
        if self.removal == "remove":
            present[rows, self.removed_robot] = False
        else:
            actions[rows, self.removed_robot] = 0
        sel = (lambda a: None if a is None else np.ascontiguousarray(a[env_of]))
        return CounterfactualWorlds(
            robots=np.ascontiguousarray(self.robots[env_of], dtype=np.float64),
            rods=np.ascontiguousarray(self.rods[env_of], dtype=np.float64),
            actions=actions, present=present, obstacles=sel(self.obstacles),
            target=sel(self.target), sense=sel(self.sense), noise_keys=sel(self.noise_keys),
            env_starts=starts, virtual_rows=starts[:-1], removal_rows=rows)


@dataclass(frozen=True)
class CounterfactualWorlds:
    """A :class:`CounterfactualRequest` as W = A + C worlds, env by env (``request.worlds()``):
    the arrays of the request with W in place of A, and where each world sits."""

    robots: np.ndarray  # (W, N, 3) float64
    rods: np.ndarray  # (W, R, 3) float64
    actions: np.ndarray  # (W, N) int64: a passive removal's robot set to 0
    present: np.ndarray  # (W, N) bool: a removed robot set to False
    obstacles: np.ndarray | None  # (W, K, 2)
    target: np.ndarray | None  # (W, 3)
    sense: np.ndarray | None  # (W, R)
    noise_keys: np.ndarray | None  # (W,)
    env_starts: np.ndarray
    """(A + 1,) int64: env a's worlds are rows env_starts[a] .. env_starts[a + 1] - 1, all from
    its one start state."""
    virtual_rows: np.ndarray  # (A,) int64: each env's virtual world
    removal_rows: np.ndarray  # (C,) int64: each removal's world

    def split(self, performance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-world performance (W, R) -> (virtual (A, R), removals (C, R)), float64."""
        perf = np.asarray(performance, np.float64).reshape(len(self.present), -1)
        return perf[self.virtual_rows], perf[self.removal_rows]


@runtime_checkable
class ResimModel(Protocol):
    """A model of the physics that the credit transform re-simulates with (the sim's ``SimModel``,
    or the rig backend's own). Arrays are numpy; A envs, C removals, R rods, W worlds.
    """

    records_noise: bool
    """Whether the model replays the noise of a recorded real step (``request.noise_keys``)."""

    def counterfactual_performance(self, request: CounterfactualRequest
                                   ) -> tuple[np.ndarray, np.ndarray]:
        """Performance of every env's virtual world (A, R) and of every removal's world (C, R),
        float64, scored as the env scores a real step. ``request.worlds()`` gives the worlds
        laid out env by env for a model that simulates them in one batch."""
        ...

    def success(self, rods: np.ndarray, *, target: np.ndarray) -> np.ndarray:
        """Whether the transport target is reached on rods (W, 1, 3), (W,) bool."""
        ...


@dataclass(frozen=True)
class CreditConfig:
    """Settings of the counterfactual reward (MODEL.md §4.2). Frozen; validated when built."""

    scale: float = 10.0
    """Prefactor on the credit c_i (the authors' ``CR_prefact``)."""
    candidates: Candidates = "touch"
    """Robots that get a re-simulation of their own: ``"touch"`` (post-step touch, as the authors),
    ``"near"`` (post-step rod distance <= ``cutoff_um``) or ``"all"`` present robots."""
    cutoff_um: float = 60.0
    """Rod-distance cutoff of ``"near"``, um (the authors' ``rew_cutoff``)."""
    removal: Removal = "remove"
    """``"remove"``: the candidate leaves the world (``non_ex``); ``"passive"``: it stays with
    action 0 (each candidate alone, not the authors' cumulative bug, MODEL.md §11 item 17)."""
    noise: NoiseMode = "zero"
    """``"zero"``: noiseless re-simulations (the authors' ``mixed``); ``"replay"``: re-simulations
    reuse the noise of the real step (``("state", "noise_key")`` of the next TensorDict; all keys
    0 = a noiseless real step, replayed noiseless); needs ``model.records_noise``."""
    touch_bonus: float | None = None
    """Added to every touching robot's reward; None = 0.1 when the task has a target (transport,
    ``CR_touch_rew``), else 0."""
    success_reward: float = 500.0
    """Every present robot's reward at the step the transport target is reached (``final_rew``)."""
    guard_ratio: float = 10.0
    """No rescaling (for all robots of that rod) when any |P^{\\i} / P^v| reaches this."""

    def __post_init__(self) -> None:
        for name, kind in (("candidates", Candidates), ("removal", Removal), ("noise", NoiseMode)):
            value = getattr(self, name)
            if value not in get_args(kind):
                raise ValueError(f"CreditConfig.{name} must be one of {get_args(kind)}, got {value!r}")
        for name in ("scale", "success_reward"):
            _check_finite(f"CreditConfig.{name}", getattr(self, name))
        if self.touch_bonus is not None:
            _check_finite("CreditConfig.touch_bonus", self.touch_bonus)
        for name in ("cutoff_um", "guard_ratio"):
            value = getattr(self, name)
            _check_finite(f"CreditConfig.{name}", value)
            if value <= 0:
                raise ValueError(f"CreditConfig.{name} must be > 0, got {value!r}")


def _check_finite(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def _replace(config, overrides: dict):
    """``dataclasses.replace`` that names the valid fields when an option is misspelled."""
    valid = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {type(config).__name__} option(s) {unknown}; valid: {sorted(valid)}")
    return dataclasses.replace(config, **overrides)


# ------------------------------------------------------------------------------------------------
# The batched counterfactual computation (numpy; the transform only marshals TensorDicts)


@dataclass
class CreditResult:
    """Output of :func:`counterfactual_credit`; B envs, N robots, R rods."""

    reward: np.ndarray  # float64 (B, N)
    p_virtual: np.ndarray  # float64 (B, R): P^v (0 where not computed)
    p_without: np.ndarray  # float64 (B, N): P^{\i} (P^v of the robot's rod for non-candidates)
    candidates: np.ndarray  # bool (B, N)
    rescaled: np.ndarray  # bool (B, R)
    computed: np.ndarray  # bool (B,)
    n_worlds: int  # worlds asked of the model: virtual + removals (0: no call)


def counterfactual_credit(model: ResimModel, config: CreditConfig, *, robots, rods, actions,
                          present, performance, candidates, touch, team=None, success=None,
                          obstacles=None, target=None, sense=None, noise_keys=None) -> CreditResult:
    """Per-robot counterfactual rewards of one step in B envs (MODEL.md §4.2), numpy in and out.

    robots (B, N, 3), rods (B, R, 3) are the pre-step state; actions (B, N) the actions the physics
    ran; present (B, N) bool; performance (B, R) the real step's P; candidates, touch (B, N) bool on
    the post-step state; team (B, N) int rod index (None: rod 0); success (B,) bool; obstacles
    (B, K, 2), target (B, 3), sense (B, R), noise_keys (B,) as the model takes them. All
    re-simulations (B_active virtual + one per candidate) go to the model in one
    :class:`CounterfactualRequest`.
    """
    n_env, n_rob = present.shape
    present = present.astype(bool)
    actions = np.asarray(actions)
    success = np.zeros(n_env, bool) if success is None else np.asarray(success, bool).reshape(n_env)
    team = np.zeros((n_env, n_rob), np.int64) if team is None else np.asarray(team, np.int64)
    perf = np.asarray(performance, np.float64).reshape(n_env, -1)  # (B, R)
    active = ~success & (np.where(present, actions, 0).sum(-1) > 0)  # §4.2 steps 1-2
    cand = np.asarray(candidates, bool) & present & active[:, None]

    # One start state per active env, one removal per candidate: the model packs the worlds.
    env_a = np.flatnonzero(active)  # (A,)
    cand_b, cand_i = np.nonzero(cand)  # (C,), (C,): env-major, so ascending in env
    n_a, n_c = len(env_a), len(cand_b)
    p_virtual = np.zeros_like(perf)
    p_cand = np.zeros(n_c)
    if n_a:
        request = _request(config, env_a, cand_b, cand_i, robots=robots, rods=rods,
                           actions=actions, present=present, obstacles=obstacles, target=target,
                           sense=sense, noise_keys=noise_keys)
        perf_v, perf_c = model.counterfactual_performance(request)  # (A, R), (C, R)
        n_rods = perf.shape[1]
        p_virtual[env_a] = np.asarray(perf_v, np.float64).reshape(n_a, n_rods)
        p_cand = np.asarray(perf_c, np.float64).reshape(n_c, n_rods)[np.arange(n_c),
                                                                     team[cand_b, cand_i]]

    credit, fallback, p_without = _credit(perf, p_virtual, p_cand, cand, cand_b, cand_i, team,
                                          config.guard_ratio)
    bonus = config.touch_bonus
    if bonus is None:
        bonus = 0.1 if target is not None else 0.0
    reward = config.scale * credit + bonus * np.asarray(touch, bool)
    reward = np.where(active[:, None], reward, 0.0)
    reward = np.where(success[:, None], config.success_reward, reward)
    reward = np.where(present, reward, 0.0)
    rescaled = ~fallback & active[:, None]
    return CreditResult(reward, p_virtual, p_without, cand, rescaled, active, n_a + n_c)


def _credit(perf, p_virtual, p_cand, cand, cand_b, cand_i, team, guard_ratio):
    r"""c_i of MODEL.md §4.2 step 5 from P (B, R), P^v (B, R) and the candidates' P^{\i} (C,).

    Returns credit (B, N), the guard's fallback flags (B, R) and P^{\i} (B, N).
    """
    # Per robot, on its own (team's) rod.  (B, N)
    p_real = np.take_along_axis(perf, team, 1)
    p_v = np.take_along_axis(p_virtual, team, 1)
    p_without = p_v.copy()  # non-candidates: P^{\i} := P^v
    p_without[cand_b, cand_i] = p_cand
    # The authors' guard (§11 item 19), per env and rod: P^v = 0, or any candidate with
    # |P^{\i} / P^v| >= guard_ratio, switches the rescaling off for all robots of that rod.
    fallback = p_virtual == 0  # (B, R)
    safe_v = np.where(p_v == 0, 1.0, p_v)
    big = cand & (p_v != 0) & (np.abs(p_without / safe_v) >= guard_ratio)
    fallback[np.nonzero(big)[0], team[big]] = True
    fall_i = np.take_along_axis(fallback, team, 1)
    # Rescaled branch as the fractional share P (P^v - P^{\i}) / P^v: exactly 0 for P^{\i} = P^v.
    credit = np.where(fall_i, p_real - p_without, p_real * (p_v - p_without) / safe_v)
    return credit, fallback, p_without


def _request(config, env_a, cand_b, cand_i, *, robots, rods, actions, present, obstacles,
             target, sense, noise_keys) -> CounterfactualRequest:
    """The :class:`CounterfactualRequest` of the active envs ``env_a`` (A,) and the candidates
    (``cand_b``, ``cand_i``) (C,), the candidates' envs as indices into ``env_a``."""
    sel = (lambda a: None if a is None else np.asarray(a)[env_a])
    keys = None
    if config.noise == "replay":
        if noise_keys is None:
            raise ValueError("noise='replay' needs ('state', 'noise_key') in the next TensorDict")
        keys = sel(noise_keys)
        if not keys.any():  # key 0 marks a noiseless real step (the env's convention)
            keys = None
    return CounterfactualRequest(
        robots=np.asarray(robots, np.float64)[env_a], rods=np.asarray(rods, np.float64)[env_a],
        actions=np.asarray(actions)[env_a], present=present[env_a],
        removed_env=np.searchsorted(env_a, cand_b).astype(np.int64),
        removed_robot=cand_i.astype(np.int64), removal=config.removal, obstacles=sel(obstacles),
        target=sel(target), sense=sel(sense), noise_keys=keys)


# ------------------------------------------------------------------------------------------------
# Transforms


def _np(value) -> np.ndarray | None:
    if value is None:
        return None
    return value.detach().cpu().numpy()


class _RewardTransform(Transform):
    """Shared plumbing: keep the env's reward as team reward, write the new one, register specs.

    ``group``: the agent group holding the robots, or several groups (e.g. ``tuple(env.group_map)``
    of the multi-rod task with ``group_map="teams"``) whose robots, concatenated in that order,
    are the robots of ``("state", "robots")``.
    """

    def __init__(self, group: str | tuple[str, ...] = K.AGENTS) -> None:
        super().__init__(in_keys=[], out_keys=[])
        groups = (group,) if isinstance(group, str) else tuple(group)
        if not groups or not all(isinstance(g, str) and g for g in groups):
            raise TypeError(f"group must be an agent group name or a tuple of them, got {group!r}")
        self.groups = groups

    def _agent(self, td: TensorDictBase, key: str):
        """A per-agent entry of all groups, concatenated over robots: [B, N, ...] (None if absent)."""
        parts = [td.get((g, key), None) for g in self.groups]
        if any(p is None for p in parts):
            return None
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def _rewards(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> np.ndarray:
        raise NotImplementedError

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        if len(batch) != 1:  # e.g. a ParallelEnv of batched envs, [workers, B]: flatten to [B]
            flat = self._step(tensordict.reshape(-1), next_tensordict.reshape(-1))
            return flat.reshape(batch)
        for g in self.groups:
            if next_tensordict.get((g, K.TEAM_REWARD), None) is None:
                next_tensordict.set((g, K.TEAM_REWARD), next_tensordict.get((g, K.REWARD)))
        reward = self._rewards(tensordict, next_tensordict)  # (B, N) over all groups
        start = 0
        for g in self.groups:
            old = next_tensordict.get((g, K.REWARD))  # [B, n, 1]
            part = reward[:, start:start + old.shape[1]]
            start += old.shape[1]
            next_tensordict.set((g, K.REWARD), torch.as_tensor(
                np.ascontiguousarray(part), dtype=old.dtype, device=old.device).reshape(old.shape))
        if start != reward.shape[1]:
            raise ValueError(f"groups {self.groups} hold {start} robots but the state has "
                             f"{reward.shape[1]}; pass every agent group, in the env's order")
        return next_tensordict

    def _stats_spec(self, observation_spec: Composite) -> Composite | None:
        return None

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        output_spec = super().transform_output_spec(output_spec)
        rewards = output_spec["full_reward_spec"]
        observations = output_spec["full_observation_spec"]
        for g in self.groups:
            reward_key, team_key = (g, K.REWARD), (g, K.TEAM_REWARD)
            if reward_key not in rewards.keys(True, True):
                raise KeyError(f"{type(self).__name__}: the env has no reward {reward_key}")
            if (team_key not in rewards.keys(True, True)
                    and team_key not in observations.keys(True, True)):
                rewards[team_key] = rewards[reward_key].clone()
        stats = self._stats_spec(observations)
        if stats is not None:
            observations[K.CREDIT] = stats
        return output_spec

    def _group_repr(self) -> str:
        return repr(self.groups[0] if len(self.groups) == 1 else self.groups)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(group={self._group_repr()})"


def _rod_count(td: TensorDictBase) -> int:
    return td.get(K.RODS).shape[-2]


def _team(transform: _RewardTransform, td: TensorDictBase, next_td: TensorDictBase,
          shape) -> np.ndarray:
    """Each robot's rod index (B, N); all 0 when the env writes no team (one rod)."""
    team = transform._agent(next_td, K.TEAM)
    if team is None:
        team = transform._agent(td, K.TEAM)
    return np.zeros(shape, np.int64) if team is None else _np(team).astype(np.int64)


def _success(next_td: TensorDictBase, model, rods_after, target) -> np.ndarray | None:
    success = next_td.get(K.SUCCESS, None)
    if success is not None:
        return _np(success).reshape(-1).astype(bool)
    if target is not None and model is not None:  # a backend that writes no success flag
        return np.asarray(model.success(rods_after, target=target), bool)
    return None


class CounterfactualCredit(_RewardTransform):
    """Counterfactual (difference) rewards by batched re-simulation (MODEL.md §4.2, paper eq. 6-7).

    Per step: the success reward for all (transport, target reached); zeros when every present
    robot chose "stationary"; otherwise one noiseless re-simulation of the whole swarm (P^v) and
    one per candidate robot without it (P^{\\i}), all B envs in a single request to the model
    (:class:`CounterfactualRequest`: W = B_active + candidates worlds), then c_i = P (P^v - P^{\\i})/P^v
    (or P - P^{\\i} under the authors' guard) and r_i = scale c_i (+ touch bonus in transport).
    In the multi-rod task every robot is credited on its own team's rod, and the authors' guard
    (defined for one rod) applies per env and rod.

    Reads (root): ``("state", "robots" | "rods" | "obstacles" | "target" | "sense")``,
    ``(group, "present")``, ``(group, "action")``; (next): ``(group, "applied_action")`` (preferred
    over the policy's action), ``(group, "touch" | "rod_distance" | "team")``, ``"performance"``,
    ``"success"``, ``("state", "noise_key")`` for ``noise="replay"``. Writes ``(group, "reward")``,
    ``(group, "team_reward")`` (the env's reward, unless the env wrote it already) and the
    ``"credit"`` statistics ``n_candidates``, ``p_virtual``, ``rescaled``, ``computed``.

    Args:
        model: the physics model to re-simulate with (:class:`ResimModel`), injected by the
            caller: the simulator's exact model or a cheaper one in fewer substeps (the credit
            is rescaled by P / P^v, so the model need not be exact over one action;
            ``benchmarks/credit.py`` measures the agreement), or the rig backend's.
        config: a :class:`CreditConfig`; keyword ``options`` override its fields.
        group: the agent group holding every robot, or the groups, in the env's order.
    """

    def __init__(self, model: ResimModel, config: CreditConfig | None = None, *,
                 group: str | tuple[str, ...] = K.AGENTS, **options) -> None:
        super().__init__(group)
        if not isinstance(model, ResimModel):
            raise TypeError("model must provide records_noise, counterfactual_performance() and "
                            f"success() (the ResimModel protocol), got {type(model).__name__}")
        config = _replace(config if config is not None else CreditConfig(), options)
        if config.noise == "replay" and not model.records_noise:
            raise ValueError(f"noise='replay' needs a model that replays recorded noise; "
                             f"{type(model).__name__} has records_noise=False (use noise='zero')")
        self.model = model
        self.config = config

    def _rewards(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> np.ndarray:
        result = self.compute(tensordict, next_tensordict)
        device = next_tensordict.device
        as_t = (lambda a, dtype: torch.as_tensor(a, dtype=dtype, device=device))
        next_tensordict.set(N_CANDIDATES, as_t(result.candidates.sum(-1), torch.int64))
        next_tensordict.set(P_VIRTUAL, as_t(result.p_virtual, torch.float32))
        next_tensordict.set(RESCALED, as_t(result.rescaled, torch.bool))
        next_tensordict.set(COMPUTED, as_t(result.computed, torch.bool))
        return result.reward

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> CreditResult:
        """The credit of one step from the root and next TensorDicts (batch [B]), without writing."""
        robots = _np(tensordict.get(K.ROBOTS))
        n_env, n_rob = robots.shape[:2]
        present = _np(self._agent(tensordict, K.PRESENT))
        present = np.ones((n_env, n_rob), bool) if present is None else present.astype(bool)
        actions = self._agent(next_tensordict, K.APPLIED_ACTION)
        if actions is None:
            actions = self._agent(tensordict, K.ACTION)
        target = _np(tensordict.get(K.TARGET, None))
        touch = _np(self._agent(next_tensordict, K.TOUCH)).astype(bool)
        return counterfactual_credit(
            self.model, self.config, robots=robots, rods=_np(tensordict.get(K.RODS)),
            actions=_np(actions).reshape(n_env, n_rob), present=present,
            performance=_np(next_tensordict.get(K.PERFORMANCE)).reshape(n_env, -1),
            candidates=self._candidates(next_tensordict, touch), touch=touch,
            team=_team(self, tensordict, next_tensordict, (n_env, n_rob)),
            success=_success(next_tensordict, self.model, _np(next_tensordict.get(K.RODS, None)),
                             target),
            obstacles=_np(tensordict.get(K.OBSTACLES, None)), target=target,
            sense=_np(tensordict.get(K.SENSE, None)),
            noise_keys=_np(next_tensordict.get(K.NOISE_KEY, None)))

    def _candidates(self, next_tensordict: TensorDictBase, touch: np.ndarray) -> np.ndarray:
        """(B, N) bool: the robots whose removal is re-simulated, by the configured rule, less
        the robots the boundary override moved (they stay in every re-simulated world, but
        their reward is dropped from training, so their own removal is not worth simulating)."""
        rule = self.config.candidates
        if rule == "touch":
            cand = np.asarray(touch, bool)
        elif rule == "all":
            cand = np.ones_like(touch, dtype=bool)
        else:
            distance = self._agent(next_tensordict, K.ROD_DISTANCE)
            if distance is None:
                raise KeyError(f"candidates='near' needs {K.ROD_DISTANCE!r} of groups "
                               f"{self.groups} in the next TensorDict")
            cand = _np(distance) <= self.config.cutoff_um
        overridden = self._agent(next_tensordict, K.OVERRIDDEN)
        return cand if overridden is None else cand & ~_np(overridden).astype(bool)

    def _stats_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        n_rods = observation_spec[K.RODS].shape[-2]
        device = observation_spec.device
        return Composite(
            n_candidates=Unbounded(shape=batch, dtype=torch.int64, device=device),
            p_virtual=Unbounded(shape=(*batch, n_rods), dtype=torch.float32, device=device),
            rescaled=Categorical(2, shape=(*batch, n_rods), dtype=torch.bool, device=device),
            computed=Categorical(2, shape=batch, dtype=torch.bool, device=device),
            shape=batch, device=device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        n_rods = _rod_count(tensordict_reset)
        device = tensordict_reset.device
        stats = TensorDict(
            n_candidates=torch.zeros(batch, dtype=torch.int64, device=device),
            p_virtual=torch.zeros((*batch, n_rods), dtype=torch.float32, device=device),
            rescaled=torch.zeros((*batch, n_rods), dtype=torch.bool, device=device),
            computed=torch.zeros(batch, dtype=torch.bool, device=device),
            batch_size=batch, device=device)
        tensordict_reset.set(K.CREDIT, stats)
        return tensordict_reset

    def __repr__(self) -> str:
        return (f"CounterfactualCredit(model={self.model!r}, group={self._group_repr()}, "
                f"{self.config})")


class TeamReward(_RewardTransform):
    """Team rewards (MODEL.md §4.3): r_i = factor * P * s_i, with P the performance of the robot's
    (team's) rod and s_i = 1 (``"team"``), rod distance <= ``cutoff_um`` (``"close"``) or touch
    (``"touch"``). When the env reports ``"success"`` (transport), every present robot gets
    ``success_reward`` at that step, as under :class:`CounterfactualCredit` (None: no success
    reward, only factor * P, which is the env's own team reward). The authors defined team
    rewards for rotation only (MODEL.md §4.3).
    """

    def __init__(self, factor: float = 100.0, selection: Selection = "team", *,
                 cutoff_um: float = 60.0, success_reward: float | None = 500.0,
                 group: str | tuple[str, ...] = K.AGENTS) -> None:
        super().__init__(group)
        if selection not in get_args(Selection):
            raise ValueError(f"selection must be one of {get_args(Selection)}, got {selection!r}")
        for name, value in (("factor", factor), ("cutoff_um", cutoff_um)):
            _check_finite(name, value)
        if success_reward is not None:
            _check_finite("success_reward", success_reward)
            success_reward = float(success_reward)
        self.factor, self.selection = float(factor), selection
        self.cutoff_um, self.success_reward = float(cutoff_um), success_reward

    def _rewards(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> np.ndarray:
        perf = _np(next_tensordict.get(K.PERFORMANCE)).astype(np.float64)
        n_env = perf.shape[0]
        present = _np(self._agent(tensordict, K.PRESENT))
        if self.selection == "touch":
            select = _np(self._agent(next_tensordict, K.TOUCH)).astype(bool)
        elif self.selection == "close":
            select = _np(self._agent(next_tensordict, K.ROD_DISTANCE)) <= self.cutoff_um
        else:
            select = np.ones(_np(tensordict.get(K.ROBOTS)).shape[:2], bool)
        team = _team(self, tensordict, next_tensordict, select.shape)
        reward = self.factor * np.take_along_axis(perf.reshape(n_env, -1), team, 1) * select
        success = _success(next_tensordict, None, None, None)
        if success is not None and self.success_reward is not None:
            reward = np.where(success[:, None], self.success_reward, reward)
        return reward if present is None else np.where(present, reward, 0.0)

    def __repr__(self) -> str:
        return (f"TeamReward(factor={self.factor}, selection={self.selection!r}, "
                f"group={self._group_repr()})")


class TorqueReward(_RewardTransform):
    """The paper's hand-designed "torque" reward (MODEL.md §4.4), on the post-step state:
    r_i = gate_i * touch_i * (wrap(dphi) / 2 pi) * tau_i with tau_i = cos(theta_i)(Y - y_i)
    - sin(theta_i)(X - x_i), the signed geometric torque (um) about the robot's (team's) rod, and
    gate_i = the rod seen in the central rod cone(s) (cones (K+1)//2 .. (K+2)//2, 1-based, of the
    rod block). Only the observation layout is needed: ``cones`` per block and the rod block's
    index (1: after the robots block).
    """

    def __init__(self, cones: int = 5, rod_block: int = 1, *,
                 group: str | tuple[str, ...] = K.AGENTS) -> None:
        super().__init__(group)
        for name, value, low in (("cones", cones, 1), ("rod_block", rod_block, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        self.cones, self.rod_block = cones, rod_block

    def _rewards(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> np.ndarray:
        obs = _np(self._agent(next_tensordict, K.OBSERVATION))  # (B, N, obs)
        start = self.rod_block * self.cones
        lo, hi = (self.cones + 1) // 2 - 1, (self.cones + 2) // 2  # 0-based, hi exclusive
        if obs.shape[-1] < start + self.cones:
            raise ValueError(f"observation of size {obs.shape[-1]} has no rod block {self.rod_block} "
                             f"of {self.cones} cones")
        gate = obs[..., start + lo:start + hi].sum(-1) > 0
        robots = _np(next_tensordict.get(K.ROBOTS)).astype(np.float64)  # (B, N, 3)
        rods_after = _np(next_tensordict.get(K.RODS)).astype(np.float64)  # (B, R, 3)
        rods_before = _np(tensordict.get(K.RODS)).astype(np.float64)
        team = _team(self, tensordict, next_tensordict, robots.shape[:2])
        rod = np.take_along_axis(rods_after, team[..., None], 1)  # (B, N, 3): each robot's rod
        turns = wrap_angle(rods_after[..., 2] - rods_before[..., 2]) / _TWO_PI  # (B, R), turns
        theta = robots[..., 2]
        tau = (np.cos(theta) * (rod[..., 1] - robots[..., 1])
               - np.sin(theta) * (rod[..., 0] - robots[..., 0]))  # (B, N), um
        touch = _np(self._agent(next_tensordict, K.TOUCH)).astype(bool)
        reward = gate * touch * np.take_along_axis(turns, team, 1) * tau
        present = _np(self._agent(tensordict, K.PRESENT))
        return reward if present is None else np.where(present, reward, 0.0)

    def __repr__(self) -> str:
        return (f"TorqueReward(cones={self.cones}, rod_block={self.rod_block}, "
                f"group={self._group_repr()})")


REWARD_SCHEMES = {"counterfactual": CounterfactualCredit, "team": TeamReward, "torque": TorqueReward}
"""Reward transforms by name, for recipes: ``make_reward(cfg.reward, model=..., **options)``."""


def make_reward(scheme: str, *, model: ResimModel | None = None, **options) -> _RewardTransform:
    """Build the reward transform called ``scheme`` (``"counterfactual"``, ``"team"``, ``"torque"``).

    ``model`` is needed by (and only passed to) ``"counterfactual"``; ``options`` go to the class.
    """
    if scheme not in REWARD_SCHEMES:
        raise ValueError(f"unknown reward scheme {scheme!r}; valid: {sorted(REWARD_SCHEMES)}")
    if scheme == "counterfactual":
        if model is None:
            raise ValueError("the 'counterfactual' reward needs a re-simulation model (model=...)")
        return CounterfactualCredit(model, **options)
    return REWARD_SCHEMES[scheme](**options)
