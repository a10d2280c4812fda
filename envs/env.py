"""The batched TorchRL environment: B independent worlds of one task, robots as grouped agents.

``make_env`` builds a :class:`SwarmEnv` (``torchrl.envs.EnvBase``, batch ``[B]``) on top of the
physics engine, the perception and the task definitions of ``swarm_rl.envs``. It follows
TorchRL's multi-agent layout (``torchrl/envs/libs/vmas.py``): per-agent entries in a group
sub-TensorDict of batch ``[B, N]``, done flags at the root, and writes the full physical state
into every TensorDict so that credit transforms can re-simulate without touching the env.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from swarm_rl import keys as K
from swarm_rl.envs.model import SimModel
from swarm_rl.envs.physics import N_ACTIONS, PhysicsParams, step
from swarm_rl.envs.sensing import observe
from swarm_rl.envs.tasks import Task, task_class, wrap_angle

__all__ = ["SwarmEnv", "make_env", "PHYSICS_PRESETS"]

PHYSICS_PRESETS = ("reference", "experiment")


def make_env(task: str, *, n_agents: int, num_envs: int = 1, seed: int | None = None,
             **options) -> "SwarmEnv":
    """Build a :class:`SwarmEnv` for the task named ``task`` ("rotation", "transport",
    "multi_rod": :data:`swarm_rl.envs.tasks.TASKS`).

    Options are the task config's fields (:class:`~swarm_rl.envs.tasks.RotationConfig`,
    ``TransportConfig``, ``MultiRodConfig``: ``max_steps``, ``obstacles``, ``arena``,
    ``success``, ``n_rods``, ``group_map``, ...), ``physics`` (the preset, "reference" or
    "experiment") and any :class:`~swarm_rl.envs.physics.PhysicsParams` field (the task's
    ``physics_defaults``, e.g. ``fr_rod`` of MODEL.md §8, apply unless given). An unknown task
    or option is a ValueError listing the valid ones.
    """
    cls = task_class(task)
    config_cls = cls.config_class
    config_names = set(config_cls.option_names())
    physics_names = {f.name for f in dataclasses.fields(PhysicsParams)} - {"name"}
    unknown = sorted(set(options) - config_names - physics_names - {"physics"})
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for task {task!r}; valid options: "
                         f"{sorted(config_names)}, 'physics' {list(PHYSICS_PRESETS)}, and the "
                         f"PhysicsParams fields {sorted(physics_names)}")
    preset = options.pop("physics", "reference")
    if preset not in PHYSICS_PRESETS:
        raise ValueError(f"physics must be one of {list(PHYSICS_PRESETS)}, got {preset!r}")
    overrides = {**cls.physics_defaults,
                 **{k: options.pop(k) for k in list(options) if k in physics_names}}
    params = getattr(PhysicsParams, preset)(**overrides)
    config = config_cls(n_agents=n_agents, **options)
    return SwarmEnv(cls(config, params.rod_length_um, params.n_beads), params,
                    num_envs=num_envs, seed=seed)


class SwarmEnv(EnvBase):
    """B worlds of one task (see :func:`make_env`), stepped together in one physics call.

    Keys (B envs, N robots, R rods, K obstacle points; names in ``swarm_rl.keys``), per agent
    group (``"agents"``, or ``"team0"``... with ``group_map="teams"``):
    ``observation`` float32 [B, N, obs], ``action`` Categorical(4) [B, N], ``reward`` float32
    [B, N, 1] (the team reward of MODEL.md §4.3, also kept as ``team_reward``), ``present``,
    ``touch``, ``overridden`` bool [B, N], ``rod_distance`` float32 [B, N], ``applied_action``
    int64 [B, N] (what the physics ran: after malfunction transforms and the arena override;
    0 at reset), ``team`` int64 [B, N] (multi_rod). At the root: ``done``/``terminated``/
    ``truncated`` bool [B, 1]; ``performance`` float32 [B, R] of the step just taken;
    ``success`` bool [B, 1] (transport); ``("state", ...)``: ``robots`` float64 [B, N, 3],
    ``rods`` [B, R, 3], ``target`` [B, 3], ``obstacles`` [B, K, 2], ``sense`` float32 [B, R],
    ``noise_key`` int64 [B] (the int64 view of the uint64 physics key of the step that led
    here; 0 at reset and for noiseless steps).

    ``env.reset(td, set_state=True)`` with ``("state", "robots")`` and ``("state", "rods")``
    (optionally ``target``, ``obstacles``, ``sense``, and on the bare env the group's
    ``present``) starts the marked envs (all, or those flagged by ``"_reset"``) exactly there;
    a plain ``env.reset(td)`` does the same with TorchRL's FutureWarning, collectors' automatic
    resets never do. ``step`` ignores the state in its input: the env keeps its own. Each env
    has its own ``numpy.random.Generator`` (start configurations and noise keys), spawned from
    the seed, so a partial reset leaves the other envs' streams alone.
    """

    _supports_set_state = True

    def __init__(self, task: Task, params: PhysicsParams, *, num_envs: int = 1,
                 seed: int | None = None):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        self.task = task
        self.config = task.config
        self.params = params
        self.num_envs = num_envs
        self.n_agents = task.config.n_agents
        self.n_rods = task.n_rods
        self._groups = task.agent_groups()  # [(name, robot slice)]
        self.group_map = {name: list(range(sl.start, sl.stop)) for name, sl in self._groups}
        self._has_obstacles = task.n_obstacles > 0
        self._see_obstacles = self._has_obstacles and task.config.obstacle_vision
        self._sense_in_obs = task.has_sense and task.config.sense_in_obs
        self._team_rod = task.team if task.n_rods > 1 else None  # (N,) rod of each robot
        self.obs_dim = task.config.cones * (2 + task.has_target + self._see_obstacles) + self._sense_in_obs
        self._make_specs()
        self._alloc_state()
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b, r, k = self.num_envs, self.n_rods, self.task.n_obstacles
        obs, act, rew = {}, {}, {}
        for name, sl in self._groups:
            n = sl.stop - sl.start
            agent = {
                K.OBSERVATION: Unbounded((b, n, self.obs_dim), dtype=torch.float32),
                K.PRESENT: Categorical(2, (b, n), dtype=torch.bool),
                K.TOUCH: Categorical(2, (b, n), dtype=torch.bool),
                K.OVERRIDDEN: Categorical(2, (b, n), dtype=torch.bool),
                K.ROD_DISTANCE: Unbounded((b, n), dtype=torch.float32),
                K.APPLIED_ACTION: Categorical(N_ACTIONS, (b, n), dtype=torch.int64),
                K.TEAM_REWARD: Unbounded((b, n, 1), dtype=torch.float32),
            }
            if self.task.has_sense:
                agent[K.TEAM] = Categorical(r, (b, n), dtype=torch.int64)
            obs[name] = Composite(agent, shape=(b, n))
            act[name] = Composite({K.ACTION: Categorical(N_ACTIONS, (b, n), dtype=torch.int64)},
                                  shape=(b, n))
            rew[name] = Composite({K.REWARD: Unbounded((b, n, 1), dtype=torch.float32)}, shape=(b, n))
        state = {K.ROBOTS[1]: Unbounded((b, self.n_agents, 3), dtype=torch.float64),
                 K.RODS[1]: Unbounded((b, r, 3), dtype=torch.float64),
                 K.NOISE_KEY[1]: Unbounded((b,), dtype=torch.int64)}
        if self.task.has_target:
            state[K.TARGET[1]] = Unbounded((b, 3), dtype=torch.float64)
        if self._has_obstacles:
            state[K.OBSTACLES[1]] = Unbounded((b, k, 2), dtype=torch.float64)
        if self.task.has_sense:
            state[K.SENSE[1]] = Bounded(-1.0, 1.0, (b, r), dtype=torch.float32)
        obs[K.STATE] = Composite(state, shape=(b,))
        obs[K.PERFORMANCE] = Unbounded((b, r), dtype=torch.float32)
        if self.task.terminates:
            obs[K.SUCCESS] = Categorical(2, (b, 1), dtype=torch.bool)
        self.observation_spec = Composite(obs, shape=(b,))
        # The physical state is also TorchRL "state" (like PendulumEnv's): reset(td, set_state=True)
        # honours it, and TransformedEnv passes it through to _reset. step() ignores it: the env
        # keeps its own copy (and its generators), so a step always continues the env's world.
        self.state_spec = Composite({K.STATE: obs[K.STATE].clone()}, shape=(b,))
        self.action_spec = Composite(act, shape=(b,))
        self.reward_spec = Composite(rew, shape=(b,))
        flag = Categorical(2, (b, 1), dtype=torch.bool)
        self.done_spec = Composite({"done": flag, "terminated": flag.clone(), "truncated": flag.clone()},
                                   shape=(b,))

    # ------------------------------------------------------------------ state
    def _alloc_state(self) -> None:
        b, n, r = self.num_envs, self.n_agents, self.n_rods
        self._robots = np.zeros((b, n, 3))
        self._rods = np.zeros((b, r, 3))
        self._target = np.zeros((b, 3)) if self.task.has_target else None
        self._obstacles = np.zeros((b, self.task.n_obstacles, 2)) if self._has_obstacles else None
        self._sense = np.ones((b, r)) if self.task.has_sense else None
        self._present = np.ones((b, n), dtype=bool)
        self._steps = np.zeros(b, dtype=np.int64)
        self._noise_key = np.zeros(b, dtype=np.uint64)
        self._last_touch = np.zeros((b, n), dtype=bool)
        self._last_overridden = np.zeros((b, n), dtype=bool)
        self._started = False

    def _set_seed(self, seed: int | None) -> None:
        """One generator per env, spawned from ``seed`` (None: fresh OS entropy)."""
        children = np.random.SeedSequence(seed).spawn(self.num_envs)
        self._rngs = [np.random.default_rng(s) for s in children]

    def sim_model(self, n_substeps: int | None = None) -> SimModel:
        """The re-simulation model matching this env's physics and scoring; with ``n_substeps``
        the cheaper model of the same action duration in that many longer substeps
        (``PhysicsParams.coarse_params``). Recipes inject ``SimModelFactory`` instead."""
        params = self.params if n_substeps is None else self.params.coarse_params(n_substeps)
        return SimModel(params, self.task)

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = np.ones(self.num_envs, dtype=bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).numpy().copy()
        if not self._started:
            mask[:] = True  # the first reset starts every env
        given = bool(kwargs.get("set_state")) and tensordict is not None
        idx = np.flatnonzero(mask)
        # new arrays, never in-place writes: TensorDicts handed out earlier must not change
        robots, rods, present = self._robots.copy(), self._rods.copy(), self._present.copy()
        target = None if self._target is None else self._target.copy()
        obstacles = None if self._obstacles is None else self._obstacles.copy()
        sense = None if self._sense is None else self._sense.copy()
        starts = [self.task.start(self._rngs[i]) for i in idx]
        for i, s in zip(idx, starts):
            robots[i], rods[i], present[i] = s.robots, s.rods, True
            if target is not None:
                target[i] = s.target
            if obstacles is not None:
                obstacles[i] = s.obstacles
            if sense is not None:
                sense[i] = s.sense
        if given:
            robots, rods, target, obstacles, sense, present = self._given_state(
                tensordict, idx, robots, rods, target, obstacles, sense, present)
        self._robots, self._rods, self._present = robots, rods, present
        self._target, self._obstacles, self._sense = target, obstacles, sense
        self._steps = np.where(mask, 0, self._steps)
        self._noise_key = np.where(mask, np.uint64(0), self._noise_key)
        self._started = True
        zeros = np.zeros((self.num_envs, self.n_agents), dtype=np.int64)
        false = np.zeros((self.num_envs, 1), dtype=bool)
        return self._output(np.zeros((self.num_envs, self.n_rods)), zeros, zeros.astype(bool),
                            false, false, false, with_reward=False)

    def _given_state(self, td, idx, robots, rods, target, obstacles, sense, present):
        """Overwrite the marked envs' start with the state given in ``td`` (set_state=True)."""
        if K.ROBOTS not in td.keys(True) or K.RODS not in td.keys(True):
            raise KeyError(f"reset(td, set_state=True) needs {K.ROBOTS} and {K.RODS} in td")
        robots[idx] = self._take(td, K.ROBOTS, (self.n_agents, 3))[idx]
        rods[idx] = self._take(td, K.RODS, (self.n_rods, 3))[idx]
        if target is not None and K.TARGET in td.keys(True):
            target[idx] = self._take(td, K.TARGET, (3,))[idx]
        if obstacles is not None and K.OBSTACLES in td.keys(True):
            obstacles[idx] = self._take(td, K.OBSTACLES, obstacles.shape[1:])[idx]
        if sense is not None and K.SENSE in td.keys(True):
            sense[idx] = self._take(td, K.SENSE, (self.n_rods,))[idx]
        for name, sl in self._groups:
            if (name, K.PRESENT) in td.keys(True):
                present[idx, sl] = self._take(td, (name, K.PRESENT), (sl.stop - sl.start,))[idx]
        return robots, rods, target, obstacles, sense, present

    def _take(self, td, key, shape) -> np.ndarray:
        value = td.get(key).detach().cpu().numpy()
        if value.shape != (self.num_envs, *shape):
            raise ValueError(f"reset: {key} must have shape {(self.num_envs, *shape)}, got {value.shape}")
        if value.dtype != np.bool_ and not np.isfinite(value).all():
            raise ValueError(f"reset: {key} contains NaN or inf")
        return value

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._started:
            raise RuntimeError("SwarmEnv.step called before reset()")
        if len(self._groups) == 1:
            actions = tensordict.get((self._groups[0][0], K.ACTION)).numpy()
        else:
            actions = np.concatenate([tensordict.get((name, K.ACTION)).numpy()
                                      for name, _ in self._groups], axis=1)
        overridden = np.zeros_like(self._present)
        if self.config.arena:
            actions, overridden = self._arena_override(actions)
            overridden &= self._present
        applied = np.where(self._present, actions, 0)  # a new int64 array
        keys = None
        if self.config.noise:  # one 64-bit key per env from that env's own generator
            keys = self._draw_keys()
        robots, rods = step(self._robots, self._rods, applied, self.params, None, self._present,
                            self._obstacles, noise_keys=keys)
        perf = self.task.performance(self._rods, rods, target=self._target, sense=self._sense)
        self._robots, self._rods = robots, rods
        self._noise_key = np.zeros(self.num_envs, dtype=np.uint64) if keys is None else keys
        self._steps = self._steps + 1
        if self.task.terminates:
            success = self.task.success(rods, target=self._target)[:, None]
        else:
            success = np.zeros((self.num_envs, 1), dtype=bool)
        truncated = (self._steps >= self.config.max_steps)[:, None] & ~success
        return self._output(perf, applied, overridden, success, success, truncated)

    def _draw_keys(self) -> np.ndarray:
        """(B,) uint64: a nonzero 64-bit noise key per env from its own generator (0 marks a
        noiseless step in ``noise_key``; a zero draw is drawn again)."""
        keys = np.fromiter((rng.bit_generator.random_raw() for rng in self._rngs), dtype=np.uint64,
                           count=self.num_envs)
        for i in np.flatnonzero(keys == 0):
            while keys[i] == 0:
                keys[i] = self._rngs[i].bit_generator.random_raw()
        return keys

    def _arena_override(self, actions: np.ndarray):
        """Lab arena: robots within the margin of the field's edge (or outside) turn towards the
        field centre, then drive forward once heading within the tolerance (paper Methods)."""
        cfg = self.config
        half = np.array(cfg.arena_size_um) / 2.0 - cfg.arena_margin_um
        rel = self._robots[..., :2]  # the field is centred on the origin (the start rod)
        outside = (np.abs(rel) > half).any(-1)
        delta = wrap_angle(np.arctan2(-rel[..., 1], -rel[..., 0]) - self._robots[..., 2])
        steer = np.where(np.abs(delta) <= cfg.arena_heading_tol_rad, 1, np.where(delta > 0, 2, 3))
        return np.where(outside, steer, actions), outside

    # ------------------------------------------------------------------ output
    def _output(self, perf, applied, overridden, success, terminated, truncated,
                with_reward: bool = True) -> TensorDictBase:
        """Observe the current state and pack everything into the output TensorDict."""
        team = None if self._team_rod is None else self._team_rod
        obs, touch, dist = observe(self._robots, self._rods, cones=self.config.cones,
                                   cone_angle=self.config.cone_angle_rad, target=self._target,
                                   obstacles=self._obstacles if self._see_obstacles else None,
                                   present=self._present, team=team,
                                   rod_length_um=self.params.rod_length_um,
                                   n_beads=self.params.n_beads, return_distance=True)
        if self._sense_in_obs:  # (B, N, 1): the robot's team sense, last input
            obs = np.concatenate([obs, self._sense[:, self._team_rod, None].astype(np.float32)], -1)
        self._last_touch, self._last_overridden = touch, overridden
        robot_perf = perf if self._team_rod is None else perf[:, self._team_rod]  # (B, 1|N)
        reward = ((self.config.reward_scale * robot_perf) * self._present).astype(np.float32)
        reward = torch.from_numpy(reward[..., None])
        out = {
            "done": torch.from_numpy(terminated | truncated),
            "terminated": torch.from_numpy(terminated.copy()),
            "truncated": torch.from_numpy(truncated.copy()),
            K.PERFORMANCE: torch.from_numpy(perf.astype(np.float32)),
            K.STATE: self._state_td(),
        }
        if self.task.terminates:
            out[K.SUCCESS] = torch.from_numpy(success.copy())
        per_agent = {K.OBSERVATION: torch.from_numpy(obs), K.TOUCH: torch.from_numpy(touch),
                     K.PRESENT: torch.from_numpy(self._present.copy()),
                     K.OVERRIDDEN: torch.from_numpy(np.ascontiguousarray(overridden)),
                     K.ROD_DISTANCE: torch.from_numpy(dist.astype(np.float32)),
                     K.APPLIED_ACTION: torch.from_numpy(np.ascontiguousarray(applied, dtype=np.int64)),
                     K.TEAM_REWARD: reward}
        if with_reward:  # rewards belong to steps only (TorchRL's reset contract)
            per_agent[K.REWARD] = reward.clone()
        if self.task.has_sense:
            per_agent[K.TEAM] = torch.from_numpy(self.task.team).expand(self.num_envs, -1).clone()
        if len(self._groups) == 1:
            out[self._groups[0][0]] = TensorDict(per_agent,
                                                 batch_size=(self.num_envs, self.n_agents))
        else:
            for name, sl in self._groups:
                out[name] = TensorDict({key: v[:, sl] for key, v in per_agent.items()},
                                       batch_size=(self.num_envs, sl.stop - sl.start))
        return TensorDict(out, batch_size=self.batch_size)

    def _state_td(self) -> TensorDict:
        state = {K.ROBOTS[1]: torch.from_numpy(self._robots.copy()),
                 K.RODS[1]: torch.from_numpy(self._rods.copy()),
                 K.NOISE_KEY[1]: torch.from_numpy(self._noise_key.view(np.int64).copy())}
        if self._target is not None:
            state[K.TARGET[1]] = torch.from_numpy(self._target.copy())
        if self._obstacles is not None:
            state[K.OBSTACLES[1]] = torch.from_numpy(self._obstacles.copy())
        if self._sense is not None:
            state[K.SENSE[1]] = torch.from_numpy(self._sense.astype(np.float32))
        return TensorDict(state, batch_size=self.batch_size)

    # ------------------------------------------------------------------ rendering
    def render(self, index: int = 0, **kwargs) -> np.ndarray:
        """RGB uint8 frame (H, W, 3) of env ``index`` (OpenCV drawing; see
        :func:`swarm_rl.envs.render.render_frame` for the keyword options)."""
        from swarm_rl.envs.render import render_frame

        if not 0 <= index < self.num_envs:
            raise IndexError(f"index must be in [0, {self.num_envs}), got {index}")
        arena = self.config.arena_size_um if self.config.arena else None
        return render_frame(
            self._robots[index], self._rods[index],
            target=None if self._target is None else self._target[index],
            obstacles=None if self._obstacles is None else self._obstacles[index],
            present=self._present[index], team=self.task.team if self.n_rods > 1 else None,
            sense=None if self._sense is None else self._sense[index], arena_size_um=arena,
            touch=self._last_touch[index], overridden=self._last_overridden[index],
            rod_length_um=self.params.rod_length_um, n_beads=self.params.n_beads, **kwargs)

    def __repr__(self) -> str:
        return (f"SwarmEnv(task={self.task.name!r}, num_envs={self.num_envs}, n_agents={self.n_agents}, "
                f"n_rods={self.n_rods}, physics={self.params.name!r}, obs_dim={self.obs_dim})")
