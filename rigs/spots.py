"""Laser spot patterns: from each robot's tracked pose and action to spots in um with average
powers in uW (paper, Materials and Methods), the safety clamp on those powers, and the scan
schedule that realises them on an acousto-optic deflector (dwell and amplitude per spot within
one cycle).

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
    """Safety limits on average power at the sample, applied before every send (the clamp runs
    before the scan schedule, so whatever the policy or a bug asks for, no more reaches the
    sample). ``max_spot_uw`` protects a robot and its surroundings from a single hot spot
    (local boiling, a damaged cap, a stuck particle); ``max_total_uw`` protects the sample as a
    whole from being heated by the sum of all spots (the field of view warming above the
    mixture's demixing temperature everywhere, convection). The total must not exceed the
    scanner's ``ScannerLimits.peak_power_uw``: a clamp above it never binds, and patterns between
    the two are refused by the schedule instead (the laser then goes off). Frozen; validated."""

    max_spot_uw: float = 4.0
    """No spot above this average power, uW (the paper's strongest spot is 2.7 uW)."""
    max_total_uw: float = 600.0
    """Summed average power of all spots, uW (200 robots driven forward need 540 uW); at most
    the default peak power of 1000 uW."""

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
_REL_EPS = 2e-7
"""Relative slack when rounding dwell steps: a few float32 ulps, so that powers read back from a
float32 amplitude (a replayed log, the wire) give the same dwell steps again."""


@dataclass(frozen=True)
class ScannerLimits:
    """The deflector and laser: the beam steps from spot to spot at ``step_rate_hz``, holds each
    spot a whole number of steps at a fraction ``amplitude`` in (0, 1] of the peak power (the
    acousto-optic deflector's diffracted power, set by its RF amplitude) and repeats the cycle.
    A spot's average power is ``peak_power_uw * amplitude * dwell_steps / cycle_steps``: with the
    defaults up to 1000 uW in total, over up to 1024 spots. Frozen; validated."""

    step_rate_hz: float = 100e3
    """Deflector position updates per second (the paper scans at 100 kHz)."""
    peak_power_uw: float = 1000.0
    """Power at the sample while the beam rests on a spot at full amplitude, uW. A lab setting:
    measure it at the sample (beam parked, amplitude 1) and set it here; it bounds the summed
    average power of all spots. The default carries the paper's largest swarm, 200 robots at
    up to 2.8 uW each (560 uW), with room to spare."""
    cycle_s: float = 0.02
    """Length of one scan cycle, s; far below the ~100 ms relaxation of the demixing, so the
    robots feel the average. With the defaults, 2000 steps."""
    min_dwell_steps: int = 1
    """Shortest visit of a spot, in steps (at least the deflector's access time)."""
    max_spots_per_cycle: int = 1024
    """Most spots the controller accepts in one cycle."""
    amplitude_bits: int | None = None
    """Resolution of the controller's amplitude: None (default) takes it as the float32 of the
    wire, so the requested powers are realised to float32 precision; an int b in 1..16 rounds it
    to a multiple of 1 / (2^b - 1) (e.g. 14 for a 14-bit DDS amplitude word; the float32 on the
    wire names each such level unambiguously), and each spot must then be realised within
    ``power_tolerance``."""
    power_tolerance: float = 0.05
    """Largest relative error between requested and realised average power per spot (binds only
    with ``amplitude_bits``)."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for key in ("step_rate_hz", "peak_power_uw", "cycle_s", "power_tolerance"):
            object.__setattr__(self, key, _check_positive(name, key, getattr(self, key)))
        for key in ("min_dwell_steps", "max_spots_per_cycle"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}.{key} must be an int >= 1, got {value!r}")
        bits = self.amplitude_bits
        if bits is not None and (not isinstance(bits, int) or isinstance(bits, bool)
                                 or not 1 <= bits <= 16):
            raise ValueError(f"{name}.amplitude_bits must be None or an int in 1..16, got {bits!r}")
        if self.cycle_steps < self.min_dwell_steps:
            raise ValueError(f"{name}: cycle_s * step_rate_hz = {self.cycle_steps} steps is shorter "
                             f"than min_dwell_steps = {self.min_dwell_steps}")

    @property
    def cycle_steps(self) -> int:
        """Steps per cycle."""
        return int(round(self.cycle_s * self.step_rate_hz))

    @property
    def resolution_uw(self) -> float:
        """Average power of one step per cycle at full amplitude, uW."""
        return self.peak_power_uw / self.cycle_steps

    @property
    def max_spots(self) -> int:
        """Most spots one cycle can hold: ``max_spots_per_cycle`` and the dwell limit."""
        return min(self.max_spots_per_cycle, self.cycle_steps // self.min_dwell_steps)


@dataclass(frozen=True, eq=False)
class ScanSchedule:
    """One scan cycle: spot k is visited for ``dwell_steps[k]`` steps (S,) int64 at ``amplitude[k]``
    (S,) float64 (fraction of the peak power, in (0, 1]; default all 1; sent as float32), in
    pattern order; the rest of the ``cycle_steps`` the beam is blanked. ``power_uw`` (S,) is the
    realised average power, uW."""

    dwell_steps: np.ndarray
    cycle_steps: int
    step_rate_hz: float
    peak_power_uw: float
    amplitude: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        dwell = np.asarray(self.dwell_steps, dtype=np.int64)
        amp = (np.ones(len(dwell)) if self.amplitude is None
               else np.asarray(self.amplitude, dtype=np.float64))
        if dwell.ndim != 1 or amp.shape != dwell.shape:
            raise ValueError(f"ScanSchedule: dwell_steps {dwell.shape} and amplitude {amp.shape} "
                             f"must be two (S,) arrays")
        if not (np.isfinite(amp).all() and (amp > 0).all() and (amp <= 1).all()):
            raise ValueError(f"ScanSchedule.amplitude must be finite and in (0, 1], got {amp}")
        for key, arr in (("dwell_steps", dwell), ("amplitude", amp)):
            arr = arr.copy()
            arr.flags.writeable = False
            object.__setattr__(self, key, arr)

    @property
    def dwell_s(self) -> np.ndarray:
        """(S,) dwell per spot per cycle, s."""
        return self.dwell_steps / self.step_rate_hz

    @property
    def power_uw(self) -> np.ndarray:
        """(S,) realised average power per spot, uW."""
        return self.peak_power_uw * self.amplitude * self.dwell_steps / self.cycle_steps

    @property
    def duty(self) -> float:
        """Fraction of the cycle the beam is on a spot."""
        return float(self.dwell_steps.sum()) / self.cycle_steps

    @property
    def power_fraction(self) -> float:
        """Summed average power over the peak power: the share of the device's capacity in use."""
        return float(self.power_uw.sum()) / self.peak_power_uw


def _nearest_amplitude(amp: np.ndarray, power: np.ndarray, dwell: np.ndarray,
                       device: ScannerLimits) -> np.ndarray:
    """``amp`` (S,) moved by at most one float64 ulp so that ``peak * amp * dwell / cycle``
    gives back ``power`` (S,) as closely as float64 allows (mostly exactly), within (0, 1]."""
    cand = np.stack([amp, np.nextafter(amp, 0.0), np.nextafter(amp, 2.0)])  # (3, S)
    cand = np.clip(cand, np.nextafter(0.0, 1.0), 1.0)
    error = np.abs(device.peak_power_uw * cand * dwell / device.cycle_steps - power)
    return cand[np.argmin(error, axis=0), np.arange(len(amp))]


def _quantised(full_steps: np.ndarray, shortest: np.ndarray, longest: np.ndarray,
               levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per spot the dwell in ``shortest..longest`` (S,) and the amplitude level k / ``levels``
    whose product comes closest to ``full_steps`` (S,) (ties: the longer dwell). Returns (dwell
    (S,) int64, amplitude (S,) float64, 0 where even one level over the shortest dwell is too
    much)."""
    span = int((longest - shortest).max()) + 1
    cand = shortest[:, None] + np.arange(span)[None, :]  # (S, span) candidate dwells
    valid = cand <= longest[:, None]
    level = np.minimum(np.rint(full_steps[:, None] / cand * levels), levels)
    error = np.where(valid, np.abs(level * cand / levels - full_steps[:, None]), np.inf)
    best = span - 1 - np.argmin(error[:, ::-1], axis=1)  # the last (longest) of equal errors
    rows = np.arange(len(full_steps))
    return cand[rows, best], level[rows, best] / levels


def build_schedule(pattern: SpotPattern, device: ScannerLimits) -> ScanSchedule:
    """The dwell and amplitude per spot that realise the pattern's average powers on ``device``.

    Every spot first gets the fewest steps it needs at full amplitude (at least
    ``min_dwell_steps``); the steps left in the cycle are then shared out in proportion to the
    powers, so that all spots run at about the same amplitude (as high as the cycle allows);
    finally each amplitude is set to realise the power exactly (in float64 here; the wire
    carries it as a float32, so the scanner realises it to float32 precision). With
    ``amplitude_bits``, each spot takes the dwell (up to its share) and amplitude level that
    come closest, which must be within ``power_tolerance``. Raises ValueError, naming the limit, for a
    pattern no dwell and amplitude can realise: too many spots, more total power than the peak
    power over a full cycle, or a spot too weak for the amplitude resolution."""
    if not isinstance(pattern, SpotPattern):
        raise TypeError(f"pattern must be a SpotPattern, got {type(pattern).__name__}")
    if not isinstance(device, ScannerLimits):
        raise TypeError(f"device must be a ScannerLimits, got {type(device).__name__}")
    n, cycle = pattern.n_spots, device.cycle_steps
    if n > device.max_spots_per_cycle:
        raise ValueError(f"pattern has {n} spots; the scanner takes at most "
                         f"{device.max_spots_per_cycle} per cycle (max_spots_per_cycle)")
    if n * device.min_dwell_steps > cycle:
        raise ValueError(f"pattern has {n} spots; at min_dwell_steps = {device.min_dwell_steps} a "
                         f"cycle of {cycle} steps holds at most {device.max_spots}")
    power = pattern.power_uw
    total = float(power.sum())
    if total > device.peak_power_uw * (1.0 + _REL_EPS):
        raise ValueError(f"pattern needs {total:.4g} uW in total, more than the peak power "
                         f"peak_power_uw = {device.peak_power_uw} uW that a full cycle at full "
                         f"amplitude gives")
    if n == 0:
        return ScanSchedule(np.zeros(0, np.int64), cycle, device.step_rate_hz, device.peak_power_uw,
                            np.zeros(0))
    full_steps = power / device.resolution_uw  # dwell at amplitude 1
    need = np.maximum(np.ceil(full_steps * (1.0 - _REL_EPS)).astype(np.int64), device.min_dwell_steps)
    spare = cycle - int(need.sum())
    if spare < 0:  # each spot's ceiling: the sum of whole steps can exceed the cycle
        raise ValueError(f"pattern needs {int(need.sum())} whole dwell steps at full amplitude "
                         f"({n} spots, {total:.4g} uW), more than the {cycle} steps of a cycle "
                         f"(peak_power_uw = {device.peak_power_uw} uW, min_dwell_steps = "
                         f"{device.min_dwell_steps})")
    extra = np.floor(power / total * spare * (1.0 + _REL_EPS)).astype(np.int64)
    dwell = need + extra  # sum <= cycle: the floors of shares summing to spare (slack < 1 step)
    amp = np.minimum(full_steps / dwell, 1.0)  # > 1 only by rounding slack
    if device.amplitude_bits is None:
        amp = _nearest_amplitude(amp, power, dwell, device)
    else:
        dwell, amp = _quantised(full_steps, need, dwell, 2 ** device.amplitude_bits - 1)
    weak = amp.astype(np.float32) <= 0  # the wire carries a float32
    if weak.any():
        k = int(np.flatnonzero(weak)[0])
        raise ValueError(f"spot {k} asks for {power[k]:.4g} uW, less than the smallest nonzero "
                         f"amplitude gives over its {dwell[k]} dwell steps (amplitude_bits = "
                         f"{device.amplitude_bits})")
    schedule = ScanSchedule(dwell, cycle, device.step_rate_hz, device.peak_power_uw, amp)
    error = np.abs(schedule.power_uw - power) / power
    if device.amplitude_bits is not None and (error > device.power_tolerance).any():
        k = int(np.argmax(error))
        raise ValueError(f"spot {k} asks for {power[k]:.4g} uW; the nearest realisable power is "
                         f"{schedule.power_uw[k]:.4g} uW (amplitude_bits = {device.amplitude_bits}), "
                         f"off by more than power_tolerance = {device.power_tolerance}")
    return schedule
