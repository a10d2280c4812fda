"""The shared angle convention: numpy and torch wrap alike; axis angles wrap modulo pi."""

from __future__ import annotations

import numpy as np
import torch

from swarm_rl.angles import wrap_angle, wrap_axis_angle


def test_numpy_and_torch_wrap_into_minus_pi_pi_alike():
    t = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -7.0, 6.2, 100.0])
    w = wrap_angle(t)
    assert ((w >= -np.pi) & (w < np.pi)).all() and w[1] == -np.pi  # +pi maps to -pi
    np.testing.assert_array_equal(wrap_angle(torch.as_tensor(t)).numpy(), w)  # same formula, same bits
    assert wrap_angle(torch.zeros(2, dtype=torch.float32)).dtype == torch.float32


def test_axis_angles_wrap_modulo_pi():
    turn = np.array([0.05, -0.05])
    # a tracker reporting rod axes modulo pi: a jump of pi is no turn
    np.testing.assert_allclose(wrap_axis_angle(turn + np.pi), turn, atol=1e-12)  # float rounding
    np.testing.assert_allclose(wrap_axis_angle(turn - 2 * np.pi), turn, atol=1e-12)
    assert wrap_axis_angle(np.pi / 2) == -np.pi / 2
