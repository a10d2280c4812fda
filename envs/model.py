"""The physics model handed to credit transforms: re-simulate a step and score it like the env.

A credit transform never reaches into the env; whoever builds it (a recipe) injects a
:class:`SimModel` (``SimModelFactory()(env)`` builds the env's own). It answers the transform's
:class:`~swarm_rl.credit.CounterfactualRequest` by packing the worlds env by env into one
:func:`swarm_rl.envs.physics.step` call (each env's worlds share a start state: one lock-step run)
and scoring them with the task's class (``swarm_rl.envs.tasks``), exactly as the env scores a
real step. Plain numpy; no torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm_rl.envs.physics import PhysicsParams, step
from swarm_rl.envs.tasks import Task, task_class

__all__ = ["SimModel", "SimModelFactory"]


class SimModel:
    """Re-simulation model for one task: ``SimModel(params, task)``.

    Args:
        params: the physics of the env whose steps are re-simulated.
        task: the env's :class:`~swarm_rl.envs.tasks.Task` (its config gives the scoring
            options), or a task name ("rotation", "transport", "multi_rod") with the scoring
            options as keywords: for transport ``success`` ("mean" or "every") and
            ``success_dist_um`` (None: 8 or 6); none for the others.

    Attributes:
        records_noise: True: the simulator records each step's noise key, so a transform may
            replay a real step's noise (``noise_keys``); a rig backend's model sets it False.
        params, task (the name), task_class, scoring (the scoring options).
    """

    records_noise = True

    def __init__(self, params: PhysicsParams, task: Task | str, **scoring_options):
        if not isinstance(params, PhysicsParams):
            raise TypeError(f"params must be a PhysicsParams, got {type(params).__name__}")
        if isinstance(task, Task):
            if scoring_options:
                raise ValueError(f"SimModel takes scoring options only with a task name; the task "
                                 f"object's config gives them (got {sorted(scoring_options)})")
            cls = type(task)
            scoring_options = {name: getattr(task.config, name) for name in cls.scoring_options}
        else:
            cls = task_class(task)
            unknown = sorted(set(scoring_options) - set(cls.scoring_options))
            if unknown:
                raise ValueError(f"unknown SimModel option(s) {unknown} for task {task!r}; valid: "
                                 f"{list(cls.scoring_options)}")
        self.params = params
        self.task_class = cls
        self.task = cls.name
        self.scoring = dict(scoring_options)
        if cls.terminates:  # validate the options now, not at the first success
            cls.step_success(np.zeros((1, 1, 3)), target=np.zeros((1, 3)), **self._geometry,
                             **self.scoring)

    @property
    def _geometry(self) -> dict:
        return {"rod_length_um": self.params.rod_length_um, "n_beads": self.params.n_beads}

    def __repr__(self) -> str:
        return f"SimModel(task={self.task!r}, params={self.params.name!r})"

    # ------------------------------------------------------------------ the credit protocol
    def counterfactual_performance(self, request) -> tuple[np.ndarray, np.ndarray]:
        """Performances of a :class:`~swarm_rl.credit.CounterfactualRequest`: every env's virtual
        world (A, R) and every removal's world (C, R), float64, from one physics call over the
        W = A + C worlds laid out env by env (``request.worlds()``)."""
        worlds = request.worlds()
        after = self.simulate(worlds.robots, worlds.rods, worlds.actions, present=worlds.present,
                              obstacles=worlds.obstacles, noise_keys=worlds.noise_keys,
                              same_start_runs=worlds.env_starts)
        return worlds.split(self.performance(worlds.rods, after, target=worlds.target,
                                             sense=worlds.sense))

    # ------------------------------------------------------------------ physics and scoring
    def simulate(self, robots, rods, actions, *, present=None, obstacles=None, noise_keys=None,
                 return_robots: bool = False, same_start_runs=None):
        """One action of W worlds: robots (W, N, 3), rods (W, R, 3), actions (W, N) -> rods
        after the step (W, R, 3) float64 (and the robots (W, N, 3) first if ``return_robots``).

        present (W, N) bool: absent robots are left out of the physics. obstacles (K, 2) or
        (W, K, 2). noise_keys (W,) uint64 or their int64 view (the env's ``("state",
        "noise_key")``): replay those steps' noise exactly, where a key of 0 marks a noiseless
        step (the env writes 0 for noiseless envs); None: all noiseless. same_start_runs: the
        boundaries of runs of worlds sharing a start state (``physics.step``'s lock-step layout).
        """
        if noise_keys is None:
            robots_after, rods_after = step(robots, rods, actions, self.params, None, present,
                                            obstacles, same_start_runs=same_start_runs)
        else:
            robots_after, rods_after = self._replay(robots, rods, actions, present, obstacles,
                                                    noise_keys, same_start_runs)
        return (robots_after, rods_after) if return_robots else rods_after

    def _replay(self, robots, rods, actions, present, obstacles, noise_keys, runs):
        keys = np.asarray(noise_keys)
        if keys.dtype == np.int64:
            keys = keys.view(np.uint64)
        quiet = keys == 0
        if not quiet.any():
            return step(robots, rods, actions, self.params, None, present, obstacles,
                        noise_keys=keys, same_start_runs=runs)
        if quiet.all():
            return step(robots, rods, actions, self.params, None, present, obstacles,
                        same_start_runs=runs)
        # mixed: noisy and noiseless worlds in two calls (the engine's noise switch is per call);
        # each call finds its own lock-step runs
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
        return self.task_class.step_performance(
            np.asarray(rods_before, dtype=np.float64), np.asarray(rods_after, dtype=np.float64),
            target=None if target is None else np.asarray(target, dtype=np.float64),
            sense=None if sense is None else np.asarray(sense, dtype=np.float64), **self._geometry)

    def success(self, rods, *, target) -> np.ndarray:
        """Success on rods (W, R, 3) against target (W, 3) (MODEL.md §4.5): (W,) bool; a
        ValueError for tasks that do not terminate."""
        return self.task_class.step_success(np.asarray(rods, dtype=np.float64),
                                            target=np.asarray(target, dtype=np.float64),
                                            **self._geometry, **self.scoring)


@dataclass(frozen=True)
class SimModelFactory:
    """Picklable ``env -> SimModel`` for the credit transform of a simulated env: the env's own
    physics and task, or with ``n_substeps`` the cheaper model of the same action duration in
    that many longer substeps (``PhysicsParams.coarse_params``)."""

    n_substeps: int | None = None
    """Substeps of the re-simulation; None = the env's own (exact) physics."""

    def __post_init__(self) -> None:
        if self.n_substeps is not None:
            PhysicsParams().coarse_params(self.n_substeps)  # validates

    def __call__(self, env) -> SimModel:
        params = env.params if self.n_substeps is None else env.params.coarse_params(self.n_substeps)
        return SimModel(params, env.task)
