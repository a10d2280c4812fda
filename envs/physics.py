"""The physics engine: laser-driven microrobots, rigid bead rods and fixed obstacles (MODEL.md §2).

Pure numpy arrays in, numpy arrays out; the substep loop runs in numba kernels
(``swarm_rl.envs.kernels``) parallel over independent worlds. Everything above it (the TorchRL
env, counterfactual credit, the rig emulator) calls :func:`step`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numba
import numpy as np

from swarm_rl.envs import forces, kernels
from swarm_rl.envs import lockstep as _lockstep
from swarm_rl.envs.noise import draw_keys
from swarm_rl.keys import N_ACTIONS  # 0 stationary, 1 forward, 2 left (CCW), 3 right (CW)

__all__ = ["PhysicsParams", "StepInfo", "step", "drive", "N_ACTIONS"]


@dataclass(frozen=True)
class PhysicsParams:
    """Parameters of the overdamped robot/rod model. Frozen; derive variants with ``replace``.

    Time is in "s": in the reference preset one action is ``n_substeps * dt_s`` = 0.9 time units,
    which stands for a 10 s lab action (MODEL.md §0); in the experiment preset it is 10 s.
    """

    dt_s: float = 0.001
    """Euler-Maruyama substep, s."""
    n_substeps: int = 900
    """Substeps per action (one call of :func:`step`)."""
    v_forward_um_s: float = 7.3
    """Propulsion speed of action 1 (forward), um/s (``vel_act``)."""
    v_turn_um_s: float = 2.3
    """Propulsion speed during actions 2/3 (turns), um/s (``vel_tor``)."""
    omega_turn_rad_s: float = 122.0 / 350.0
    """Turning rate of actions 2 (+) and 3 (-), rad/s (``torque * Dr``)."""
    speed_noise_um_s: float = 7.3 * 0.5
    """Std of the white per-substep speed noise of active robots, um/s (``vel_act*vel_noise_fact``;
    the authors apply it to turns too)."""
    d_t_um2_s: float = 0.014
    """Translational diffusion coefficient, um^2/s."""
    d_r_rad2_s: float = 1.0 / 350.0
    """Rotational diffusion coefficient while the laser drives the robot, rad^2/s."""
    d_r_stationary_rad2_s: float = 1.0 / 350.0
    """Rotational diffusion while stationary (action 0, or after the stop rule), rad^2/s.
    The lab's weak stationary spot reduces it; the reference model has no such reduction."""
    d_t_turn_um2_s: float = 0.0
    """Extra translational diffusion while turning, um^2/s (the lab's stochastic turn
    displacement; 0 in the reference model)."""
    eta: float = 5.027
    """Viscosity-like drag constant of the authors' engine (``etaLiq``)."""
    sigma_c_um: float = 6.8
    """Interaction cutoff and LJ length of the repulsive kernel, um (``ss``)."""
    force_cap_frac: float = 0.05
    """Force cap on the kernel scalar g: ``f_max = force_cap_frac * zeta_c / dt_s``."""
    n_beads: int = 60
    """Beads per rod (``n_rod``)."""
    rod_length_um: float = 96.0
    """First-to-last bead distance, um (``l_rod``)."""
    mu_k: float = 1.8
    """The authors' contact parameter: <= 1 removes that fraction of the axial bead force; > 1
    removes all of it and adds Coulomb friction with coefficient ``mu_k - 1`` (MODEL.md §2.3)."""
    fr_rod: float = 4.0
    """Multiplier on the slender-body rod drags (4 for rotation, 3 for transport)."""
    stop_distance_um: float = math.inf
    """Forward actions switch to stationary once the robot is this far from its start, um
    (the rig's stop rule; inf = never)."""
    stop_angle_rad: float = math.inf
    """Turn actions switch to stationary once the heading changed this much, rad (inf = never)."""
    stop_check_every: int = 1
    """The stop rule is checked every this many substeps (the rig's tracking period)."""
    skin_um: float = 2.0
    """Verlet-list skin, um: a numerical choice that does not change results."""
    name: str = field(default="custom", compare=False)
    """Preset name, for logs."""

    def __post_init__(self) -> None:
        positive = ("dt_s", "eta", "sigma_c_um", "force_cap_frac", "rod_length_um", "fr_rod",
                    "skin_um", "stop_distance_um", "stop_angle_rad")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and not math.isnan(value)):
                raise ValueError(f"PhysicsParams.{name} must be a positive number, got {value!r}")
        nonneg = ("v_forward_um_s", "v_turn_um_s", "omega_turn_rad_s", "speed_noise_um_s",
                  "d_t_um2_s", "d_r_rad2_s", "d_r_stationary_rad2_s", "d_t_turn_um2_s", "mu_k")
        for name in nonneg:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"PhysicsParams.{name} must be a finite number >= 0, got {value!r}")
        for name, low in (("n_substeps", 1), ("n_beads", 2), ("stop_check_every", 1)):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise ValueError(f"PhysicsParams.{name} must be an integer >= {low}, got {value!r}")

    # ------------------------------------------------------------------ presets
    @classmethod
    def reference(cls, **overrides) -> "PhysicsParams":
        """The authors' engine exactly (MODEL.md §2, §8): 900 x 1 ms substeps per action."""
        return cls._preset("reference", {}, overrides)

    @classmethod
    def experiment(cls, **overrides) -> "PhysicsParams":
        """Matched to the lab statistics the paper reports (Fig. 3, Methods); see the module
        docs of :mod:`swarm_rl.envs.physics` and ``tests/envs/test_physics_experiment.py``.

        10 s actions (500 x 20 ms); the laser switches to stationary once a robot has moved 6 um
        (forward) or turned pi/5 (turns), checked at the rig's ~3.3 Hz tracking rate.
        How each number was matched (single free robot):

        - forward: 1.0 um/s reaches 6 um after ~6 s, i.e. the paper's "one tenth of the diameter
          per second" averaged over the 10 s action; mean displacement ~6.1 um.
        - turns: pi/5 at 0.16 rad/s takes ~4 s; the remaining ~6 s stationary with
          ``d_r_stationary`` = 0.0013 rad^2/s spread the final angle to FWHM ~17 deg.
          0.6 um/s along the heading plus 0.35 um^2/s of extra diffusion while turning give the
          ~3 um, direction-variable, on average forward turn displacement.
        - forward orientation FWHM ~30 deg: ``d_r`` = 0.0033 rad^2/s while driven (~6 s) plus the
          stationary rest. A pure stationary action then spreads by FWHM ~22 deg (the paper's
          ~30 deg for it cannot be met together with its 17 deg for turns by one stationary
          diffusion coefficient; the turn figure was kept).
        - D = 0.03 um^2/s.
        """
        values = dict(
            dt_s=0.02, n_substeps=500, v_forward_um_s=1.0, v_turn_um_s=0.6,
            omega_turn_rad_s=0.16, speed_noise_um_s=0.1, d_t_um2_s=0.03, d_r_rad2_s=0.0033,
            d_r_stationary_rad2_s=0.0013, d_t_turn_um2_s=0.35, stop_distance_um=6.0,
            stop_angle_rad=math.pi / 5, stop_check_every=15,
        )
        return cls._preset("experiment", values, overrides)

    @classmethod
    def _preset(cls, name: str, values: dict, overrides: dict) -> "PhysicsParams":
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ValueError(f"unknown PhysicsParams field(s) {unknown}; valid fields: {sorted(valid)}")
        merged = {**values, **overrides}
        merged.setdefault("name", name)
        return cls(**merged)

    def replace(self, **overrides) -> "PhysicsParams":
        """A copy with some fields changed (unknown names are an error)."""
        return self._preset(self.name, dataclasses.asdict(self), overrides)

    def coarse_params(self, n_substeps: int) -> "PhysicsParams":
        """The same action duration in ``n_substeps`` longer substeps: the physics of a cheaper
        re-simulation model for counterfactual credit (its agreement with the exact model is
        measured by ``benchmarks/credit.py``)."""
        if isinstance(n_substeps, bool) or not isinstance(n_substeps, (int, np.integer)) or n_substeps < 1:
            raise ValueError(f"n_substeps must be an integer >= 1, got {n_substeps!r}")
        duration = self.dt_s * self.n_substeps
        return self.replace(dt_s=duration / int(n_substeps), n_substeps=int(n_substeps))

    # ------------------------------------------------------------------ derived constants
    @property
    def action_duration_s(self) -> float:
        return self.dt_s * self.n_substeps

    @property
    def zeta_c(self) -> float:
        """Robot translational drag, eta * 6 pi * sigma_c / 2 (also the kernel strength eps)."""
        return self.eta * 6.0 * math.pi * self.sigma_c_um / 2.0

    @property
    def _log_aspect(self) -> float:
        return math.log(self.rod_length_um / self.sigma_c_um)

    @property
    def zeta_par(self) -> float:
        """Rod drag along its axis, fr_rod * eta * 2 pi L / ln p."""
        return self.fr_rod * self.eta * 2.0 * math.pi * self.rod_length_um / self._log_aspect

    @property
    def zeta_perp(self) -> float:
        """Rod drag across its axis, fr_rod * eta * 4 pi L / (ln p + 1)."""
        return self.fr_rod * self.eta * 4.0 * math.pi * self.rod_length_um / (self._log_aspect + 1.0)

    @property
    def zeta_rot(self) -> float:
        """Rod rotational drag, fr_rod * eta * pi L^3 / (3 ln p)."""
        return self.fr_rod * self.eta * math.pi * self.rod_length_um**3 / (3.0 * self._log_aspect)

    @property
    def bead_spacing_um(self) -> float:
        return self.rod_length_um / (self.n_beads - 1)

    @property
    def force_cap(self) -> float:
        return self.force_cap_frac * self.zeta_c / self.dt_s

    @property
    def tangential_removal(self) -> float:
        """Fraction of the axial bead force removed from robot-rod contacts (mu_K clipped to 1)."""
        return min(self.mu_k, 1.0)

    @property
    def friction_mu(self) -> float:
        """Coulomb friction coefficient along the rod (mu_k - 1 when mu_k > 1, else 0)."""
        return max(self.mu_k - 1.0, 0.0)


@dataclass(frozen=True)
class StepInfo:
    """What a step reports besides the new state."""

    noise_keys: np.ndarray | None
    """(W,) uint64 noise key per world (pass as ``noise_keys`` to replay); None if noiseless."""
    capped_contacts: np.ndarray
    """(W,) int64 number of (contact, substep) pairs where the force cap bound. The authors'
    engine printed a line for each; a nonzero count means overlapping bodies."""


class _Packed(NamedTuple):
    """What the kernels need of one :class:`PhysicsParams` (read-only arrays, cached)."""

    record: np.ndarray
    """(1,) :data:`forces.PARAMS_DTYPE` parameter record, the stop rule as in the params."""
    record_free: np.ndarray
    """The same without the stop rule (:func:`drive`)."""
    speed: np.ndarray
    """(4,) drive speed of each action id, um/s."""
    turn: np.ndarray
    """(4,) turning rate of each action id, rad/s."""
    cls: np.ndarray
    """(4,) int64 noise class of each action id."""


@functools.lru_cache(maxsize=64)
def _packed_params(p: PhysicsParams) -> _Packed:
    """The kernels' inputs of ``p``, built once per params (one hash lookup per call)."""
    v = np.array([0.0, p.v_forward_um_s, p.v_turn_um_s, p.v_turn_um_s])
    w = np.array([0.0, 0.0, p.omega_turn_rad_s, -p.omega_turn_rad_s])
    c = np.array([forces.STATIONARY, forces.FORWARD, forces.TURNING, forces.TURNING],
                 dtype=np.int64)
    out = _Packed(_record(p, stop_rule=True), _record(p, stop_rule=False), v, w, c)
    for a in out:
        a.flags.writeable = False
    return out


def _record(p: PhysicsParams, *, stop_rule: bool) -> np.ndarray:
    """The kernels' parameter record of ``p``: named fields, derived constants computed once."""
    dt = p.dt_s
    zeta = p.zeta_c
    sigma = p.sigma_c_um
    d = p.bead_spacing_um
    # noise amplitudes per substep, as velocities: sqrt(2 D / dt)
    rm = math.sqrt(2.0 * p.d_t_um2_s / dt)
    sv = p.speed_noise_um_s
    rturn = math.sqrt(2.0 * p.d_t_turn_um2_s / dt)
    stop_d = p.stop_distance_um if stop_rule else math.inf
    stop_a = p.stop_angle_rad if stop_rule else math.inf
    rod_len = d * (p.n_beads - 1)
    values = dict(
        dt=dt, zeta=zeta, inv_zeta=1.0 / zeta, dt_zeta=dt / zeta, zeta_par=p.zeta_par,
        zeta_perp=p.zeta_perp, zeta_rot=p.zeta_rot, sigma=sigma, sigma2=sigma * sigma,
        fmax=p.force_cap,
        eps12=12.0 * zeta,  # eps = zeta_c in the authors' engine
        rcap2=_cap_radius2(p), d=d, inv_d=1.0 / d, c_beads=0.5 * (p.n_beads - 1),
        rod_len=rod_len, lim=0.5 * rod_len + sigma, keep_t=1.0 - p.tangential_removal,
        mu_f=p.friction_mu, rm=rm, rr=math.sqrt(2.0 * p.d_r_rad2_s / dt),
        rrs=math.sqrt(2.0 * p.d_r_stationary_rad2_s / dt),
        s_par_fwd=math.sqrt(rm * rm + sv * sv),  # noise along the heading, forward
        s_par_turn=math.sqrt(rm * rm + sv * sv + rturn * rturn),  # ... turning
        s_perp_turn=math.sqrt(rm * rm + rturn * rturn),  # across the heading, turning
        stop_d2=stop_d * stop_d, stop_a=stop_a,
        rc2=(sigma + p.skin_um) * (sigma + p.skin_um), half_skin2=0.25 * p.skin_um * p.skin_um,
        n_beads=p.n_beads, check_every=p.stop_check_every,
        use_stop=math.isfinite(stop_d * stop_d) or math.isfinite(stop_a),
    )
    rec = np.zeros(1, dtype=forces.PARAMS_DTYPE)
    for name, value in values.items():
        rec[name] = value
    return rec


def _cap_radius2(p: PhysicsParams) -> float:
    """A squared distance beyond which the force cap cannot bind (g is decreasing on (0, sigma)):
    the root of g(r^2) = f_max by bisection, widened by 5%. The lock-step kernel skips its
    capped-contact bookkeeping for robots that no bead can come this close to."""
    sigma2 = p.sigma_c_um ** 2
    eps12 = 12.0 * p.zeta_c

    def g(r2):
        s6 = (sigma2 / r2) ** 3
        return eps12 * (s6 * s6 - s6) / r2

    lo, hi = 1e-12 * sigma2, sigma2
    if g(lo) <= p.force_cap:
        return 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) > p.force_cap else (lo, mid)
    return min(1.05 * hi, sigma2)


def _lockstep_groups(robots, rods, obst) -> np.ndarray | None:
    """Group boundaries (G + 1,) for :func:`lockstep.simulate_groups`: runs of at least MIN_LANES
    consecutive worlds with identical start states, each cut into near-equal groups of at most
    MAX_LANES (shorter runs: one world per group); None when there is no such run."""
    w = robots.shape[0]
    same = (robots[1:] == robots[:-1]).all(axis=(1, 2)) & (rods[1:] == rods[:-1]).all(axis=(1, 2))
    if obst.shape[1]:
        same &= (obst[1:] == obst[:-1]).all(axis=(1, 2))
    if not same.any():
        return None
    return _groups_of_runs(np.concatenate([[0], np.flatnonzero(~same) + 1, [w]]))


def _groups_of_runs(run_starts: np.ndarray) -> np.ndarray | None:
    """Lock-step group boundaries from the boundaries (S + 1,) of runs of worlds that share
    their start state (see :func:`_lockstep_groups`); None when no run has MIN_LANES worlds."""
    lengths = np.diff(run_starts)
    if (lengths < _lockstep.MIN_LANES).all():
        return None
    # groups run in parallel: keep at least as many as there are threads where runs allow it
    max_lanes = _lockstep.MAX_LANES
    if (-(-lengths // max_lanes)).sum() < numba.get_num_threads():
        max_lanes = _lockstep.LANE_BLOCK
    starts = [0]
    for a, b in zip(run_starts[:-1], run_starts[1:]):
        if b - a < _lockstep.MIN_LANES:  # too few to fill the vectors: one world at a time
            starts.extend(range(a + 1, b + 1))
            continue
        n_groups = -(-(b - a) // max_lanes)
        starts.extend(a + ((b - a) * np.arange(1, n_groups + 1)) // n_groups)
    return np.asarray(starts, dtype=np.int64)


def _given_runs(runs, robots, rods, obst) -> np.ndarray:
    """Check the caller's runs of shared start states (S + 1,): 0 first, W last, increasing, and
    (a cheap check of the layout, not of every world) each run's last world equal to its first."""
    w = robots.shape[0]
    starts = np.asarray(runs)
    if (starts.ndim != 1 or len(starts) < 2 or not np.issubdtype(starts.dtype, np.integer)
            or starts[0] != 0 or starts[-1] != w or (np.diff(starts) < 1).any()):
        raise ValueError(f"same_start_runs must be increasing integer run boundaries from 0 to W = {w}, "
                         f"got {runs!r}")
    first, last = starts[:-1], starts[1:] - 1
    if not ((robots[first] == robots[last]).all() and (rods[first] == rods[last]).all()
            and (obst[first] == obst[last]).all()):
        raise ValueError("same_start_runs: a run's worlds do not share their start state")
    return starts.astype(np.int64)


def _as_state(name: str, value, ndim: int, last: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != ndim or arr.shape[-1] != last:
        want = "(W, N, 3)" if name == "robots" else "(W, R, 3)" if name == "rods" else f"(..., {last})"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    out = np.array(arr, dtype=np.float64, order="C", copy=True)
    if not np.isfinite(out).all():
        bad = np.argwhere(~np.isfinite(out))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(b) for b in bad)})")
    return out


def step(robots, rods, actions, params: PhysicsParams, rng: np.random.Generator | None = None,
         present=None, obstacles=None, *, noise_keys=None, return_info: bool = False,
         lockstep: bool = True, same_start_runs=None):
    """Advance W independent worlds by one action (``params.n_substeps`` substeps).

    Args:
        robots: (W, N, 3) x_um, y_um, theta_rad.
        rods: (W, R, 3) centre X_um, Y_um and axis angle phi_rad (R may be 0).
        actions: (W, N) integers in {0 stay, 1 forward, 2 left/CCW, 3 right/CW}.
        params: the model.
        rng: ``numpy.random.Generator`` for a noisy step (reproducible from its seed); None for
            noiseless. Consumes exactly one 64-bit key per world.
        present: (W, N) bool; an absent robot exerts and feels nothing and does not move, which
            equals simulating the world without it. Default all present.
        obstacles: (K, 2) shared or (W, K, 2) per world, fixed points in um.
        noise_keys: (W,) uint64 keys of an earlier step (``StepInfo.noise_keys``) to replay its
            noise exactly; overrides ``rng``.
        return_info: also return a :class:`StepInfo`.
        lockstep: run consecutive worlds that start from the same robots, rods and obstacles
            (the counterfactual re-simulations of one real step) in lock-step groups of up to
            ``lockstep.MAX_LANES``, vectorised across worlds (``swarm_rl.envs.lockstep``). The
            result is bit-for-bit the same either way; False forces one world at a time.
        same_start_runs: (S + 1,) boundaries of the runs of consecutive worlds that the caller
            built from one start state each (e.g. a credit model's virtual and one-robot-removed
            worlds, env by env): lock-step groups are cut from these runs without comparing
            every world's state. None: found by comparison.

    Returns:
        New arrays ``(robots, rods)`` (float64), or ``(robots, rods, info)``. Inputs are never
        modified.
    """
    if not isinstance(params, PhysicsParams):
        raise TypeError(f"params must be a PhysicsParams, got {type(params).__name__}")
    robots, rods = _check_states(robots, rods)
    w, n = robots.shape[:2]
    acts = np.asarray(actions)
    if not (np.issubdtype(acts.dtype, np.integer) or acts.dtype == np.bool_):
        raise TypeError(f"actions must be integers in 0..3, got dtype {acts.dtype}")
    if acts.shape != (w, n):
        raise ValueError(f"actions must have shape (W, N) = {(w, n)}, got {acts.shape}")
    acts = np.ascontiguousarray(acts, dtype=np.int64)
    if acts.size and (acts.min() < 0 or acts.max() >= N_ACTIONS):
        bad = np.argwhere((acts < 0) | (acts >= N_ACTIONS))[0]
        raise ValueError(f"action ids must be in 0..3, got {int(acts[tuple(bad)])} at {tuple(int(b) for b in bad)}")
    pres = _check_present(present, w, n)
    obst = _check_obstacles(obstacles, w)
    keys, noisy = _noise_keys(rng, noise_keys, w)
    capped = np.zeros(w, dtype=np.int64)
    starts = None
    if lockstep and w > 1:
        starts = (_lockstep_groups(robots, rods, obst) if same_start_runs is None
                  else _groups_of_runs(_given_runs(same_start_runs, robots, rods, obst)))
    packed = _packed_params(params)
    _simulate(robots, rods, packed.speed[acts], packed.turn[acts], packed.cls[acts], pres, obst,
              keys, noisy, packed.record, params.n_substeps, capped, starts)
    if return_info:
        return robots, rods, StepInfo(noise_keys=keys if noisy else None, capped_contacts=capped)
    return robots, rods


def _simulate(robots, rods, speed, turn, cls, pres, obst, keys, noisy, prm, n_sub, capped,
              starts):
    """Run the kernels in place on validated arrays: lock-step groups ``starts`` (G + 1,), or
    one world at a time where None."""
    if starts is not None:
        # groups differ in cost (how many worlds, how many contacts): hand them out one by one
        with numba.parallel_chunksize(1):
            _lockstep.simulate_groups(robots, rods, speed, turn, cls, pres, obst, keys, noisy, prm,
                                      n_sub, capped, starts)
    elif robots.shape[0] == 1:  # no thread-pool dispatch for one world
        kernels.simulate_serial(robots, rods, speed, turn, cls, pres, obst, keys, noisy, prm,
                                n_sub, capped)
    else:
        with numba.parallel_chunksize(1):  # worlds differ in cost (contacts): one by one
            kernels.simulate(robots, rods, speed, turn, cls, pres, obst, keys, noisy, prm, n_sub,
                             capped)


def _check_states(robots, rods) -> tuple[np.ndarray, np.ndarray]:
    """Fresh float64 copies of the (W, N, 3) robots and (W, R, 3) rods, checked."""
    robots = _as_state("robots", robots, 3, 3)
    rods = _as_state("rods", rods, 3, 3)
    if rods.shape[0] != robots.shape[0]:
        raise ValueError(f"rods has {rods.shape[0]} worlds but robots has {robots.shape[0]}")
    return robots, rods


def _check_present(present, w: int, n: int) -> np.ndarray:
    if present is None:
        return np.ones((w, n), dtype=np.bool_)
    pres = np.asarray(present)
    if pres.dtype != np.bool_:
        raise TypeError(f"present must be a bool array, got dtype {pres.dtype}")
    if pres.shape != (w, n):
        raise ValueError(f"present must have shape (W, N) = {(w, n)}, got {pres.shape}")
    return np.ascontiguousarray(pres)


def _check_obstacles(obstacles, w: int) -> np.ndarray:
    if obstacles is None:
        return np.zeros((w, 0, 2))
    obst = np.asarray(obstacles, dtype=np.float64)
    if obst.ndim == 2 and obst.shape[-1] == 2:
        obst = np.broadcast_to(obst, (w,) + obst.shape)
    elif not (obst.ndim == 3 and obst.shape[-1] == 2 and obst.shape[0] == w):
        raise ValueError(f"obstacles must have shape (K, 2) or (W, K, 2) with W = {w}, got {obst.shape}")
    obst = np.ascontiguousarray(obst)
    if not np.isfinite(obst).all():
        raise ValueError("obstacles contain NaN or inf")
    return obst


def _noise_keys(rng, noise_keys, w: int) -> tuple[np.ndarray, bool]:
    """(W,) uint64 keys and whether the step is noisy."""
    if noise_keys is not None:
        keys = np.asarray(noise_keys)
        if keys.shape != (w,) or not np.issubdtype(keys.dtype, np.integer):
            raise ValueError(f"noise_keys must be (W,) = ({w},) integers, got {keys.shape} {keys.dtype}")
        return np.ascontiguousarray(keys.astype(np.uint64, copy=False)), True
    if rng is not None:
        return draw_keys(rng, w), True
    return np.zeros(w, dtype=np.uint64), False


def _check_drive(name: str, value, w: int, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)) \
            or arr.dtype == np.bool_:
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.shape != (w, n):
        raise ValueError(f"{name} must have shape (W, N) = {(w, n)}, got {arr.shape}")
    out = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(out).all():
        bad = np.argwhere(~np.isfinite(out))[0]
        raise ValueError(f"{name} contains NaN or inf (first at robot {tuple(int(b) for b in bad)})")
    return out


def drive(robots, rods, speed_um_s, turn_rate_rad_s, params: PhysicsParams, *, n_substeps: int,
          rng: np.random.Generator | None = None, present=None, obstacles=None, noise_class=None,
          noise_keys=None, return_info: bool = False):
    """Advance W independent worlds by ``n_substeps`` substeps of a continuous drive: each robot
    propels along its heading at ``speed_um_s`` and turns at ``turn_rate_rad_s`` (for
    ``n_substeps * params.dt_s`` seconds), through the same kernel as :func:`step`.

    This is the rig emulator's input (a spot-response model turns laser spots into drives).
    :func:`step` with an action id equals ``drive`` with that action's values, bit for bit: action
    0 = speed 0, turn 0, class STATIONARY; 1 = ``v_forward_um_s``, 0, FORWARD; 2 / 3 =
    ``v_turn_um_s``, +/- ``omega_turn_rad_s``, TURNING; with ``n_substeps = params.n_substeps``
    and the same noise keys, where ``step`` runs without the stop rule (``drive`` never applies
    the stop rule: the caller's control loop stops a robot by changing its drive between calls).

    Args:
        robots: (W, N, 3) x_um, y_um, theta_rad.
        rods: (W, R, 3) centre X_um, Y_um and axis angle phi_rad (R may be 0).
        speed_um_s: (W, N) propulsion speed along the heading (cos theta, sin theta), um/s
            (negative: backwards).
        turn_rate_rad_s: (W, N) turning rate, rad/s (positive: CCW, +theta).
        params: the model (``dt_s``, drags, contacts, noise); its ``n_substeps`` and stop-rule
            fields are not used.
        n_substeps: substeps to integrate (>= 1).
        rng: ``numpy.random.Generator`` for noise (one 64-bit key per world); None: noiseless.
        present: (W, N) bool, as in :func:`step` (absent robots exert and feel nothing and keep
            their state; their drive is ignored). Default all present.
        obstacles: (K, 2) shared or (W, K, 2) per world, fixed points in um.
        noise_class: (W, N) integers choosing each robot's noise (``swarm_rl.envs.forces``):
            0 STATIONARY: translational diffusion ``d_t_um2_s``, rotational
            ``d_r_stationary_rad2_s``, no speed noise; the drive must be zero. 1 FORWARD:
            ``d_t_um2_s``, ``d_r_rad2_s``, white speed noise ``speed_noise_um_s`` along the
            heading. 2 TURNING: as FORWARD plus the extra translational diffusion
            ``d_t_turn_um2_s``. Default: 0 where speed and turn are both 0, 2 where the turn is
            nonzero, 1 otherwise (a pure translation).
        noise_keys: (W,) uint64 keys of an earlier call (``StepInfo.noise_keys``) to replay its
            noise; overrides ``rng``.
        return_info: also return a :class:`StepInfo`.

    Returns:
        New arrays ``(robots, rods)`` (float64), or ``(robots, rods, info)``. Inputs are never
        modified. Worlds run one at a time (no lock-step grouping).
    """
    if not isinstance(params, PhysicsParams):
        raise TypeError(f"params must be a PhysicsParams, got {type(params).__name__}")
    if not isinstance(n_substeps, (int, np.integer)) or isinstance(n_substeps, bool) or n_substeps < 1:
        raise ValueError(f"n_substeps must be an integer >= 1, got {n_substeps!r}")
    robots, rods = _check_states(robots, rods)
    w, n = robots.shape[:2]
    speed = _check_drive("speed_um_s", speed_um_s, w, n)
    turn = _check_drive("turn_rate_rad_s", turn_rate_rad_s, w, n)
    if noise_class is None:
        cls = np.where(turn != 0.0, forces.TURNING,
                       np.where(speed != 0.0, forces.FORWARD, forces.STATIONARY))
    else:
        cls = np.asarray(noise_class)
        if not np.issubdtype(cls.dtype, np.integer):
            raise TypeError(f"noise_class must be integers in 0..2, got dtype {cls.dtype}")
        if cls.shape != (w, n):
            raise ValueError(f"noise_class must have shape (W, N) = {(w, n)}, got {cls.shape}")
        bad = (cls < forces.STATIONARY) | (cls > forces.TURNING)
        if bad.any():
            at = tuple(int(b) for b in np.argwhere(bad)[0])
            raise ValueError(f"noise_class must be in 0..2, got {int(cls[at])} at {at}")
        moving = (cls == forces.STATIONARY) & ((speed != 0.0) | (turn != 0.0))
        if moving.any():
            at = tuple(int(b) for b in np.argwhere(moving)[0])
            raise ValueError(f"noise_class 0 (stationary) needs zero speed and turn, got speed "
                             f"{speed[at]} um/s, turn {turn[at]} rad/s at {at}")
    cls = np.ascontiguousarray(cls, dtype=np.int64)
    pres = _check_present(present, w, n)
    obst = _check_obstacles(obstacles, w)
    keys, noisy = _noise_keys(rng, noise_keys, w)
    capped = np.zeros(w, dtype=np.int64)
    _simulate(robots, rods, speed, turn, cls, pres, obst, keys, noisy,
              _packed_params(params).record_free, int(n_substeps), capped, None)
    if return_info:
        return robots, rods, StepInfo(noise_keys=keys if noisy else None, capped_contacts=capped)
    return robots, rods
