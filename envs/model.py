"""The physics model handed to credit transforms: re-simulate a step and score it like the env.

A credit transform never reaches into the env; whoever builds it (a recipe) injects a
:class:`SimModel` (``SwarmEnv.sim_model()`` returns the env's own). It wraps
:func:`swarm_rl.envs.physics.step` and the task's scoring functions (``swarm_rl.envs.tasks``),
so a re-simulated step is scored exactly as the env scores a real one. Plain numpy; no torch.
"""

from __future__ import annotations

import numpy as np

from swarm_rl.envs.physics import PhysicsParams, step
from swarm_rl.envs.tasks import SUCCESS_DIST_UM, TASKS, task_performance, transport_success

__all__ = ["SimModel"]

_SCORING_OPTIONS = {"rotation": (), "multi_rod": (), "transport": ("success", "success_dist_um")}


class SimModel:
    """Re-simulation model for one task: ``SimModel(params, task, **task_options)``.

    Args:
        params: the physics of the env whose steps are re-simulated.
        task: "rotation", "transport" or "multi_rod".
        task_options: the scoring options of the task: for transport ``success`` ("mean" or
            "every") and ``success_dist_um`` (None: 8 or 6); none for the others.

    Attributes:
        records_noise: True: the simulator records each step's noise key, so a transform may
            replay a real step's noise (``noise_keys``); a rig backend's model sets it False.
        params, task, n_rods.
    """

    records_noise = True

    def __init__(self, params: PhysicsParams, task: str, **task_options):
        if not isinstance(params, PhysicsParams):
            raise TypeError(f"params must be a PhysicsParams, got {type(params).__name__}")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks: {list(TASKS)}")
        unknown = sorted(set(task_options) - set(_SCORING_OPTIONS[task]))
        if unknown:
            raise ValueError(f"unknown SimModel option(s) {unknown} for task {task!r}; valid: "
                             f"{list(_SCORING_OPTIONS[task])}")
        self.params = params
        self.task = task
        self.success_criterion = task_options.get("success", "mean")
        if self.success_criterion not in SUCCESS_DIST_UM:
            raise ValueError(f"success must be one of {list(SUCCESS_DIST_UM)}, got "
                             f"{self.success_criterion!r}")
        dist = task_options.get("success_dist_um")
        self.success_dist_um = SUCCESS_DIST_UM[self.success_criterion] if dist is None else float(dist)

    def __repr__(self) -> str:
        return f"SimModel(task={self.task!r}, params={self.params.name!r})"

    def simulate(self, robots, rods, actions, *, present=None, obstacles=None, noise_keys=None,
                 return_robots: bool = False):
        """One action of W worlds: robots (W, N, 3), rods (W, R, 3), actions (W, N) -> rods
        after the step (W, R, 3) float64 (and the robots (W, N, 3) first if ``return_robots``).

        present (W, N) bool: absent robots are left out of the physics. obstacles (K, 2) or
        (W, K, 2). noise_keys (W,) uint64 or their int64 view (the env's ``("state",
        "noise_key")``): replay those steps' noise exactly, where a key of 0 marks a noiseless
        step (the env writes 0 for noiseless envs); None: all noiseless.
        """
        if noise_keys is None:
            robots_after, rods_after = step(robots, rods, actions, self.params, None, present, obstacles)
        else:
            robots_after, rods_after = self._replay(robots, rods, actions, present, obstacles, noise_keys)
        return (robots_after, rods_after) if return_robots else rods_after

    def _replay(self, robots, rods, actions, present, obstacles, noise_keys):
        keys = np.asarray(noise_keys)
        if keys.dtype == np.int64:
            keys = keys.view(np.uint64)
        quiet = keys == 0
        if not quiet.any():
            return step(robots, rods, actions, self.params, None, present, obstacles, noise_keys=keys)
        if quiet.all():
            return step(robots, rods, actions, self.params, None, present, obstacles)
        # mixed: noisy and noiseless worlds in two calls (the engine's noise switch is per call)
        robots, rods, actions = np.asarray(robots), np.asarray(rods), np.asarray(actions)
        robots_after, rods_after = np.empty(robots.shape), np.empty(rods.shape)
        obst = None if obstacles is None else np.asarray(obstacles)
        for sub, sub_keys in ((np.flatnonzero(~quiet), keys[~quiet]), (np.flatnonzero(quiet), None)):
            sub_obst = obst[sub] if obst is not None and obst.ndim == 3 else obst
            sub_present = None if present is None else np.asarray(present)[sub]
            robots_after[sub], rods_after[sub] = step(robots[sub], rods[sub], actions[sub], self.params,
                                                      None, sub_present, sub_obst, noise_keys=sub_keys)
        return robots_after, rods_after

    def performance(self, rods_before, rods_after, *, target=None, sense=None) -> np.ndarray:
        """Performance of the step per rod, as the env computes it (MODEL.md §4.1): -> (W, R).

        target (W, 3) for transport; sense (W, R) (+1/-1) for multi_rod.
        """
        return task_performance(self.task, np.asarray(rods_before, dtype=np.float64),
                                np.asarray(rods_after, dtype=np.float64),
                                target=None if target is None else np.asarray(target, dtype=np.float64),
                                sense=None if sense is None else np.asarray(sense, dtype=np.float64),
                                rod_length_um=self.params.rod_length_um, n_beads=self.params.n_beads)

    def success(self, rods, *, target) -> np.ndarray:
        """Transport success on rods (W, 1, 3) against target (W, 3) (MODEL.md §4.5): (W,) bool."""
        if self.task != "transport":
            raise ValueError(f"task {self.task!r} has no success criterion (transport only)")
        return transport_success(np.asarray(rods, dtype=np.float64), np.asarray(target, dtype=np.float64),
                                 self.success_criterion, self.success_dist_um,
                                 self.params.rod_length_um, self.params.n_beads)
