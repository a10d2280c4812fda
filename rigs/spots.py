"""Laser spot patterns: from each robot's tracked pose and action to spots in um with average
powers in uW (paper, Materials and Methods), the safety clamp on those powers, and the scan
schedule that realises them on an acousto-optic deflector (dwell per spot within one cycle).

Sits between the control loop (``rigs.control``, which picks the action per robot and frame) and
the laser drivers (``rigs.drivers``, which send the schedule to the scanner). No time, no tracking.

Geometry convention. Spot offsets are given in the robot's *cap frame*: the first coordinate runs
from the sphere's centre towards the cap's centre, the second to the robot's left (90 deg CCW from
its heading, in the simulator's y-up frame). Where the cap sits follows the tracker's
``TrackingConfig.cap_trails`` (default True: the heading points from the cap's centre through the
sphere's centre, so the cap is at the back); set ``SpotConfig.cap_trails`` to the same value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

__all__ = [
    "N_ACTIONS", "BrightSide", "SpotConfig", "SpotPattern", "spot_pattern", "cap_frame",
    "PowerLimits", "clamp_powers", "ScannerLimits", "ScanSchedule", "build_schedule",
]

N_ACTIONS = 4
"""Action ids as in the simulator: 0 stationary, 1 forward, 2 turn left (CCW), 3 turn right (CW)."""

BrightSide = Literal["away", "toward"]


def _check_pair(owner: str, name: str, value) -> tuple[float, float]:
    if (not isinstance(value, (tuple, list)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                       for v in value)):
        raise ValueError(f"{owner}.{name} must be two finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


def _check_positive(owner: str, name: str, value, *, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{owner}.{name} must be a finite number {bound}, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SpotConfig:
    """Per-action spot layout and powers (lab calibration). Offsets in the cap frame (see the
    module docstring): (towards the cap's centre, to the robot's left), um. Frozen; validated."""

    cap_trails: bool = True
    """Where the cap is: True (default) behind the centre, opposite the heading; False in front.
    Must match the tracker's ``TrackingConfig.cap_trails``."""
    robot_radius_um: float = 3.0
    """Sphere radius, um (6 um silica spheres); every spot must lie on the cap, within it."""
    forward_offset_um: tuple[float, float] = (1.5, 0.0)
    """Forward: the one spot's place on the cap, um (cap frame)."""
    forward_power_uw: float = 2.7
    """Forward: its average power, uW."""
    stationary_offset_um: tuple[float, float] = (1.5, 0.0)
    """Stationary: the spot's place (the paper: the forward spot's place), um (cap frame)."""
    stationary_power_uw: float = 0.3
    """Stationary: its average power (reduces rotational diffusion without propelling), uW."""
    turn_offset_um: tuple[float, float] = (1.5, 1.5)
    """Turns: the left-side spot, um (cap frame, second coordinate > 0); the right-side spot is
    its mirror image (first coordinate kept, second negated)."""
    turn_bright_uw: float = 1.7
    """Turns: the brighter of the two spots, uW."""
    turn_dim_uw: float = 1.1
    """Turns: the dimmer spot, uW."""
    bright_side_turns: BrightSide = "away"
    """Side-to-turn sign: "away" (default) means a brighter spot on the robot's left turns it right
    (CW), like a stronger left paddle; "toward" means it turns left. Lab calibration."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not isinstance(self.cap_trails, bool):
            raise TypeError(f"{name}.cap_trails must be a bool, got {self.cap_trails!r}")
        radius = _check_positive(name, "robot_radius_um", self.robot_radius_um)
        for key in ("forward_offset_um", "stationary_offset_um", "turn_offset_um"):
            along, left = _check_pair(name, key, getattr(self, key))
            if along <= 0.0 or math.hypot(along, left) > radius:
                raise ValueError(f"{name}.{key} = {(along, left)} is off the cap: it needs a first "
                                 f"coordinate > 0 and a distance <= robot_radius_um = {radius} um")
            object.__setattr__(self, key, (along, left))
        if self.turn_offset_um[1] <= 0.0:
            raise ValueError(f"{name}.turn_offset_um must be the left-side spot (second coordinate "
                             f"> 0), got {self.turn_offset_um}")
        for key in ("forward_power_uw", "stationary_power_uw", "turn_bright_uw", "turn_dim_uw"):
            object.__setattr__(self, key, _check_positive(name, key, getattr(self, key)))
        if not self.turn_dim_uw < self.turn_bright_uw:
            raise ValueError(f"{name}: turn_dim_uw ({self.turn_dim_uw}) must be below turn_bright_uw "
                             f"({self.turn_bright_uw}); the brighter side decides the turn")
        if not self.stationary_power_uw < self.forward_power_uw:
            raise ValueError(f"{name}: stationary_power_uw ({self.stationary_power_uw}) must be below "
                             f"forward_power_uw ({self.forward_power_uw})")
        if self.bright_side_turns not in get_args(BrightSide):
            raise ValueError(f"{name}.bright_side_turns must be one of {get_args(BrightSide)}, "
                             f"got {self.bright_side_turns!r}")

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """Per action the (up to two) spots: offsets (4, 2, 2) in the cap frame, um, and powers
        (4, 2), uW; a power of 0 marks an unused slot."""
        offsets = np.zeros((N_ACTIONS, 2, 2))
        powers = np.zeros((N_ACTIONS, 2))
        offsets[0, 0], powers[0, 0] = self.stationary_offset_um, self.stationary_power_uw
        offsets[1, 0], powers[1, 0] = self.forward_offset_um, self.forward_power_uw
        along, left = self.turn_offset_um
        offsets[2:, 0], offsets[2:, 1] = (along, left), (along, -left)  # slot 0 left, 1 right side
        # a left (CCW) turn: with "away" the bright spot sits on the right side, with "toward" left
        bright_left_for_ccw = self.bright_side_turns == "toward"
        ccw = (self.turn_bright_uw, self.turn_dim_uw) if bright_left_for_ccw else (
            self.turn_dim_uw, self.turn_bright_uw)
        powers[2], powers[3] = ccw, ccw[::-1]
        return offsets, powers


# ---------------------------------------------------------------------------------- pattern
def _as_array(name: str, value, dtype, shape_tail: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(S" + "".join(f", {d}" for d in shape_tail) + ")"
        raise ValueError(f"SpotPattern.{name} must have shape {want}, got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class SpotPattern:
    """The spots in force: S spots with positions ``pos_um`` (S, 2) float64 (simulator frame,
    y up), average powers ``power_uw`` (S,) float64 (> 0) and the robot slot each belongs to,
    ``owner`` (S,) int64. An empty pattern (S = 0) means the laser is off. Arrays are read-only."""

    pos_um: np.ndarray
    power_uw: np.ndarray
    owner: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        pos_um = _as_array("pos_um", self.pos_um, np.float64, (2,))
        power_uw = _as_array("power_uw", self.power_uw, np.float64, ())
        owner = np.full(len(power_uw), -1, np.int64) if self.owner is None else _as_array(
            "owner", self.owner, np.int64, ())
        if not len(pos_um) == len(power_uw) == len(owner):
            raise ValueError(f"SpotPattern arrays disagree on the number of spots: pos_um "
                             f"{len(pos_um)}, power_uw {len(power_uw)}, owner {len(owner)}")
        if not np.isfinite(pos_um).all():
            raise ValueError("SpotPattern.pos_um must be finite (a NaN pose gives no spot)")
        if not (np.isfinite(power_uw).all() and (power_uw > 0).all()):
            raise ValueError(f"SpotPattern.power_uw must be finite and > 0, got {power_uw}")
        for key, arr in (("pos_um", pos_um), ("power_uw", power_uw), ("owner", owner)):
            arr = arr.copy()
            arr.flags.writeable = False
            object.__setattr__(self, key, arr)

    @classmethod
    def empty(cls) -> "SpotPattern":
        """No spots: the laser off."""
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64))

    @property
    def n_spots(self) -> int:
        return len(self.power_uw)

    @property
    def is_off(self) -> bool:
        return self.n_spots == 0

    @property
    def total_power_uw(self) -> float:
        return float(self.power_uw.sum())

    def robot_power_uw(self, n_robots: int) -> np.ndarray:
        """(n_robots,) summed average power per owner slot, uW (spots without an owner skipped)."""
        keep = (self.owner >= 0) & (self.owner < n_robots)
        return np.bincount(self.owner[keep], self.power_uw[keep], minlength=n_robots)

    def with_powers(self, power_uw: np.ndarray) -> "SpotPattern":
        """The same spots with other average powers (S,), uW."""
        return SpotPattern(self.pos_um, power_uw, self.owner)


def cap_frame(theta_rad: np.ndarray, cap_trails: bool) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (..., 2) of the cap frame for headings ``theta_rad`` (...,): towards the cap's
    centre, and to the robot's left (90 deg CCW from the heading; y-up frame)."""
    heading = np.stack([np.cos(theta_rad), np.sin(theta_rad)], -1)
    left = np.stack([-heading[..., 1], heading[..., 0]], -1)
    return (-heading if cap_trails else heading), left


def _check_robots(poses_um, actions, present) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    poses_um = np.asarray(poses_um, dtype=np.float64)
    if poses_um.ndim != 2 or poses_um.shape[1] != 3:
        raise ValueError(f"poses_um must have shape (N, 3) (x_um, y_um, theta_rad), got {poses_um.shape}")
    n = len(poses_um)
    actions = np.asarray(actions)
    if actions.shape != (n,) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be ({n},) integers in 0..{N_ACTIONS - 1}, got {actions.dtype} "
                         f"{actions.shape}")
    present = np.asarray(present)
    if present.shape != (n,) or present.dtype != np.bool_:
        raise ValueError(f"present must be a ({n},) bool mask, got {present.dtype} {present.shape}")
    bad = present & ((actions < 0) | (actions >= N_ACTIONS))
    if bad.any():
        raise ValueError(f"actions must be in 0..{N_ACTIONS - 1}; robots {np.flatnonzero(bad)} have "
                         f"{actions[bad]}")
    if not np.isfinite(poses_um[present]).all():
        raise ValueError(f"present robots need finite poses; NaN/inf at robots "
                         f"{np.flatnonzero(present & ~np.isfinite(poses_um).all(1))}")
    return poses_um, actions.astype(np.int64), present


def spot_pattern(poses_um, actions, present, config: SpotConfig) -> SpotPattern:
    """The spots for N robots: ``poses_um`` (N, 3) x_um, y_um, theta_rad (y up, CCW); ``actions``
    (N,) ints 0..3; ``present`` (N,) bool (absent robots get no spots, their pose and action are
    ignored). Spots are ordered by robot, then by the action's spot slot."""
    if not isinstance(config, SpotConfig):
        raise TypeError(f"config must be a SpotConfig, got {type(config).__name__}")
    poses_um, actions, present = _check_robots(poses_um, actions, present)
    offsets, powers = config.table()
    idx = np.flatnonzero(present)
    off = offsets[actions[idx]]  # (K, 2 slots, 2)
    pw = powers[actions[idx]]  # (K, 2 slots)
    to_cap, left = cap_frame(poses_um[idx, 2], config.cap_trails)  # (K, 2) each
    pos = (poses_um[idx, None, :2] + off[..., :1] * to_cap[:, None] + off[..., 1:] * left[:, None])
    used = pw > 0
    return SpotPattern(pos[used], pw[used], np.broadcast_to(idx[:, None], used.shape)[used])


# ---------------------------------------------------------------------------------- safety clamp
@dataclass(frozen=True)
class PowerLimits:
    """Safety limits on average power at the sample, applied before every send. Frozen."""

    max_spot_uw: float = 4.0
    """No spot above this average power, uW (the paper's strongest spot is 2.7 uW)."""
    max_total_uw: float = 600.0
    """Summed average power of all spots, uW (200 robots driven forward need 540 uW)."""

    def __post_init__(self) -> None:
        for key in ("max_spot_uw", "max_total_uw"):
            object.__setattr__(self, key, _check_positive(type(self).__name__, key, getattr(self, key)))


def clamp_powers(pattern: SpotPattern, limits: PowerLimits) -> tuple[SpotPattern, bool]:
    """Clamp each spot to ``limits.max_spot_uw``, then scale all spots down together if their sum
    exceeds ``limits.max_total_uw``. Returns (the clamped pattern, whether anything changed)."""
    if not isinstance(pattern, SpotPattern):
        raise TypeError(f"pattern must be a SpotPattern, got {type(pattern).__name__}")
    power = np.minimum(pattern.power_uw, limits.max_spot_uw)
    total = power.sum()
    if total > limits.max_total_uw:
        power = power * (limits.max_total_uw / total)
    changed = not np.array_equal(power, pattern.power_uw)
    return (pattern.with_powers(power) if changed else pattern), changed


# ---------------------------------------------------------------------------------- scan schedule
@dataclass(frozen=True)
class ScannerLimits:
    """The deflector and laser: the beam steps from spot to spot at ``step_rate_hz``, holds each
    spot a whole number of steps and repeats the cycle; a spot's average power is the peak power
    times its share of the cycle. Frozen; validated."""

    step_rate_hz: float = 100e3
    """Deflector position updates per second (the paper scans at 100 kHz)."""
    peak_power_uw: float = 200.0
    """Power at the sample while the beam rests on a spot, uW."""
    cycle_s: float = 0.02
    """Length of one scan cycle, s; far below the ~100 ms relaxation of the demixing, so the
    robots feel the average. With the defaults, 2000 steps: power resolution 0.1 uW."""
    min_dwell_steps: int = 1
    """Shortest visit of a spot, in steps."""
    max_spots_per_cycle: int = 1024
    """Most spots the controller accepts in one cycle."""
    power_tolerance: float = 0.05
    """Largest relative error between requested and realised average power per spot."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for key in ("step_rate_hz", "peak_power_uw", "cycle_s", "power_tolerance"):
            object.__setattr__(self, key, _check_positive(name, key, getattr(self, key)))
        for key in ("min_dwell_steps", "max_spots_per_cycle"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}.{key} must be an int >= 1, got {value!r}")
        if self.cycle_steps < self.min_dwell_steps:
            raise ValueError(f"{name}: cycle_s * step_rate_hz = {self.cycle_steps} steps is shorter "
                             f"than min_dwell_steps = {self.min_dwell_steps}")

    @property
    def cycle_steps(self) -> int:
        """Steps per cycle."""
        return int(round(self.cycle_s * self.step_rate_hz))

    @property
    def resolution_uw(self) -> float:
        """Average power of one step per cycle, uW."""
        return self.peak_power_uw / self.cycle_steps


@dataclass(frozen=True, eq=False)
class ScanSchedule:
    """One scan cycle: spot k is visited for ``dwell_steps[k]`` steps (S,) int64, in pattern
    order; the rest of the ``cycle_steps`` the beam is blanked. ``power_uw`` (S,) is the realised
    average power, uW."""

    dwell_steps: np.ndarray
    cycle_steps: int
    step_rate_hz: float
    peak_power_uw: float

    @property
    def dwell_s(self) -> np.ndarray:
        """(S,) dwell per spot per cycle, s."""
        return self.dwell_steps / self.step_rate_hz

    @property
    def power_uw(self) -> np.ndarray:
        """(S,) realised average power per spot, uW."""
        return self.peak_power_uw * self.dwell_steps / self.cycle_steps

    @property
    def duty(self) -> float:
        """Fraction of the cycle the beam is on a spot."""
        return float(self.dwell_steps.sum()) / self.cycle_steps


def build_schedule(pattern: SpotPattern, device: ScannerLimits) -> ScanSchedule:
    """The dwell per spot that realises the pattern's average powers on ``device``; raises
    ValueError (saying which limit) for a pattern it cannot realise."""
    if not isinstance(pattern, SpotPattern):
        raise TypeError(f"pattern must be a SpotPattern, got {type(pattern).__name__}")
    if not isinstance(device, ScannerLimits):
        raise TypeError(f"device must be a ScannerLimits, got {type(device).__name__}")
    if pattern.n_spots > device.max_spots_per_cycle:
        raise ValueError(f"pattern has {pattern.n_spots} spots; the scanner takes at most "
                         f"{device.max_spots_per_cycle} per cycle")
    total = pattern.total_power_uw
    if total > device.peak_power_uw * (1.0 + 1e-12):  # 1e-12: float sum of exactly-fitting powers
        raise ValueError(f"pattern needs {total:.3f} uW in total, more than the peak power "
                         f"{device.peak_power_uw} uW (the spots' shares of the cycle would exceed 1)")
    steps = np.rint(pattern.power_uw / device.resolution_uw).astype(np.int64)
    short = steps < device.min_dwell_steps
    if short.any():
        raise ValueError(f"spots {np.flatnonzero(short)} ask for {pattern.power_uw[short]} uW, below "
                         f"the shortest dwell ({device.min_dwell_steps} steps = "
                         f"{device.min_dwell_steps * device.resolution_uw:.4g} uW)")
    realised = steps * device.resolution_uw
    error = np.abs(realised - pattern.power_uw) / pattern.power_uw
    if (error > device.power_tolerance).any():
        k = int(np.argmax(error))
        raise ValueError(f"spot {k} asks for {pattern.power_uw[k]:.4g} uW; the nearest realisable "
                         f"power is {realised[k]:.4g} uW (resolution {device.resolution_uw:.4g} uW), "
                         f"off by more than power_tolerance = {device.power_tolerance}")
    if steps.sum() > device.cycle_steps:
        raise ValueError(f"the spots need {int(steps.sum())} dwell steps, more than the "
                         f"{device.cycle_steps} of one cycle")
    return ScanSchedule(steps, device.cycle_steps, device.step_rate_hz, device.peak_power_uw)
