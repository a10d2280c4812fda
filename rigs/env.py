"""The rig as a TorchRL env: :class:`RigEnv` has the simulator's keys and specs, but a step sends
the actions to the laser, runs one action period of the closed loop (every frame: track, update
the spots, send them through the interlock) and returns the tracked end state, perceived and
scored by the same code as the simulator. The top of ``swarm_rl.rigs``: below it, the camera or
the emulator, tracking, control, the interlock and the laser drivers; above it, nothing changes.

Dependence on the simulator's APIs is in three marked places ("SIM API"): the spec template and
task (``make_env``), perception (``envs.sensing.observe``) and the re-simulation model.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from swarm_rl import keys as K
from swarm_rl.monitoring import RIG as RIG_KEY
from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.clock import Clock
from swarm_rl.rigs.control import STATIONARY, ActionLoop, ControlConfig, run_action
from swarm_rl.rigs.safety import Interlock, InterlockConfig, WatchdogTimeout
from swarm_rl.rigs.spots import N_ACTIONS
from swarm_rl.rigs.tracking import Tracker, TrackingConfig

__all__ = ["RigEnv", "RigBackend", "make_rig_env", "RIG", "RIG_METRICS", "RigAborted"]

log = logging.getLogger(__name__)

RIG = RIG_KEY
"""Root sub-TensorDict (batch [1]) of the rig's per-step metrics (``RIG_METRICS``), which the
training loop logs under ``rig/`` (``swarm_rl.monitoring.rig_statistics``)."""
RIG_METRICS = {
    "frame_rate_hz": "tracking frames per second of clock time during the step",
    "tracking_latency_s": "mean wall time from a frame's arrival to its tracked poses, s",
    "control_latency_s": "mean wall time from tracked poses to the pattern in force, s",
    "frames": "tracking frames used by the step",
    "bad_frames": "frames skipped as unreadable, empty or corrupted",
    "lost": "robots whose track was lost during the step",
    "new": "robots that took a slot during the step (new or found again)",
    "overrides": "robots the boundary override (or the intruder rule) drove during the step",
    "laser_duty": "share of the step's patterns (one per frame interval) with the laser on",
    "laser_power_uw": "mean total average power of the spots in force, uW",
    "laser_power_fraction": "mean total average power of the spots over the scanner's peak power",
    "aborted": "1 when the loop could not go on (the step ended early, laser off)",
}
"""The ``("rig", name)`` entries, float32 [1] each, logged under ``rig/`` in TensorBoard."""


class RigAborted(RuntimeError):
    """The loop could not go on for lack of usable tracking data (the laser is off)."""


@dataclass
class RigBackend:
    """What a :class:`RigEnv` drives: the camera (or emulator), the tracker's calibration, the
    laser and the loop's settings. ``make_rig_env`` builds one from "emulator" or a RigConfig."""

    source: object
    """Frame source: iterable of (frame (H, W), t_s) on ``clock``, with ``close()``."""
    driver: object
    """The laser (``rigs.drivers.LaserDriver``)."""
    calibration: Calibration
    """The camera's px <-> um transform."""
    clock: Clock
    """The rig's clock (frame stamps, watchdog, action period)."""
    control: ControlConfig = field(default_factory=ControlConfig)
    """Action period, stop rule, boundary override, spot layout."""
    interlock: InterlockConfig = field(default_factory=InterlockConfig)
    """Watchdog deadlines and signal handlers."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Detection settings."""
    max_step_um: float = 4.0
    """Largest move of a robot between two frames that still keeps its identity, um."""
    keep_frames: int = 5
    """Frames a vanished robot keeps its slot."""
    reset_frames: int = 10
    """Frames a reset may take to see the rod(s) and at least one robot."""
    emulator: object = None
    """The ``rigs.emulator.Emulator`` behind ``source`` (None on a real rig): resets place its
    world at the task's start, as the simulator does; a real rig starts from what it sees."""
    closers: tuple = ()
    """Extra objects to ``close()`` with the env (e.g. a recording driver's inner driver)."""


class _Stats:
    """Per-step accumulators of the rig metrics."""

    def __init__(self) -> None:
        self.frames = self.bad = self.lost = self.new = 0
        self.sends = self.on = 0  # patterns sent, those with spots
        self.track_s = self.control_s = self.power = self.power_fraction = 0.0
        self.t_first = self.t_last = math.nan
        self.aborted = False

    def as_tensors(self, overrides: int) -> dict[str, torch.Tensor]:
        n = max(self.frames, 1)
        m = max(self.sends, 1)  # one pattern per frame but the last (which ends the action)
        span = self.t_last - self.t_first
        rate = (self.frames - 1) / span if self.frames > 1 and span > 0 else 0.0
        values = {"frame_rate_hz": rate, "tracking_latency_s": self.track_s / n,
                  "control_latency_s": self.control_s / n, "frames": self.frames,
                  "bad_frames": self.bad, "lost": self.lost, "new": self.new, "overrides": overrides,
                  "laser_duty": self.on / m, "laser_power_uw": self.power / m,
                  "laser_power_fraction": self.power_fraction / m,
                  "aborted": float(self.aborted)}
        return {k: torch.tensor([float(v)], dtype=torch.float32) for k, v in values.items()}


class RigEnv(EnvBase):
    """One rig as a TorchRL env of batch [1] with the keys and specs of ``template`` (the sim env
    ``make_env(task, n_agents=N, num_envs=1)``, whose task scores the steps), plus the
    ``("rig", ...)`` metrics (``RIG_METRICS``) when ``metrics`` is True.

    N = ``n_agents`` robot slots of the tracker. Per step and slot, ``("agents", "present")``
    is True for a robot tracked at the end frame (False for empty slots and robots lost by
    then): it is in the world the next step starts from, so the credit's re-simulation keeps it
    (it pushes the rod and its neighbours whoever steered it). ``("agents", "overridden")``
    flags robots the loop rather than the policy moved during the step (boundary override,
    particles entering from outside, robots found mid-action or whose slot went to a new robot,
    tracks lost and not found again): the training masks them out of the step, as the
    simulator's overridden robots. A robot whose track drops for a few frames and is found
    again in its slot keeps its action (no spots while lost). ``("state", ...)`` holds the
    tracked poses (last known for lost slots, zeros for empty ones), the tracked rods, and the
    task's target, obstacles and sense. A robot that was not present at the start of a step gets
    the stationary pattern (or the override), whatever the policy chose, as absent robots do in
    the simulator.

    ``env.driver`` is the laser; every way out of a step leaves it off (``last_pattern`` empty).
    Unusable frames are skipped with a warning; when no usable frame comes within the
    interlock's frame deadline, or the source ends, the laser goes off and the step ends the
    episode (truncated, ``("rig", "aborted")`` = 1). Driver failures, Ctrl-C and SIGTERM raise
    (laser off). ``close()`` switches off and closes the driver and the source.
    """

    _supports_set_state = True

    def __init__(self, template, backend: RigBackend, *, seed: int | None = None,
                 metrics: bool = True) -> None:
        if not isinstance(backend, RigBackend):
            raise TypeError(f"backend must be a RigBackend, got {type(backend).__name__}")
        if tuple(template.batch_size) != (1,):
            raise ValueError(f"the template env must have batch [1], got {list(template.batch_size)}")
        super().__init__(device="cpu", batch_size=torch.Size([1]))
        # SIM API (1 of 3): specs, task (start, scoring) and physics of the sim env
        self.template = template
        self.task, self.config, self.params = template.task, template.config, template.params
        self.group_map = dict(template.group_map)
        if list(self.group_map) != [K.AGENTS]:
            raise ValueError(f"the rig tracks robots in slots, not teams: use group_map='all' "
                             f"(got groups {list(self.group_map)})")
        self.n_agents, self.n_rods = template.n_agents, template.n_rods
        self.backend = backend
        self.driver, self.clock = backend.driver, backend.clock
        self.metrics = bool(metrics)
        self.tracker = Tracker(backend.calibration, n_max=self.n_agents, max_step_um=backend.max_step_um,
                               config=backend.tracking, keep_frames=backend.keep_frames, n_rods=self.n_rods)
        self._copy_specs(template)
        self._frames_iter = iter(backend.source)
        self._lock: Interlock | None = None
        self._started = False
        self._closed_rig = False
        self.last_loop: ActionLoop | None = None
        """The action loop of the last step (its per-robot flags), for tests and operators."""
        self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _copy_specs(self, template) -> None:
        obs = template.observation_spec.clone()
        if self.metrics:
            obs[RIG] = Composite({k: Unbounded((1,), dtype=torch.float32) for k in RIG_METRICS},
                                 shape=(1,))
        self.observation_spec = obs
        self.state_spec = template.state_spec.clone()
        self.action_spec = template.action_spec.clone()
        self.reward_spec = template.reward_spec.clone()
        self.done_spec = template.done_spec.clone()

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def sim_model(self, n_substeps: int | None = None):
        """The re-simulation model for counterfactual credit: the simulator's model of this
        task on the experiment physics the emulator runs (or the lab calibrated)."""
        return self.template.sim_model(n_substeps)  # SIM API (3 of 3)

    # ------------------------------------------------------------------ frames
    def _track(self, frame, t_s: float):
        """(t_s, poses (N, 3), tracked (N,), TrackState), or None for an unusable frame."""
        t0 = time.perf_counter()
        try:
            det = self.tracker.detect(frame)  # a full search, or the tracked robots refitted
        except (TypeError, ValueError) as err:
            log.warning("rig: frame at %.3f s is unusable (%s); skipped", t_s, err)
            return None
        if len(det.robots_um) == 0 and self._had_robots:
            log.warning("rig: frame at %.3f s shows no robot (%s); skipped", t_s,
                        "; ".join(det.warnings) or "empty frame")
            return None
        try:
            state = self.tracker.update_detections(det, t_s)
        except ValueError as err:  # e.g. a time stamp that does not increase
            log.warning("rig: frame at %.3f s could not be linked (%s); skipped", t_s, err)
            return None
        poses = np.asarray(state.robots_um, dtype=np.float64)
        tracked = np.asarray(state.present, bool) & np.isfinite(poses).all(1)
        if (np.asarray(state.present, bool) & ~tracked).any():
            log.warning("rig: frame at %.3f s: non-finite poses for slots %s; treated as lost", t_s,
                        np.flatnonzero(state.present & ~tracked).tolist())
        self._stats.track_s += time.perf_counter() - t0
        self._had_robots = self._had_robots or bool(tracked.any())
        return float(t_s), np.where(tracked[:, None], poses, 0.0), tracked, state

    def _next_tracked(self):
        """The next usable tracked frame; None when the source ends. While frames are unusable
        the interlock's watchdog runs (it switches off once the frame deadline passes)."""
        for frame, t_s in self._frames_iter:
            out = self._track(frame, t_s)
            if out is not None:
                return out
            self._stats.bad += 1
            if self._lock is not None:
                self._lock.check()
        return None

    def _frames(self, loop: ActionLoop, first):
        """Frames for ``run_action``: the last step's end frame (the one the policy saw) if it
        is at most a tracking period old on the clock, else a fresh one; then live ones.
        Records per frame what the loop drove and how long control took."""
        if self.clock.now_s() - first[0] <= self.backend.interlock.tracking_period_s:
            self._record(first, events=False)  # its events were counted by the step that saw it
        else:  # the policy (or the operator) took long: do not start the action on stale poses
            first = self._next_tracked()
            if first is None:
                return
            self._record(first)
        yield first[:3]
        while True:
            self._after_send(loop)
            out = self._next_tracked()
            if out is None:
                return
            self._record(out)
            new = np.zeros(self.n_agents, bool)  # slots the tracker gave to a new robot
            new[[e.slot for e in out[3].events if e.kind == "new"]] = True
            yield (*out[:3], new)

    def _record(self, out, events: bool = True) -> None:
        s = self._stats
        s.frames += 1
        s.t_first = out[0] if s.frames == 1 else s.t_first
        s.t_last = out[0]
        state = out[3]
        if events:
            kinds = [e.kind for e in state.events]
            s.lost += kinds.count("lost")
            s.new += kinds.count("new") + kinds.count("found")
        self._end = out
        self._t_tracked = time.perf_counter()

    def _after_send(self, loop: ActionLoop) -> None:
        """Called when the loop has sent the last frame's pattern."""
        s = self._stats
        s.control_s += time.perf_counter() - self._t_tracked
        applied = loop.applied
        ok = applied >= 0
        self._drove[np.flatnonzero(ok), applied[ok]] += 1
        pattern = self.driver.last_pattern
        s.sends += 1
        s.on += not pattern.is_off
        s.power += pattern.total_power_uw
        schedule = getattr(self.driver, "schedule", None)  # None: off, or a driver without one
        s.power_fraction += 0.0 if schedule is None else schedule.power_fraction

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._require_open()
        self.driver.off()
        given = bool(kwargs.get("set_state")) and tensordict is not None
        start = self.task.start(self._rng)  # SIM API: the task's start (target, obstacles, sense)
        emulator = self.backend.emulator
        if given:
            if emulator is None:
                raise ValueError("reset(set_state=True) needs the emulator: a real rig cannot place robots")
            start.robots = _take(tensordict, K.ROBOTS, (self.n_agents, 3))
            start.rods = _take(tensordict, K.RODS, (self.n_rods, 3))
        if emulator is not None:
            emulator.place(start.robots, start.rods, start.obstacles)
        self._target, self._obstacles, self._sense = start.target, start.obstacles, start.sense
        self.tracker.reset()
        self._had_robots = False
        self._stats = _Stats()
        self._drove = np.zeros((self.n_agents, N_ACTIONS), np.int64)
        self._steps = 0
        out = None
        for _ in range(self.backend.reset_frames):
            out = self._next_tracked()
            if out is None:
                raise RigAborted("reset: the frame source ended")
            if out[2].any() and np.asarray(out[3].rod_present, bool).all():
                break
        else:
            raise RigAborted(f"reset: no frame among the first {self.backend.reset_frames} showed "
                             f"the {self.n_rods} rod(s) and a robot; check the camera and the calibration")
        self._end = out
        self._robots = out[1].copy()
        self._rods = np.asarray(out[3].rods_um, dtype=np.float64).copy()
        self._present = out[2].copy()
        self._started = True
        zeros = np.zeros(self.n_agents, np.int64)
        return self._output(np.zeros(self.n_rods), zeros, zeros.astype(bool), False, False,
                            with_reward=False)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._require_open()
        if not self._started:
            raise RuntimeError("RigEnv.step called before reset()")
        actions = self._actions(tensordict)
        present_before, rods_before = self._present, self._rods
        self._stats = _Stats()
        self._drove = np.zeros((self.n_agents, N_ACTIONS), np.int64)
        loop = ActionLoop(self.n_agents, self.backend.control)
        self.last_loop = loop
        first = self._end
        policy_actions = np.where(present_before, actions, STATIONARY)
        try:
            with Interlock(self.driver, self.clock, self.backend.interlock) as lock:
                self._lock = lock
                run_action(loop, lock, self._frames(loop, first), policy_actions)
        except (WatchdogTimeout, RuntimeError) as err:
            if not _lack_of_frames(err):
                raise
            log.warning("rig: the loop cannot go on (%s); laser off, episode ended", err)
            self._stats.aborted = True
        finally:
            self._lock = None
        end_t, poses, tracked, state = self._end
        # the loop, not the policy, moved these (or their robot is gone): masked out of training
        moved = loop.overridden | loop.intruder | loop.found | (loop.lost & ~tracked)
        overridden = moved & (tracked | present_before)
        present = tracked.copy()  # in the world the next step starts from, whoever steered it
        self._robots = np.where(tracked[:, None], poses, self._robots)
        rods = self._rods
        if state is not None:
            seen = np.asarray(state.rod_present, bool)
            if not seen.all():
                log.warning("rig: rod(s) %s not seen at %.3f s; their last pose is kept",
                            np.flatnonzero(~seen).tolist(), end_t)
            rods = np.where(seen[:, None], np.asarray(state.rods_um, dtype=np.float64), rods)
        self._rods, self._present = rods, present
        perf = self.task.performance(rods_before[None], rods[None], target=_batch(self._target),
                                     sense=_batch(self._sense))[0]
        success = bool(self.task.success(rods[None], target=_batch(self._target))[0]) \
            if self.task.terminates else False
        self._steps += 1
        truncated = (self._steps >= self.config.max_steps or self._stats.aborted) and not success
        applied = self._applied(loop, present_before, overridden)
        return self._output(perf, applied, overridden, success, truncated)

    def _actions(self, tensordict: TensorDictBase) -> np.ndarray:
        value = tensordict.get((K.AGENTS, K.ACTION), None)
        if value is None:
            raise KeyError(f"RigEnv.step needs {(K.AGENTS, K.ACTION)}")
        actions = value.detach().cpu().numpy().reshape(-1)
        if actions.shape != (self.n_agents,) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be {self.n_agents} integers, got {value.dtype} "
                             f"{tuple(value.shape)}")
        if ((actions < 0) | (actions >= N_ACTIONS)).any():
            raise ValueError(f"actions must be in 0..{N_ACTIONS - 1}, got {np.unique(actions).tolist()}")
        return actions.astype(np.int64)

    def _applied(self, loop: ActionLoop, present_before, overridden) -> np.ndarray:
        """(N,) the action each robot ran, for the credit's re-simulation: the policy's (the stop
        rule belongs to it), or for robots the loop moved the one it drove most."""
        busy = self._drove.copy()
        busy[:, STATIONARY] = 0
        most = np.where(busy.sum(1) > 0, busy.argmax(1), STATIONARY)
        applied = np.where(overridden, most, loop.actions)
        return np.where(present_before | overridden, applied, STATIONARY).astype(np.int64)

    # ------------------------------------------------------------------ output
    def _output(self, perf, applied, overridden, success: bool, truncated: bool,
                with_reward: bool = True) -> TensorDictBase:
        """Perceive the tracked state like the simulator and pack the TensorDict (batch [1])."""
        cfg = self.config
        tracked = self._end[2]
        obstacles = self._obstacles if (self._obstacles is not None and cfg.obstacle_vision) else None
        team = self._team(tracked)
        from swarm_rl.envs.sensing import observe  # SIM API (2 of 3): perception

        obs, touch, dist = observe(self._robots[None], self._rods[None], cones=cfg.cones,
                                   cone_angle=cfg.cone_angle_rad, target=_batch(self._target),
                                   obstacles=_batch(obstacles), present=tracked[None], team=team,
                                   rod_length_um=self.params.rod_length_um, n_beads=self.params.n_beads,
                                   return_distance=True)
        if self.task.has_sense and cfg.sense_in_obs:
            obs = np.concatenate([obs, self._sense[team[0], None][None].astype(np.float32)], -1)
        present = self._present
        robot_perf = perf[None] if team is None else perf[team]  # (1, 1 | N)
        reward = (cfg.reward_scale * robot_perf) * present[None]  # (1, N)
        reward = torch.from_numpy(reward.astype(np.float32)[..., None])
        terminated = np.array([[success]])
        out = {"done": torch.from_numpy(terminated | truncated), "terminated": torch.from_numpy(terminated),
               "truncated": torch.from_numpy(np.array([[truncated]])),
               K.PERFORMANCE: torch.from_numpy(np.asarray(perf, np.float32)[None]), K.STATE: self._state_td()}
        if self.task.terminates:
            out[K.SUCCESS] = torch.from_numpy(terminated.copy())
        agents = {K.OBSERVATION: torch.from_numpy(obs), K.TOUCH: torch.from_numpy(touch),
                  K.PRESENT: torch.from_numpy(present[None].copy()),
                  K.OVERRIDDEN: torch.from_numpy(np.asarray(overridden, bool)[None].copy()),
                  K.ROD_DISTANCE: torch.from_numpy(dist.astype(np.float32)),
                  K.APPLIED_ACTION: torch.from_numpy(np.asarray(applied, np.int64)[None].copy()),
                  K.TEAM_REWARD: reward}
        if with_reward:
            agents[K.REWARD] = reward.clone()
        if self.task.has_sense:
            agents[K.TEAM] = torch.from_numpy(team.copy())
        out[K.AGENTS] = TensorDict(agents, batch_size=(1, self.n_agents))
        if self.metrics:
            loop = self.last_loop
            overrides = 0 if loop is None else int((loop.overridden | loop.intruder).sum())
            out[RIG] = TensorDict(self._stats.as_tensors(overrides), batch_size=(1,))
        return TensorDict(out, batch_size=self.batch_size)

    def _team(self, tracked) -> np.ndarray | None:
        """(1, N) rod index of each slot (multi-rod: the nearest rod centre), or None (one rod)."""
        if self.n_rods == 1:
            return None
        d = np.hypot(*(self._robots[:, None, :2] - self._rods[None, :, :2]).transpose(2, 0, 1))
        return d.argmin(1)[None].astype(np.int64)

    def _state_td(self) -> TensorDict:
        state = {K.ROBOTS[1]: torch.from_numpy(self._robots[None].copy()),
                 K.RODS[1]: torch.from_numpy(self._rods[None].copy()),
                 K.NOISE_KEY[1]: torch.zeros(1, dtype=torch.int64)}  # 0: no recorded noise
        if self._target is not None:
            state[K.TARGET[1]] = torch.from_numpy(np.asarray(self._target, np.float64)[None].copy())
        if self.task.n_obstacles:
            state[K.OBSTACLES[1]] = torch.from_numpy(np.asarray(self._obstacles, np.float64)[None].copy())
        if self._sense is not None:
            state[K.SENSE[1]] = torch.from_numpy(np.asarray(self._sense, np.float32)[None].copy())
        return TensorDict(state, batch_size=self.batch_size)

    # ------------------------------------------------------------------ rendering
    def render(self, index: int = 0, **kwargs) -> np.ndarray:
        """RGB uint8 frame (H, W, 3) of the tracked state, drawn like the simulator's
        (``swarm_rl.envs.render.render_frame`` and its keyword options)."""
        from swarm_rl.envs.render import render_frame  # SIM API: the simulator's drawing

        if index != 0:
            raise IndexError(f"a rig env has one world (index 0), got {index}")
        loop, team = self.last_loop, self._team(self._end[2])
        return render_frame(self._robots, self._rods, target=self._target,
                            obstacles=self._obstacles if self.task.n_obstacles else None,
                            present=self._end[2], team=None if team is None else team[0], sense=self._sense,
                            arena_size_um=self.backend.control.field_size_um,
                            overridden=None if loop is None else loop.overridden | loop.intruder,
                            rod_length_um=self.params.rod_length_um, n_beads=self.params.n_beads,
                            **kwargs)

    # ------------------------------------------------------------------ life cycle
    def _require_open(self) -> None:
        if self._closed_rig:
            raise RuntimeError("the rig env is closed")

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Laser off, then close the driver, the frame source and anything else the backend holds."""
        if not self._closed_rig:
            self._closed_rig = True
            try:
                self.driver.off()
            finally:
                for thing in (self.driver, self.backend.source, *self.backend.closers):
                    try:
                        thing.close()
                    except Exception as err:  # keep closing the rest
                        log.error("rig: closing %s failed: %s", type(thing).__name__, err)
        try:
            super().close(raise_if_closed=False)
        except TypeError:  # older TorchRL signatures
            super().close()

    def __repr__(self) -> str:
        return (f"RigEnv(task={self.task.name!r}, n_agents={self.n_agents}, n_rods={self.n_rods}, "
                f"emulator={self.backend.emulator is not None}, driver={type(self.driver).__name__})")


def _lack_of_frames(err: BaseException) -> bool:
    """Whether the loop stopped for lack of usable frames (the frame watchdog, or the source ended)."""
    if isinstance(err, WatchdogTimeout):
        return "no tracking frame" in str(err)
    return isinstance(err, RuntimeError) and "frame source" in str(err)


def _batch(value):
    return None if value is None else np.asarray(value)[None]


def _take(td: TensorDictBase, key, shape) -> np.ndarray:
    value = td.get(key).detach().cpu().numpy()
    if value.shape != (1, *shape):
        raise ValueError(f"reset: {key} must have shape {(1, *shape)}, got {value.shape}")
    if not np.isfinite(value).all():
        raise ValueError(f"reset: {key} contains NaN or inf")
    return value[0].astype(np.float64)


# ---------------------------------------------------------------------------------- factory
_RIG_OPTIONS = ("emulator", "frame_px", "control", "spots", "clock", "tracking", "interlock",
                "max_step_um", "keep_frames", "reset_frames", "metrics", "laser_log")


def make_rig_env(task: str, *, n_agents: int, backend="emulator", seed: int | None = None,
                 num_envs: int = 1, **options) -> RigEnv:
    """A :class:`RigEnv` for ``task`` with ``n_agents`` robot slots.

    ``backend``: "emulator" (the virtual microscope, ``rigs.emulator``) or a
    :class:`~swarm_rl.rigs.backend.RigConfig` (or the path of its JSON/TOML file) for a real rig.
    Options: the task's config fields as for ``make_env`` (``max_steps``, ``cones``, ...), any
    ``PhysicsParams`` field (the experiment preset's physics of the emulator and of the credit
    model; ``physics`` may only be "experiment"), and the rig's: ``emulator`` (an
    ``EmulatorConfig``), ``frame_px`` (the default
    emulator's square frame size, px, at its 0.6 um/px: smaller is faster), ``control`` (the loop's
    ``ControlConfig``; default: the preset's action period, the camera's field up to 600 x 700
    um), ``spots`` (the controller's ``SpotConfig``), ``clock`` ("virtual", "real" or a Clock;
    emulator only, default virtual), ``tracking`` (``TrackingConfig``), ``interlock``
    (``InterlockConfig``), ``max_step_um``, ``keep_frames``, ``reset_frames``, ``metrics``
    (write the ``("rig", ...)`` entries; default True) and ``laser_log`` (record every pattern).
    ``num_envs`` is there for the training loop's factories: one rig is one env (1 only).
    """
    if num_envs != 1:
        raise ValueError(f"a rig is one env: num_envs must be 1, got {num_envs!r} (on the emulator, "
                         f"run more rigs as collector workers instead)")
    from swarm_rl.envs.env import make_env  # SIM API (1 of 3): the spec template and the task
    from swarm_rl.rigs import backend as rb

    if options.pop("physics", "experiment") != "experiment":
        raise ValueError("the rig's physics is the experiment's (the emulator runs the experiment "
                         "preset): physics must be 'experiment' or left out")
    rig = {k: options.pop(k) for k in list(options) if k in _RIG_OPTIONS}
    template = make_env(task, n_agents=n_agents, num_envs=1, physics="experiment", **options)
    metrics = rig.pop("metrics", True)
    if isinstance(backend, os.PathLike) or (isinstance(backend, str)
                                            and backend.endswith((".json", ".toml"))):
        backend = rb.RigConfig.load(backend)
    if isinstance(backend, rb.RigConfig):
        extra = sorted(set(rig) - {"tracking", "interlock", "reset_frames"})  # the rest is the file's
        if extra:
            raise ValueError(f"option(s) {extra} are set in the RigConfig of a real rig, not here")
        parts = rb.rig_parts(backend)
        parts.update({k: rig[k] for k in ("tracking", "interlock") if k in rig})
        return RigEnv(template, RigBackend(**parts, reset_frames=rig.get("reset_frames", 10)), seed=seed,
                      metrics=metrics)
    if backend != "emulator":
        raise ValueError(f"backend must be 'emulator', a RigConfig or a rig config file (.json, "
                         f".toml), got {backend!r}")
    return RigEnv(template, _emulator_backend(template, seed, rig), seed=seed, metrics=metrics)


def _emulator_backend(template, seed, rig: dict) -> RigBackend:
    from swarm_rl.rigs.backend import make_clock
    from swarm_rl.rigs.drivers import MemoryDriver, RecordingDriver
    from swarm_rl.rigs.emulator import Emulator, EmulatorConfig

    params = template.params
    emu_cfg = rig.pop("emulator", None)
    frame_px = rig.pop("frame_px", None)
    if emu_cfg is None:
        shape = {} if frame_px is None else {"shape_px": (frame_px, frame_px)}
        emu_cfg = EmulatorConfig(physics=params, noise=template.config.noise, **shape)
    elif frame_px is not None:
        raise ValueError("give frame_px or emulator, not both (set EmulatorConfig.shape_px)")
    if not isinstance(emu_cfg, EmulatorConfig):
        raise TypeError(f"emulator must be an EmulatorConfig, got {type(emu_cfg).__name__}")
    clock = make_clock(rig.pop("clock", "virtual"))
    control = rig.pop("control", None)
    if control is None:
        fw, fh = emu_cfg.field_um
        control = ControlConfig(action_period_s=params.action_duration_s,
                                stop_distance_um=min(params.stop_distance_um, 1e9),
                                stop_angle_rad=min(params.stop_angle_rad, math.pi),
                                field_size_um=(min(600.0, fw), min(700.0, fh)),
                                field_centre_um=emu_cfg.centre_um)
    if "spots" in rig:
        control = dataclasses.replace(control, spots=rig.pop("spots"))
    log_path = rig.pop("laser_log", None)
    driver = MemoryDriver(clock)
    outer = RecordingDriver(log_path, clock, inner=driver) if log_path else driver
    emulator = Emulator(emu_cfg, seed, clock=clock, driver=driver)
    real_time = not hasattr(clock, "advance")  # a VirtualClock moves only when told
    interlock = rig.pop("interlock", None) or InterlockConfig(tracking_period_s=emu_cfg.frame_period_s,
                                                              watchdog_thread=real_time)
    tracking = rig.pop("tracking", None) or TrackingConfig(cap_trails=emu_cfg.spots.cap_trails)
    return RigBackend(source=emulator, driver=outer, calibration=emulator.calibration, clock=clock,
                      control=control, interlock=interlock, tracking=tracking, emulator=emulator, **rig)
