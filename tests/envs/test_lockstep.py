"""The lock-step kernel (worlds sharing a start state, vectorised across worlds) gives bit-for-bit
the results of the one-world-at-a-time kernel, in every physics path it covers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs import lockstep
from swarm_rl.envs.physics import PhysicsParams, _lockstep_groups, step

VERTICAL = np.array([[[0.0, 0.0, math.pi / 2]]])


def packed(n: int, seed: int, jitter: float = 0.3) -> np.ndarray:
    """n robots in contact with each other and with a vertical rod at the origin."""
    rng = np.random.default_rng(seed)
    side = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)
    ys = np.repeat(np.arange((n + 1) // 2) * 6.0 - 3.0 * (n // 2), 2)[:n]
    theta = np.where(side < 0, 0.0, math.pi) + rng.normal(0, jitter, n)
    return np.stack([side * 5.9 + rng.normal(0, 0.1, n), ys, theta], -1)


def counterfactual(robots, rods, actions, obstacles=None):
    """The credit layout: world 0 has every robot, world 1 + i has robot i removed."""
    n = robots.shape[0]
    w = n + 1
    present = np.ones((w, n), bool)
    present[np.arange(1, w), np.arange(n)] = False
    rep = lambda a: np.repeat(a[None], w, 0)  # noqa: E731
    obst = None if obstacles is None else rep(obstacles)
    return rep(robots), rep(rods), rep(actions), present, obst


def assert_same(params, robots, rods, actions, present, obstacles=None, **kw):
    args = (robots, rods, actions, params)
    a = step(*args, present=present, obstacles=obstacles, return_info=True, lockstep=True, **kw)
    b = step(*args, present=present, obstacles=obstacles, return_info=True, lockstep=False, **kw)
    assert _lockstep_groups(np.asarray(robots, float), np.asarray(rods, float),
                            np.zeros((len(robots), 0, 2)) if obstacles is None
                            else np.asarray(obstacles, float)) is not None  # lock-step did run
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2].capped_contacts, b[2].capped_contacts)
    return a


@pytest.mark.parametrize("n", [9, 16, 30])  # lanes 10, 17, 31: padded to 16 / 32
def test_counterfactual_worlds_match_the_scalar_kernel(n):
    rng = np.random.default_rng(n)
    robots = packed(n, seed=n)
    actions = rng.integers(0, 4, size=n)
    actions[:3] = 1
    args = counterfactual(robots, VERTICAL[0], actions)
    out = assert_same(PhysicsParams.reference(), *args)
    assert not np.array_equal(out[1][0], VERTICAL[0])  # the rod moved
    assert not np.array_equal(out[1][0], out[1][1])  # and removal changed it


@pytest.mark.parametrize("preset", ["reference", "experiment"])
def test_noisy_lanes_and_the_stop_rule_match(preset):
    """Replayed noise (a key per world) and the rig's stop rule (experiment preset)."""
    p = getattr(PhysicsParams, preset)()
    if preset == "experiment":
        p = p.replace(n_substeps=100, stop_distance_um=0.3, stop_angle_rad=0.05)
    n = 12
    robots = packed(n, seed=1)
    actions = np.array([1, 2, 3, 0] * 3)
    args = counterfactual(robots, VERTICAL[0], actions)
    keys = np.arange(1, n + 2, dtype=np.uint64) * np.uint64(977)
    assert_same(p, *args, noise_keys=keys)


def test_friction_free_contact_and_axial_bead_forces_match():
    """mu_k <= 1: no friction, part of the axial bead force transmitted (corrugation)."""
    robots = packed(14, seed=2)
    actions = np.full(14, 1)
    assert_same(PhysicsParams.reference().replace(mu_k=0.4), *counterfactual(robots, VERTICAL[0], actions))


def test_obstacles_two_rods_and_deep_overlaps_match():
    rng = np.random.default_rng(3)
    robots = packed(10, seed=3)
    robots = np.concatenate([robots, [[0.5, 60.0, 0.0], [2.0, 60.0, 1.0], [2.0, 60.0, 2.0]]])  # capped
    rods = np.array([[0.0, 0.0, math.pi / 2], [5.0, 107.0, 0.1]])  # second rod touches the first
    obstacles = np.array([[-12.0, 20.0], [11.5, -25.0], [20.0, 107.0]])
    actions = rng.integers(0, 4, size=len(robots))
    out = assert_same(PhysicsParams.reference(), *counterfactual(robots, rods, actions, obstacles))
    assert out[2].capped_contacts.min() > 0  # the cap path was exercised


def test_many_robots_use_the_cell_grid_path():
    """N > 64: the union neighbour lists come from per-lane cell grids."""
    rng = np.random.default_rng(4)
    n = 80
    robots = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-55, 55, n), rng.uniform(0, 6.3, n)])
    actions = rng.integers(0, 4, size=n)
    robots_w, rods_w, actions_w, present, _ = counterfactual(robots, VERTICAL[0], actions)
    sel = np.r_[0:12]  # virtual + 11 removals, enough for one group
    assert_same(PhysicsParams.reference(), robots_w[sel], rods_w[sel], actions_w[sel], present[sel])


def test_groups_cover_runs_of_identical_starts_only():
    w, n = 40, 3
    robots = np.zeros((w, n, 3))
    robots[:20] += 1.0  # two runs of 20
    rods = np.zeros((w, 1, 3))
    starts = _lockstep_groups(robots, rods, np.zeros((w, 0, 2)))
    assert starts[0] == 0 and starts[-1] == w
    assert 20 in starts  # no group straddles the two start states
    assert np.diff(starts).max() <= lockstep.MAX_LANES
    # runs shorter than MIN_LANES go one world at a time; all different: no lock-step at all
    short = np.arange(w * n * 3, dtype=float).reshape(w, n, 3)
    assert _lockstep_groups(short, rods, np.zeros((w, 0, 2))) is None
    mixed = short.copy()
    mixed[10:30] = mixed[10]
    starts = _lockstep_groups(mixed, rods, np.zeros((w, 0, 2)))
    assert list(starts[:11]) == list(range(11)) and 30 in starts
