"""The action loop at the tracking rate: every frame, each robot's spots follow its tracked pose;
the stop rule switches a robot to stationary once its action is done; the boundary override turns
robots at the field's edge inward and drives particles that enter from outside back out.

Sits between the rig env (which picks actions once per action period) and the interlock/driver
(``rigs.safety``, ``rigs.drivers``), which put each frame's ``SpotPattern`` on the laser. Plain
numpy; independent of the tracker: poses come in as arrays of robot slots with a presence mask.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from swarm_rl.envs.tasks import wrap_angle
from swarm_rl.rigs.spots import N_ACTIONS, SpotConfig, SpotPattern, spot_pattern

__all__ = ["ControlConfig", "ActionLoop", "arena_override", "steer_towards", "run_action"]

log = logging.getLogger(__name__)

STATIONARY, FORWARD, LEFT, RIGHT = range(N_ACTIONS)
NO_SPOTS = -1
"""Value of ``ActionLoop.applied`` for a robot without spots (lost, absent)."""


@dataclass(frozen=True)
class ControlConfig:
    """The loop's timing, stop rule and boundary override. Frozen; validated."""

    action_period_s: float = 10.0
    """Length of one action, s (the paper: 10 s)."""
    stop_distance_um: float = 6.0
    """Forward: switch to stationary once the robot is this far from where its action began, um."""
    stop_angle_rad: float = math.pi / 5
    """Turns: switch to stationary once the robot has turned this far the commanded way, rad."""
    field_size_um: tuple[float, float] = (600.0, 700.0)
    """Field of view width (x) and height (y), um (the paper's 600 x 700 um)."""
    field_centre_um: tuple[float, float] = (0.0, 0.0)
    """Centre of the field of view in the um frame."""
    margin_um: float = 10.0
    """Robots closer than this to the field's edge (or outside it) are overridden, um (the
    simulator's ``arena_margin_um`` default)."""
    heading_tol_rad: float = math.pi / 4
    """Overridden robots drive forward once heading within this of the wanted direction, and turn
    towards it otherwise, rad (the simulator's ``arena_heading_tol_rad`` default)."""
    override: bool = True
    """Apply the boundary override (False: the policy's actions everywhere)."""
    expel_intruders: bool = True
    """Drive particles that appear in the margin or outside (entering from outside) back out."""
    spots: SpotConfig = field(default_factory=SpotConfig)
    """Spot layout and powers per action."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for key in ("action_period_s", "stop_distance_um", "stop_angle_rad", "heading_tol_rad"):
            _check_number(name, key, getattr(self, key), low=0.0)
        _check_number(name, "margin_um", self.margin_um, low=0.0, allow_low=True)
        for key in ("field_size_um", "field_centre_um"):
            value = getattr(self, key)
            if (not isinstance(value, (tuple, list)) or len(value) != 2
                    or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)):
                raise ValueError(f"{name}.{key} must be two finite numbers, got {value!r}")
            object.__setattr__(self, key, (float(value[0]), float(value[1])))
        if min(self.field_size_um) <= 2.0 * self.margin_um:
            raise ValueError(f"{name}: field_size_um {self.field_size_um} leaves no room inside a "
                             f"margin of {self.margin_um} um")
        if self.heading_tol_rad > math.pi:
            raise ValueError(f"{name}.heading_tol_rad must be <= pi, got {self.heading_tol_rad}")
        for key in ("override", "expel_intruders"):
            if not isinstance(getattr(self, key), bool):
                raise TypeError(f"{name}.{key} must be a bool, got {getattr(self, key)!r}")
        if not isinstance(self.spots, SpotConfig):
            raise TypeError(f"{name}.spots must be a SpotConfig, got {type(self.spots).__name__}")


def _check_number(owner: str, key: str, value, low: float, allow_low: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < low or (value == low and not allow_low):
        raise ValueError(f"{owner}.{key} must be a finite number {'>=' if allow_low else '>'} {low}, "
                         f"got {value!r}")


# ---------------------------------------------------------------------------------- override rule
def steer_towards(direction_rad: np.ndarray, theta_rad: np.ndarray, heading_tol_rad: float) -> np.ndarray:
    """(...,) action ids: forward when the heading is within ``heading_tol_rad`` of
    ``direction_rad``, else a turn towards it (left when it lies counter-clockwise)."""
    delta = wrap_angle(direction_rad - theta_rad)
    return np.where(np.abs(delta) <= heading_tol_rad, FORWARD, np.where(delta > 0, LEFT, RIGHT))


def arena_override(poses_um: np.ndarray, actions: np.ndarray, *, size_um, margin_um: float,
                   heading_tol_rad: float, centre_um=(0.0, 0.0), outward=None):
    """The simulator's arena rule (``SwarmEnv._arena_override`` in envs/env.py, duplicated here
    because that is a method of the torch env; ``tests/rigs/test_control.py`` pins that both
    agree): robots (..., N) within ``margin_um`` of the field's edge or outside it are overridden
    and steered towards the field's centre (``outward`` (..., N) bool: away from it instead).
    ``poses_um`` (..., N, 3); returns (actions with the override applied, overridden mask)."""
    half = np.asarray(size_um, dtype=np.float64) / 2.0 - margin_um
    rel = poses_um[..., :2] - np.asarray(centre_um, dtype=np.float64)
    overridden = (np.abs(rel) > half).any(-1)
    direction = np.arctan2(-rel[..., 1], -rel[..., 0])
    if outward is not None:
        direction = np.where(outward, direction + math.pi, direction)
    steer = steer_towards(direction, poses_um[..., 2], heading_tol_rad)
    return np.where(overridden, steer, actions), overridden


# ---------------------------------------------------------------------------------- the loop
class ActionLoop:
    """Per-frame control of N robot slots over one action period at a time.

    ``begin_action(actions, poses_um, present, t_s)`` starts an action (returns the first
    frame's pattern); ``update(poses_um, present, t_s)`` gives each later frame's pattern;
    ``done(t_s)`` says when the period is over. Poses (N, 3) x_um, y_um, theta_rad (y up, CCW);
    ``present`` (N,) bool; NaN poses of present robots count as lost (a warning, no spots).

    Per-robot flags for the current action, (N,) bool: ``stopped`` (the stop rule switched it to
    stationary), ``overridden`` (the boundary override drove it at some frame: mask it out of
    training and credit), ``intruder`` (a particle that entered from outside; also overridden),
    ``lost`` (track lost at some frame: no spots while lost; re-found in its slot it goes on with
    its action, the stop rule still measured from its pose at the action's start), ``found``
    (appeared after the action began, or its slot went to a new robot: stationary).
    ``applied`` (N,) int: the action driven at the last frame (``NO_SPOTS`` = -1 for none).
    """

    def __init__(self, n_robots: int, config: ControlConfig | None = None) -> None:
        if not isinstance(n_robots, (int, np.integer)) or isinstance(n_robots, bool) or n_robots < 1:
            raise ValueError(f"n_robots must be an int >= 1, got {n_robots!r}")
        self.n = int(n_robots)
        self.config = config if config is not None else ControlConfig()
        if not isinstance(self.config, ControlConfig):
            raise TypeError(f"config must be a ControlConfig, got {type(self.config).__name__}")
        n = self.n
        self.actions = np.zeros(n, np.int64)
        self.applied = np.full(n, NO_SPOTS, np.int64)
        self._valid = np.zeros(n, bool)  # slots with a usable pose at the last frame
        self._seen_frame = False
        self.intruder = np.zeros(n, bool)
        self._reset_action_state(np.zeros(n, bool), np.zeros((n, 3)))
        self.t_begin_s: float | None = None
        self.t_last_s: float | None = None

    def _reset_action_state(self, valid: np.ndarray, poses: np.ndarray) -> None:
        n = self.n
        self.active = valid.copy()  # robots that got a policy action at the start
        self.start_um = poses[:, :2].copy()
        self.turned_rad = np.zeros(n)
        self._last_theta = poses[:, 2].copy()
        self.stopped = np.zeros(n, bool)
        self.overridden = np.zeros(n, bool)
        self.lost = np.zeros(n, bool)
        self.found = np.zeros(n, bool)

    # ------------------------------------------------------------------ public
    def begin_action(self, actions, poses_um, present, t_s: float) -> SpotPattern:
        """Start an action at frame time ``t_s`` with ``actions`` (N,) ints 0..3 (ignored for
        absent robots); returns this frame's pattern."""
        poses, valid = self._frame(poses_um, present, t_s, first=True)
        actions = np.asarray(actions)
        if actions.shape != (self.n,) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be ({self.n},) integers, got {actions.dtype} {actions.shape}")
        bad = valid & ((actions < 0) | (actions >= N_ACTIONS))
        if bad.any():
            raise ValueError(f"actions must be in 0..{N_ACTIONS - 1}; slots {np.flatnonzero(bad)} "
                             f"have {actions[bad]}")
        self.actions = np.where(valid, actions, STATIONARY).astype(np.int64)
        self._reset_action_state(valid, poses)
        self.t_begin_s = float(t_s)
        return self._pattern(poses, valid)

    def update(self, poses_um, present, t_s: float, new=None) -> SpotPattern:
        """The pattern for a frame at time ``t_s`` (not earlier than the last one). ``new`` (N,)
        bool or None: slots the tracker gave to a new robot at this frame (its former robot is
        gone: the newcomer did not get the action); None: a slot keeps its robot."""
        if self.t_begin_s is None:
            raise RuntimeError("ActionLoop.update before begin_action")
        if new is not None:
            new = np.asarray(new)
            if new.shape != (self.n,) or new.dtype != np.bool_:
                raise ValueError(f"new must be a ({self.n},) bool mask or None, got {new.dtype} {new.shape}")
        poses, valid = self._frame(poses_um, present, t_s, first=False)
        if new is not None:
            self.active &= ~new
        self.lost |= self.active & ~valid
        self.found |= valid & ~self.active
        self._stop_rule(poses, valid)
        return self._pattern(poses, valid)

    def done(self, t_s: float) -> bool:
        """Whether the action period begun at ``t_begin_s`` is over at time ``t_s``."""
        if self.t_begin_s is None:
            raise RuntimeError("ActionLoop.done before begin_action")
        period = self.config.action_period_s
        return t_s - self.t_begin_s >= period * (1.0 - 1e-9)  # 1e-9: sums of float frame times

    # ------------------------------------------------------------------ steps
    def _frame(self, poses_um, present, t_s, first: bool) -> tuple[np.ndarray, np.ndarray]:
        """Validated (poses with NaN rows zeroed, valid mask); intruder bookkeeping."""
        if not (isinstance(t_s, (int, float, np.floating)) and math.isfinite(t_s)):
            raise ValueError(f"t_s must be a finite number of seconds, got {t_s!r}")
        if self.t_last_s is not None and t_s < self.t_last_s:
            raise ValueError(f"frame time {t_s} s is earlier than the last frame's {self.t_last_s} s")
        poses = np.asarray(poses_um, dtype=np.float64)
        if poses.shape != (self.n, 3):
            raise ValueError(f"poses_um must have shape ({self.n}, 3), got {poses.shape}")
        present = np.asarray(present)
        if present.shape != (self.n,) or present.dtype != np.bool_:
            raise ValueError(f"present must be a ({self.n},) bool mask, got {present.dtype} {present.shape}")
        finite = np.isfinite(poses).all(1)
        if (present & ~finite).any():
            log.warning("frame at %.3f s: non-finite poses for present slots %s; treated as lost",
                        t_s, np.flatnonzero(present & ~finite).tolist())
        valid = present & finite
        poses = np.where(valid[:, None], poses, 0.0)
        self._mark_intruders(poses, valid)
        self._valid, self._seen_frame, self.t_last_s = valid, True, float(t_s)
        return poses, valid

    def _mark_intruders(self, poses: np.ndarray, valid: np.ndarray) -> None:
        """A slot that appears (after the loop's first frame) in the margin or outside the field
        is a particle entering from outside; it stays an intruder until its track is lost."""
        self.intruder &= valid
        if not (self.config.expel_intruders and self._seen_frame):
            return
        new = valid & ~self._valid
        if new.any():
            _, edge = self._override(poses, np.zeros(self.n, np.int64))
            self.intruder |= new & edge

    def _override(self, poses: np.ndarray, actions: np.ndarray):
        cfg = self.config
        return arena_override(poses, actions, size_um=cfg.field_size_um, margin_um=cfg.margin_um,
                              heading_tol_rad=cfg.heading_tol_rad, centre_um=cfg.field_centre_um,
                              outward=self.intruder)

    def _stop_rule(self, poses: np.ndarray, valid: np.ndarray) -> None:
        """Accumulate each robot's turn since its action began (wrapped frame-to-frame steps) and
        stop forward robots after ``stop_distance_um``, turning ones after ``stop_angle_rad``."""
        cfg = self.config
        step = np.where(valid, wrap_angle(poses[:, 2] - self._last_theta), 0.0)
        self.turned_rad += step
        self._last_theta = np.where(valid, poses[:, 2], self._last_theta)
        moved = np.hypot(*(poses[:, :2] - self.start_um).T)
        sense = np.where(self.actions == LEFT, 1.0, -1.0)
        done_fwd = (self.actions == FORWARD) & (moved >= cfg.stop_distance_um)
        done_turn = (self.actions >= LEFT) & (sense * self.turned_rad >= cfg.stop_angle_rad)
        self.stopped |= self.active & valid & (done_fwd | done_turn)

    def _pattern(self, poses: np.ndarray, valid: np.ndarray) -> SpotPattern:
        """Each valid robot's action this frame: override, stop rule, or its policy action.
        Overridden robots stay steered for the rest of the action (the simulator overrides a
        whole action), towards the field's centre, intruders away from it."""
        cfg = self.config
        own = self.active & ~self.stopped  # re-found robots go on; found mid-action: stationary
        applied = np.where(own, self.actions, STATIONARY)
        _, edge = self._override(poses, applied)
        self.overridden |= valid & ((edge & cfg.override) | self.intruder)
        if self.overridden.any():
            rel = poses[:, :2] - np.asarray(cfg.field_centre_um)
            direction = np.arctan2(-rel[:, 1], -rel[:, 0]) + np.where(self.intruder, math.pi, 0.0)
            steer = steer_towards(direction, poses[:, 2], cfg.heading_tol_rad)
            applied = np.where(self.overridden, steer, applied)
        self.applied = np.where(valid, applied, NO_SPOTS)
        return spot_pattern(poses, np.where(valid, applied, STATIONARY), valid, cfg.spots)


# ---------------------------------------------------------------------------------- one action
def run_action(loop: ActionLoop, lock, frames: Iterable, actions) -> int:
    """Run one action period: ``frames`` yields (t_s, poses_um (N, 3), present (N,)) tracking
    frames on the interlock's clock, or (t_s, poses_um, present, new (N,) bool) with the slots
    that took a new robot at that frame (see :meth:`ActionLoop.update`); each frame's pattern
    goes out through ``lock`` (an active ``rigs.safety.Interlock``). Stops at the first frame at or after the period's end (that
    frame's pattern is not sent: the next action's first frame replaces it), so an action lasts
    whole frames (10 s at 0.3 s frames: 10.2 s). Returns the number of frames used. Any error
    propagates; the interlock switches the laser off."""
    source = iter(frames)
    try:
        t_s, poses_um, present, *_ = next(source)  # a new robot at the first frame gets the action
    except StopIteration:
        raise RuntimeError("the frame source gave no frame for the action") from None
    lock.frame(t_s)
    lock.heartbeat()
    lock.send(loop.begin_action(actions, poses_um, present, t_s))
    count = 1
    while True:
        try:
            t_s, poses_um, present, *new = next(source)
        except StopIteration:
            raise RuntimeError(f"the frame source ended {t_s - loop.t_begin_s:.3f} s into a "
                               f"{loop.config.action_period_s} s action") from None
        lock.frame(t_s)
        lock.heartbeat()
        count += 1
        if loop.done(t_s):
            loop.update(poses_um, present, t_s, *new)  # final flags and poses of the action
            return count
        lock.send(loop.update(poses_um, present, t_s, *new))
