"""Deploying a trained policy on the simulator without the TorchRL env: the multi-rod demo's
``sim`` backend and the team-restricted cone perception it (and the rig backends) feed the policy.

:class:`SimBackend` satisfies ``swarm_rl.multirod.DemoBackend``: reset -> state, step(actions)
-> state, over the physics engine, starting from the multi_rod task's layout. N robots, R rods.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarm_rl.envs.physics import PhysicsParams, step
from swarm_rl.envs.sensing import observe
from swarm_rl.envs.tasks import MultiRodConfig, make_task

__all__ = ["SimBackend", "SimState", "ConeObserver", "LAB_ACTION_S"]

LAB_ACTION_S = 10.0
"""Duration of one action on the rig, s (the experiment preset's action; the reference preset's
0.9 time units stand for it, MODEL.md §0)."""


@dataclass(frozen=True)
class SimState:
    """What :class:`SimBackend` reports after a reset or an action: the fields of
    ``swarm_rl.multirod.DemoState`` (the simulated world does not import the core's demo module)."""

    robots: np.ndarray
    """(N, 3) float64: x_um, y_um, theta_rad (CCW from +x)."""
    rods: np.ndarray
    """(R, 3) float64: centre X_um, Y_um and axis angle phi_rad."""
    present: np.ndarray
    """(N,) bool: robots in the world."""
    time_s: float
    """Lab time since the start, s (one action is ``seconds_per_action``)."""


@dataclass(frozen=True)
class ConeObserver:
    """Cone observations of one world, each robot's rod block restricted to its team's rod.

    ``observer(robots (N, 3), rods (R, 3), present (N,), team (N,))`` -> (N, 2 * cones) float32:
    the robots block (every present robot) then the rod block (``sensing.observe`` with ``team``).
    """

    cones: int = 5
    """Cones per block (the rotation task's 5)."""
    cone_angle_rad: float = math.pi
    """Total cone angle, rad (the rotation task's 180 deg)."""
    rod_length_um: float = 96.0
    """Rod length, um (the physics preset's)."""
    n_beads: int = 60
    """Beads per rod (the physics preset's)."""

    def __call__(self, robots, rods, present, team) -> np.ndarray:
        obs, _ = observe(np.asarray(robots)[None], np.asarray(rods)[None], cones=self.cones,
                         cone_angle=self.cone_angle_rad, present=np.asarray(present, bool)[None],
                         team=np.asarray(team, np.int64), rod_length_um=self.rod_length_um,
                         n_beads=self.n_beads)
        return obs[0]


class SimBackend:
    """The physics engine as a demo backend: R rods on the x axis, one team grid around each.

    ``team_sizes`` (R,): robots placed around each rod, team by team (robot order), as the
    multi_rod task lays them out (rods vertical, ``rod_spacing_um`` apart, None: the task's
    default, at least 200 um). ``seed`` seeds the start layout and the thermal noise (``noise``
    False: deterministic steps). ``time_s`` advances ``seconds_per_action`` per action.
    """

    def __init__(self, params: PhysicsParams, team_sizes, *, rod_spacing_um: float | None = None,
                 seed: int = 0, noise: bool = True, seconds_per_action: float = LAB_ACTION_S) -> None:
        if not isinstance(params, PhysicsParams):
            raise TypeError(f"params must be a PhysicsParams, got {type(params).__name__}")
        sizes = tuple(team_sizes)
        if not sizes or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 1
                                for s in sizes):
            raise ValueError(f"team_sizes must be one positive int per rod, got {team_sizes!r}")
        if not (isinstance(seconds_per_action, (int, float)) and 0 < seconds_per_action < math.inf):
            raise ValueError(f"seconds_per_action must be a positive number, got {seconds_per_action!r}")
        config = MultiRodConfig(n_agents=sum(sizes), n_rods=len(sizes), teams=tuple(int(s) for s in sizes),
                                senses=(1,) * len(sizes), rod_spacing_um=rod_spacing_um)
        self.task = make_task("multi_rod", config, params.rod_length_um, params.n_beads)
        self.params = params
        self.rod_length_um = params.rod_length_um
        self.seed, self.noise, self.seconds_per_action = seed, bool(noise), float(seconds_per_action)
        self._rng = np.random.default_rng(seed)
        self._state = None
        self._actions = 0

    def _wrap(self, robots, rods, present) -> SimState:
        return SimState(robots=robots, rods=rods, present=present,
                         time_s=self._actions * self.seconds_per_action)

    def reset(self) -> SimState:
        """Start layout: robots (N, 3), rods (R, 3) of the multi_rod task, all present."""
        self._rng = np.random.default_rng(self.seed)
        start = self.task.start(self._rng)
        self._actions = 0
        self._state = self._wrap(start.robots.copy(), start.rods.copy(),
                                 np.ones(len(start.robots), dtype=bool))
        return self._state

    def step(self, actions) -> SimState:
        """One action (``params.n_substeps`` substeps) of every robot: actions (N,) ints 0..3."""
        if self._state is None:
            raise RuntimeError("SimBackend.step called before reset()")
        s = self._state
        actions = np.asarray(actions)
        if actions.shape != (len(s.robots),):
            raise ValueError(f"actions must have shape ({len(s.robots)},), one per robot, got {actions.shape}")
        robots, rods = step(s.robots[None], s.rods[None], actions[None], self.params,
                            self._rng if self.noise else None, s.present[None])
        self._actions += 1
        self._state = self._wrap(robots[0], rods[0], s.present)
        return self._state

    def close(self) -> None:
        """Nothing to release on the simulator (the rig backends switch the laser off here)."""
