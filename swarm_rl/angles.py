"""Angle wrapping, the one convention shared by the simulator, the rig backend and the core.

Plain arithmetic on numpy arrays or torch tensors (no import of either here beyond numpy), so the
task scoring (``swarm_rl.envs.tasks``), the reward transforms and the metrics wrap alike.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wrap_angle", "wrap_axis_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(t):
    """Wrap angles into [-pi, pi), rad: t -> (t/2pi - floor(t/2pi + 1/2)) 2pi (MODEL.md §3.2).

    numpy input (any shape) -> float64 array; a torch tensor -> a tensor of its dtype."""
    if hasattr(t, "floor") and not isinstance(t, np.generic):  # a torch.Tensor
        turns = t / _TWO_PI
        return (turns - (turns + 0.5).floor()) * _TWO_PI
    t = np.asarray(t, dtype=np.float64)
    return (t / (2.0 * np.pi) - np.floor(t / (2.0 * np.pi) + 0.5)) * 2.0 * np.pi


def wrap_axis_angle(t):
    """Wrap the angle of an axis (a rod: phi and phi + pi are the same axis) into [-pi/2, pi/2),
    rad; same inputs as :func:`wrap_angle`. Turns of less than pi/2 per step survive a tracker
    that reports axis angles modulo pi."""
    return wrap_angle(2.0 * t) / 2.0
