"""Physics engine: golden values of the authors' engine (MODEL.md §13 items 1-5), physical laws,
exactness of the presence mask and batching, reproducible noise, input validation."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from swarm_rl.envs.noise import normals
from swarm_rl.envs.physics import PhysicsParams, step

VERTICAL_ROD = np.array([[[0.0, 0.0, math.pi / 2]]])
FAR_ROD = np.array([[[1e5, 1e5, 0.0]]])  # out of reach: a free robot
GOLDEN_RTOL = 1e-3  # the bound; the Fortran ran in float32, we run in float64


def one_robot(theta=0.3):
    return np.array([[[0.0, 0.0, theta]]])


def run(robots, rods, actions, params, steps=1, **kw):
    actions = np.asarray(actions)
    for _ in range(steps):
        robots, rods = step(robots, rods, actions, params, **kw)
    return robots, rods


# ---------------------------------------------------------------- golden values, noise off
def test_golden_single_robot_kinematics():
    p = PhysicsParams.reference()
    th0 = 0.3
    fwd, _ = step(one_robot(th0), FAR_ROD, [[1]], p)
    d = fwd[0, 0, :2]
    assert np.hypot(*d) == pytest.approx(6.5694, rel=GOLDEN_RTOL)
    assert math.atan2(d[1], d[0]) == pytest.approx(th0, abs=1e-9)
    assert fwd[0, 0, 2] == th0
    for action, sign in ((2, 1.0), (3, -1.0)):
        out, _ = step(one_robot(th0), FAR_ROD, [[action]], p)
        d = out[0, 0, :2]
        assert out[0, 0, 2] - th0 == pytest.approx(sign * 0.31371, rel=GOLDEN_RTOL)
        assert np.hypot(*d) == pytest.approx(2.0616, rel=GOLDEN_RTOL)
        assert math.atan2(d[1], d[0]) - th0 == pytest.approx(sign * 0.1567, rel=GOLDEN_RTOL)
    still, _ = step(one_robot(th0), FAR_ROD, [[0]], p)
    np.testing.assert_array_equal(still, one_robot(th0))


@pytest.mark.parametrize("k,expected", [(1, 0.3987), (6, 1.835), (11, 2.729), (16, 3.339)])
def test_golden_line_of_pushers(k, expected):
    p = PhysicsParams.reference(fr_rod=3.0)
    ys = (np.arange(k) - (k - 1) / 2) * 6.0
    robots = np.stack([np.full(k, -6.0), ys, np.zeros(k)], -1)[None]
    rods = VERTICAL_ROD
    for _ in range(6):  # reach the steady pushing state
        before = rods[0, 0, 0]
        robots, rods = step(robots, rods, np.ones((1, k), int), p)
    assert rods[0, 0, 0] - before == pytest.approx(expected, rel=GOLDEN_RTOL)


def test_golden_two_end_pushers_rotate_rod():
    p = PhysicsParams.reference(fr_rod=4.0)
    robots = np.array([[[-6.0, 45.0, 0.0], [6.0, -45.0, math.pi]]])
    _, rods = step(robots, VERTICAL_ROD, [[1, 1]], p)
    assert rods[0, 0, 2] - math.pi / 2 == pytest.approx(-0.0232, rel=GOLDEN_RTOL)


@pytest.mark.parametrize("mu_k,dx,dy", [(0.0, 1.925, 0.010), (1.0, 1.925, 0.010),
                                        (1.8, 1.898, 2.124), (3.0, 1.896, 2.245)])
def test_golden_sliding_friction(mu_k, dx, dy):
    p = PhysicsParams.reference(fr_rod=3.0, mu_k=mu_k)
    i = np.arange(10)
    robots = np.stack([np.full(10, -6.0), -40 + 7.0 * i, np.full(10, math.pi / 4)], -1)[None]
    _, rods = step(robots, VERTICAL_ROD, np.ones((1, 10), int), p)
    assert rods[0, 0, 0] == pytest.approx(dx, rel=GOLDEN_RTOL)
    # 0.010 is quoted to two digits only: compare at that precision
    assert rods[0, 0, 1] == pytest.approx(dy, rel=GOLDEN_RTOL, abs=1e-3 if dy < 0.1 else 0)


# ---------------------------------------------------------------- golden values, noise on
def free_samples(action, params, n=4000, seed=0, theta=0.0):
    robots = np.tile(np.array([[[0.0, 0.0, theta]]]), (n, 1, 1))
    rods = np.tile(FAR_ROD, (n, 1, 1))
    out, _ = step(robots, rods, np.full((n, 1), action), params, rng=np.random.default_rng(seed))
    return out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] - theta


# Standard errors with 4000 samples: ~1.1% on a std, ~0.3% on the forward mean. 6% is > 5 sigma.
STAT_RTOL = 0.06


def test_golden_noise_statistics():
    p = PhysicsParams.reference()
    dx, dy, dth = free_samples(0, p)
    assert dx.std() == pytest.approx(0.158, rel=STAT_RTOL)
    assert dy.std() == pytest.approx(0.161, rel=STAT_RTOL)
    assert dth.std() == pytest.approx(0.0707, rel=STAT_RTOL)
    dx, dy, dth = free_samples(1, p, seed=1)
    assert dx.mean() == pytest.approx(6.562, rel=0.005)  # std of the mean is 0.003 um
    assert dx.std() == pytest.approx(0.192, rel=STAT_RTOL)
    assert dy.std() == pytest.approx(0.314, rel=STAT_RTOL)
    assert dth.std() == pytest.approx(0.072, rel=STAT_RTOL)
    for action, sign in ((2, 1), (3, -1)):
        _, _, dth = free_samples(action, p, seed=2 + action)
        assert dth.mean() == pytest.approx(sign * 0.314, rel=0.02)  # std of the mean is 0.001
        assert dth.std() == pytest.approx(0.072, rel=STAT_RTOL)


# ---------------------------------------------------------------- physical laws
@pytest.mark.parametrize("actions_per_sample", [1, 3])
def test_free_diffusion_msd_and_angular_variance(actions_per_sample):
    p = PhysicsParams.reference(speed_noise_um_s=0.0)
    n = 4000
    robots = np.zeros((n, 1, 3))
    rods = np.tile(FAR_ROD, (n, 1, 1))
    rng = np.random.default_rng(7)
    for _ in range(actions_per_sample):
        robots, rods = step(robots, rods, np.zeros((n, 1), int), p, rng=rng)
    t = actions_per_sample * p.action_duration_s
    msd = (robots[:, 0, :2] ** 2).sum(-1).mean()
    # |d|^2 is exponential for a 2D Gaussian: relative std error 1/sqrt(n) = 1.6%; 6% ~ 4 sigma
    assert msd == pytest.approx(4 * p.d_t_um2_s * t, rel=STAT_RTOL)
    # the variance estimate has relative std error sqrt(2/n) = 2.2%; 9% ~ 4 sigma
    assert robots[:, 0, 2].var() == pytest.approx(2 * p.d_r_rad2_s * t, rel=0.09)


def test_noise_generator_is_standard_normal():
    x = normals(np.uint64(2024), 200_000)
    xs = np.sort(x)
    cdf = 0.5 * (1.0 + np.vectorize(math.erf)(xs / math.sqrt(2.0)))
    ks = np.max(np.abs(cdf - np.arange(1, len(xs) + 1) / len(xs)))
    assert ks < 1.63 / math.sqrt(len(xs))  # Kolmogorov-Smirnov at the 1% level
    assert abs(x.mean()) < 5 / math.sqrt(len(x))  # 5 sigma
    assert abs(x.var() - 1) < 5 * math.sqrt(2 / len(x))


# ---------------------------------------------------------------- exactness and reproducibility
def packed_world(n=20, seed=3):
    """Robots on both sides of the rod and touching each other (contacts and friction active)."""
    rng = np.random.default_rng(seed)
    side = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)
    ys = np.repeat(np.arange(n // 2) * 5.9 - 25.0, 2)[:n]
    theta = np.where(side < 0, 0.0, math.pi) + rng.normal(0, 0.4, n)
    robots = np.stack([side * 5.9, ys, theta], -1)[None]
    actions = rng.integers(0, 4, size=(1, n))
    actions[0, :4] = 1
    return robots, VERTICAL_ROD.copy(), actions


def test_noiseless_step_is_deterministic_and_inputs_untouched():
    robots, rods, actions = packed_world()
    copies = robots.copy(), rods.copy(), actions.copy()
    a = step(robots, rods, actions, PhysicsParams.reference())
    b = step(robots, rods, actions, PhysicsParams.reference())
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    for orig, now in zip(copies, (robots, rods, actions)):
        np.testing.assert_array_equal(orig, now)
    assert not np.array_equal(a[1], rods)  # the rod did move


@pytest.mark.parametrize("removed", [0, 1, 7, 19])
def test_absent_robot_equals_its_removal(removed):
    robots, rods, actions = packed_world()
    p = PhysicsParams.reference()
    obst = np.array([[-12.0, 20.0], [15.0, -30.0]])
    present = np.ones((1, robots.shape[1]), bool)
    present[0, removed] = False
    masked_r, masked_rod = run(robots, rods, actions, p, steps=2, present=present, obstacles=obst)
    keep = np.arange(robots.shape[1]) != removed
    ref_r, ref_rod = run(robots[:, keep], rods, actions[:, keep], p, steps=2, obstacles=obst)
    np.testing.assert_array_equal(masked_rod, ref_rod)
    np.testing.assert_array_equal(masked_r[:, keep], ref_r)
    np.testing.assert_array_equal(masked_r[:, removed], robots[:, removed])  # did not move


def test_worlds_are_independent_and_batched_equals_single():
    p = PhysicsParams.reference()
    r0, rod0, a0 = packed_world(seed=1)
    r1, rod1, a1 = packed_world(seed=2)
    single, single_rod = step(r0, rod0, a0, p)
    batch, batch_rod = step(np.concatenate([r0, r1]), np.concatenate([rod0, rod1 + 3.0]),
                            np.concatenate([a0, a1]), p)
    np.testing.assert_array_equal(batch[:1], single)
    np.testing.assert_array_equal(batch_rod[:1], single_rod)
    # noisy: world 0's noise depends only on its own key
    rng_keys = np.array([11, 12], dtype=np.uint64)
    s, _ = step(r0, rod0, a0, p, noise_keys=rng_keys[:1])
    b, _ = step(np.concatenate([r0, r1]), np.concatenate([rod0, rod1]), np.concatenate([a0, a1]),
                p, noise_keys=rng_keys)
    np.testing.assert_array_equal(b[:1], s)


def test_noisy_step_reproduces_from_seed_and_replays_from_keys():
    robots, rods, actions = packed_world()
    p = PhysicsParams.reference()
    a = step(robots, rods, actions, p, rng=np.random.default_rng(5), return_info=True)
    b = step(robots, rods, actions, p, rng=np.random.default_rng(5))
    c = step(robots, rods, actions, p, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])
    replay = step(robots, rods, actions, p, noise_keys=a[2].noise_keys)
    np.testing.assert_array_equal(replay[0], a[0])
    np.testing.assert_array_equal(replay[1], a[1])
    assert step(robots, rods, actions, p, return_info=True)[2].noise_keys is None


def test_verlet_and_cell_lists_never_change_results():
    """N > 64 uses the hashed cell grid; a huge skin makes every pair a listed neighbour."""
    rng = np.random.default_rng(0)
    n = 120
    robots = np.column_stack([rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(0, 6.3, n)])[None]
    rods = np.array([[[0.0, 0.0, 0.4]]])
    acts = rng.integers(0, 4, size=(1, n))
    p = PhysicsParams.reference()
    a = step(robots, rods, acts, p)
    b = step(robots, rods, acts, p.replace(skin_um=500.0))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_force_cap_is_counted_not_printed(capfd):
    robots = np.array([[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]])  # deep overlap
    _, _, info = step(robots, FAR_ROD, [[0, 0]], PhysicsParams.reference(), return_info=True)
    assert info.capped_contacts[0] > 0
    _, _, info = step(one_robot(), FAR_ROD, [[1]], PhysicsParams.reference(), return_info=True)
    assert info.capped_contacts[0] == 0
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_friction_solution_is_the_fixed_point():
    from swarm_rl.envs.kernels import _solve_friction

    rng = np.random.default_rng(0)
    zeta, zpar = 322.17, 3436.0
    for _ in range(200):
        n = int(rng.integers(1, 30))
        u_rob = rng.normal(0, 5, n)
        cap = rng.uniform(0, 3000, n)
        a = rng.normal(0, 3000)
        u = _solve_friction(n, u_rob, cap, a, zeta, zpar, rng.normal(), np.empty(n))
        residual = zpar * u - a - np.clip(zeta * (u_rob - u), -cap, cap).sum()
        assert abs(residual) < 1e-9 * (abs(a) + cap.sum())


# ---------------------------------------------------------------- obstacles and several rods
def test_obstacle_stops_robot_and_feels_nothing():
    p = PhysicsParams.reference()
    wall = np.column_stack([np.full(21, 10.0), np.linspace(-16, 16, 21)])
    robots = one_robot(0.0)
    for _ in range(4):
        robots, _ = step(robots, FAR_ROD, [[1]], p, obstacles=wall)
    assert 3.5 < robots[0, 0, 0] < 10.0 - 5.0  # stalls ~5.8 um before the wall (MODEL.md §2.2)


def test_two_far_rods_equal_two_single_rod_worlds():
    p = PhysicsParams.reference()
    robots, rod_a, actions = packed_world()
    shifted = robots.copy()
    shifted[..., 0] += 500.0
    both_r, both_rods = step(np.concatenate([robots, shifted], 1),
                             np.array([[[0.0, 0.0, math.pi / 2], [500.0, 0.0, math.pi / 2]]]),
                             np.concatenate([actions, actions], 1), p)
    one_r, one_rod = step(robots, rod_a, actions, p)
    np.testing.assert_allclose(both_rods[0, 0], one_rod[0, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(both_r[0, : robots.shape[1]], one_r[0], rtol=0, atol=1e-12)


def test_overlapping_rods_repel_each_other():
    p = PhysicsParams.reference()
    rods = np.array([[[-2.5, 0.0, math.pi / 2], [2.5, 0.0, math.pi / 2]]])
    _, out = step(np.zeros((1, 0, 3)), rods, np.zeros((1, 0), int), p)
    assert out[0, 0, 0] < -2.5 and out[0, 1, 0] > 2.5
    assert out[0, 0, 0] + out[0, 1, 0] == pytest.approx(0.0, abs=1e-9)  # action = reaction


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize("robots,rods,actions,match", [
    (np.zeros((1, 2)), VERTICAL_ROD, [[0, 0]], "robots must have shape"),
    (np.zeros((1, 2, 3)), np.zeros((2, 1, 3)), [[0, 0]], "rods has 2 worlds"),
    (np.zeros((1, 2, 3)), VERTICAL_ROD, [[0, 4]], "action ids must be in 0..3"),
    (np.zeros((1, 2, 3)), VERTICAL_ROD, [[0, -1]], "action ids must be in 0..3"),
    (np.zeros((1, 2, 3)), VERTICAL_ROD, [[0]], r"actions must have shape \(W, N\)"),
    (np.full((1, 2, 3), np.nan), VERTICAL_ROD, [[0, 0]], "robots contains NaN"),
    (np.zeros((1, 2, 3)), np.array([[[0, np.inf, 0]]]), [[0, 0]], "rods contains NaN or inf"),
])
def test_bad_input_raises_clear_error(robots, rods, actions, match):
    with pytest.raises(ValueError, match=match):
        step(robots, rods, actions, PhysicsParams.reference())


def test_bad_types_and_options_raise():
    p = PhysicsParams.reference()
    r = np.zeros((1, 2, 3))
    with pytest.raises(TypeError, match="actions must be integers"):
        step(r, VERTICAL_ROD, np.zeros((1, 2)), p)
    with pytest.raises(TypeError, match="present must be a bool"):
        step(r, VERTICAL_ROD, [[0, 0]], p, present=np.ones((1, 2)))
    with pytest.raises(ValueError, match="obstacles must have shape"):
        step(r, VERTICAL_ROD, [[0, 0]], p, obstacles=np.zeros((3, 3)))
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        step(r, VERTICAL_ROD, [[0, 0]], p, rng=42)
    with pytest.raises(TypeError, match="params must be a PhysicsParams"):
        step(r, VERTICAL_ROD, [[0, 0]], {"dt_s": 1})
    with pytest.raises(ValueError, match="unknown PhysicsParams field"):
        PhysicsParams.reference(fr_rood=3.0)
    with pytest.raises(ValueError, match="dt_s must be a positive number"):
        PhysicsParams.reference(dt_s=-1.0)
    with pytest.raises(ValueError, match="n_substeps must be an integer"):
        PhysicsParams.reference(n_substeps=2.5)


def test_reference_preset_constants():
    """MODEL.md §2.1 table."""
    p = PhysicsParams.reference(fr_rod=3.0)
    assert p.zeta_c == pytest.approx(322.17, rel=1e-4)
    assert p.zeta_par == pytest.approx(3436.0, rel=1e-4)
    assert p.zeta_perp == pytest.approx(4988.0, rel=1e-4)
    assert p.zeta_rot == pytest.approx(5.278e6, rel=1e-3)
    assert p.bead_spacing_um == pytest.approx(1.6271, rel=1e-4)
    assert p.force_cap == pytest.approx(16108.6, rel=1e-4)


def test_physics_import_does_not_load_torch():
    code = "import sys, swarm_rl.envs.physics, swarm_rl.envs.noise; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
