"""The experiment preset reproduces the lab's single-robot statistics (paper Fig. 3, Methods)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs.physics import PhysicsParams, step

N = 4000


def fwhm(x: np.ndarray) -> float:
    """Full width at half maximum of a lightly smoothed histogram (distribution-free)."""
    lo, hi = np.percentile(x, [0.5, 99.5])
    h, edges = np.histogram(x, bins=60, range=(lo, hi))
    h = np.convolve(h, np.ones(3) / 3, mode="same")
    centres = 0.5 * (edges[1:] + edges[:-1])
    above = centres[h >= h.max() / 2]
    return float(above.max() - above.min())


@pytest.fixture(scope="module")
def samples():
    p = PhysicsParams.experiment()
    rng = np.random.default_rng(0)
    far = np.tile(np.array([[[1e5, 1e5, 0.0]]]), (N, 1, 1))
    out = {}
    for action in range(4):
        robots, _ = step(np.zeros((N, 1, 3)), far, np.full((N, 1), action), p, rng=rng)
        out[action] = robots[:, 0]
    return p, out


def test_action_lasts_ten_seconds(samples):
    p, _ = samples
    assert p.action_duration_s == pytest.approx(10.0)


def test_forward_moves_one_diameter_then_stops(samples):
    _, s = samples
    d = np.hypot(s[1][:, 0], s[1][:, 1])
    assert d.mean() == pytest.approx(6.0, abs=0.4)  # "about one diameter"; stop rule at 6 um
    assert np.degrees(fwhm(s[1][:, 2])) == pytest.approx(30.0, abs=4.0)  # FWHM ~30 deg; +-4: read off a figure


@pytest.mark.parametrize("action,sign", [(2, 1.0), (3, -1.0)])
def test_turns_of_36_degrees(samples, action, sign):
    _, s = samples
    dth = np.degrees(s[action][:, 2])
    assert sign * dth.mean() == pytest.approx(36.0, abs=3.0)  # the 3.3 Hz check overshoots ~1.5 deg
    assert fwhm(dth) == pytest.approx(17.0, abs=3.0)  # FWHM ~17 deg
    disp = np.hypot(s[action][:, 0], s[action][:, 1])
    assert disp.mean() == pytest.approx(3.0, abs=0.5)  # "~3 um", direction highly variable
    assert s[action][:, 0].mean() > 1.0  # "forward on average"
    assert s[action][:, 0].std() > 1.5 and s[action][:, 1].std() > 1.5


def test_diffusion_and_reduced_stationary_rotation(samples):
    p, s = samples
    msd = (s[0][:, :2] ** 2).sum(-1).mean()
    # D = 0.03 um^2/s over 10 s; |d|^2 exponential: 1.6% std error, 6% ~ 4 sigma
    assert msd / (4 * 10.0) == pytest.approx(0.03, rel=0.06)
    # stationary spreads less than forward (reduced rotational diffusion with the weak spot)
    assert s[0][:, 2].std() < 0.8 * s[1][:, 2].std()
    assert p.d_r_stationary_rad2_s < p.d_r_rad2_s


def test_stop_rule_can_be_switched_off():
    p = PhysicsParams.experiment(stop_distance_um=math.inf)
    robots, _ = step(np.zeros((1, 1, 3)), np.array([[[1e5, 1e5, 0.0]]]), [[1]], p)
    assert robots[0, 0, 0] == pytest.approx(10.0)  # 1 um/s for the whole 10 s
