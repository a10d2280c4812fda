"""How a Janus robot answers laser spots, for the emulator: each robot's propulsion speed along
its heading and its turn rate from the spots that fall on its cap, by position (a spot heats
whatever cap it lands on), calibrated so that ``SpotConfig``'s nominal patterns give the
experiment physics preset's per-action motion. Between the laser driver (the pattern in force)
and the physics engine's drive input in the emulator. Plain numpy.

Model, per robot i and spot k (cap frame of ``rigs.spots``: ``along`` towards the cap's centre,
``left`` to the robot's left; robot radius R): the share of the spot that lands on the cap is
``w = s(along / width) * s((R - r) / width)`` (r the spot's distance from the sphere's centre,
s the logistic function: the cap's flat edge and its rim, blurred by the beam width); the spot
drives with ``d = clip(w P - P_th, 0, P_sat - P_th)`` above a demixing threshold ``P_th``. Then
``speed = g_v sum_k d`` and ``turn = -sign g_w sum_k d left / R`` (``sign`` = +1 when a brighter
spot turns the robot away from its side). ``P_th``, ``g_v`` and ``g_w`` come from the calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarm_rl.rigs.spots import SpotConfig, SpotPattern, cap_frame

__all__ = ["SpotResponseConfig", "SpotResponse", "Drive"]


@dataclass(frozen=True)
class SpotResponseConfig:
    """Free parameters of the spot model (the rest is calibrated). Frozen; validated."""

    spot_width_um: float = 0.3
    """Width of the logistic edges of the cap as the beam sees them, um (focused 532 nm spot)."""
    saturation_uw: float = 4.0
    """Absorbed power per spot above which propulsion grows no further, uW (must exceed every
    nominal spot's absorbed power)."""

    def __post_init__(self) -> None:
        for key in ("spot_width_um", "saturation_uw"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ValueError(f"SpotResponseConfig.{key} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class Drive:
    """Per-robot response, arrays (N,): ``speed_um_s`` along the heading, ``turn_rate_rad_s``
    (CCW positive), ``absorbed_uw`` (summed power landing on the cap from spots within reach,
    uW; 0 for absent robots)."""

    speed_um_s: np.ndarray
    turn_rate_rad_s: np.ndarray
    absorbed_uw: np.ndarray


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # the logistic function, overflow-free


class SpotResponse:
    """Calibrated spot model. ``physics`` supplies the targets (``v_forward_um_s``,
    ``v_turn_um_s``, ``omega_turn_rad_s``; default ``PhysicsParams.experiment()``): the nominal
    forward pattern gives ``v_forward_um_s`` and no turn, stationary gives nothing, and each turn
    pattern gives ``v_turn_um_s`` and +-``omega_turn_rad_s``. ValueError if the spot powers
    cannot be calibrated that way (e.g. the stationary spot would propel)."""

    def __init__(self, spots: SpotConfig | None = None, physics=None,
                 config: SpotResponseConfig | None = None) -> None:
        self.spots = spots if spots is not None else SpotConfig()
        self.config = config if config is not None else SpotResponseConfig()
        if not isinstance(self.spots, SpotConfig):
            raise TypeError(f"spots must be a SpotConfig, got {type(self.spots).__name__}")
        if not isinstance(self.config, SpotResponseConfig):
            raise TypeError(f"config must be a SpotResponseConfig, got {type(self.config).__name__}")
        if physics is None:
            from swarm_rl.envs.physics import PhysicsParams
            physics = PhysicsParams.experiment()
        self.v_forward_um_s = float(physics.v_forward_um_s)
        self.v_turn_um_s = float(physics.v_turn_um_s)
        self.omega_turn_rad_s = float(physics.omega_turn_rad_s)
        self._calibrate()

    def cap_share(self, along_um: np.ndarray, left_um: np.ndarray) -> np.ndarray:
        """(...,) share of a spot at cap-frame offset (along, left) that lands on the cap."""
        s, radius = self.config.spot_width_um, self.spots.robot_radius_um
        return _sigmoid(along_um / s) * _sigmoid((radius - np.hypot(along_um, left_um)) / s)

    def _calibrate(self) -> None:
        cfg, sp = self.config, self.spots
        v_f, v_t, w_t = self.v_forward_um_s, self.v_turn_um_s, self.omega_turn_rad_s
        if not (v_f > 0 and v_t >= 0 and w_t > 0):
            raise ValueError(f"SpotResponse needs v_forward_um_s > 0, v_turn_um_s >= 0 and "
                             f"omega_turn_rad_s > 0, got {v_f}, {v_t}, {w_t}")
        share_f = float(self.cap_share(*np.array(sp.forward_offset_um)))
        share_s = float(self.cap_share(*np.array(sp.stationary_offset_um)))
        share_t = float(self.cap_share(*np.array(sp.turn_offset_um)))
        rho = v_t / v_f
        if rho >= 2.0:
            raise ValueError(f"v_turn_um_s / v_forward_um_s = {rho:.3f}: two turn spots cannot give "
                             f"twice the forward speed or more in this model")
        p_f, p_b, p_d = sp.forward_power_uw, sp.turn_bright_uw, sp.turn_dim_uw
        threshold = (share_t * (p_b + p_d) - rho * share_f * p_f) / (2.0 - rho)
        absorbed = {"stationary": share_s * sp.stationary_power_uw, "forward": share_f * p_f,
                    "turn dim": share_t * p_d, "turn bright": share_t * p_b}
        if not absorbed["stationary"] <= threshold < absorbed["turn dim"]:
            raise ValueError(f"calibrated demixing threshold {threshold:.3f} uW must lie between the "
                             f"stationary spot's {absorbed['stationary']:.3f} uW and the dim turn "
                             f"spot's {absorbed['turn dim']:.3f} uW absorbed power; change the spot "
                             f"powers or the physics targets")
        if max(absorbed.values()) > cfg.saturation_uw:
            raise ValueError(f"saturation_uw = {cfg.saturation_uw} is below a nominal spot's absorbed "
                             f"power ({max(absorbed.values()):.3f} uW)")
        self.threshold_uw = threshold
        self.gain_speed = v_f / (absorbed["forward"] - threshold)  # um/s per uW above threshold
        lateral = sp.turn_offset_um[1] / sp.robot_radius_um
        self.gain_turn = w_t / (share_t * (p_b - p_d) * lateral)  # rad/s per uW of lateral drive
        self._sign = 1.0 if sp.bright_side_turns == "away" else -1.0

    def respond(self, poses_um, present, pattern: SpotPattern) -> Drive:
        """The drive of N robots, ``poses_um`` (N, 3) x_um, y_um, theta_rad, ``present`` (N,)
        bool, under every spot of ``pattern`` (by position, not by owner)."""
        poses_um = np.asarray(poses_um, dtype=np.float64)
        present = np.asarray(present)
        if poses_um.ndim != 2 or poses_um.shape[1] != 3:
            raise ValueError(f"poses_um must have shape (N, 3), got {poses_um.shape}")
        if present.shape != (len(poses_um),) or present.dtype != np.bool_:
            raise ValueError(f"present must be a ({len(poses_um)},) bool mask, got {present.dtype} "
                             f"{present.shape}")
        if not isinstance(pattern, SpotPattern):
            raise TypeError(f"pattern must be a SpotPattern, got {type(pattern).__name__}")
        if not np.isfinite(poses_um[present]).all():
            raise ValueError("present robots need finite poses")
        safe = np.where(present[:, None], poses_um, 0.0)
        rel = pattern.pos_um[None, :, :] - safe[:, None, :2]  # (N, S, 2)
        # only pairs within R + 8 widths: farther out the cap share is < 4e-4, far below the
        # demixing threshold at any clamped power, so the drive is exactly zero there
        reach = self.spots.robot_radius_um + 8.0 * self.config.spot_width_um
        i, k = np.nonzero((np.einsum("nsk,nsk->ns", rel, rel) < reach * reach) & present[:, None])
        to_cap, left = cap_frame(safe[i, 2], self.spots.cap_trails)  # (P, 2) each, P pairs
        along = np.einsum("pk,pk->p", rel[i, k], to_cap)
        lateral = np.einsum("pk,pk->p", rel[i, k], left)
        absorbed = self.cap_share(along, lateral) * pattern.power_uw[k]
        drive = np.clip(absorbed - self.threshold_uw, 0.0, self.config.saturation_uw - self.threshold_uw)
        n = len(poses_um)
        speed = self.gain_speed * np.bincount(i, drive, minlength=n)
        turn = (-self._sign * self.gain_turn / self.spots.robot_radius_um) * np.bincount(
            i, drive * lateral, minlength=n)
        return Drive(speed, turn, np.bincount(i, absorbed, minlength=n))
