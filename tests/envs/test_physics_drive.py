"""physics.drive, the continuous drive input (the rig emulator's): bit-for-bit the action-id step
for an action's drive values, continuous drives integrate as the Euler scheme says, no stop rule,
noise classes, input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs import forces
from swarm_rl.envs.physics import PhysicsParams, drive, step

VERTICAL = np.array([[0.0, 0.0, math.pi / 2]])


def touching(n: int, seed: int) -> np.ndarray:
    """n robots in contact with each other and with a vertical rod at the origin, facing it."""
    rng = np.random.default_rng(seed)
    side = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)
    ys = np.repeat(np.arange((n + 1) // 2) * 6.0 - 3.0 * (n // 2), 2)[:n]
    theta = np.where(side < 0, 0.0, math.pi) + rng.normal(0, 0.3, n)
    return np.stack([side * 5.9 + rng.normal(0, 0.1, n), ys, theta], -1)


def action_drive(p: PhysicsParams, actions: np.ndarray):
    """The (speed, turn) drive of each action id (MODEL.md §1.1)."""
    speed = np.choose(actions, [0.0, p.v_forward_um_s, p.v_turn_um_s, p.v_turn_um_s])
    turn = np.choose(actions, [0.0, 0.0, p.omega_turn_rad_s, -p.omega_turn_rad_s])
    return speed, turn


PRESETS = {
    "reference": PhysicsParams.reference(n_substeps=300),
    # drive has no stop rule: equal to step over a whole action with the rule off ...
    "experiment": PhysicsParams.experiment(stop_distance_um=math.inf, stop_angle_rad=math.inf),
    # ... and with it on over one tracking frame (15 substeps), before it can act
    "experiment-frame": PhysicsParams.experiment(n_substeps=15),
}


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("action", [0, 1, 2, 3, "mixed"])
def test_drive_equals_step_bit_for_bit(preset, noisy, action):
    p = PRESETS[preset]
    n = 10
    robots = np.stack([touching(n, seed=1), touching(n, seed=2)])  # two worlds (parallel path)
    rods = np.stack([VERTICAL, VERTICAL + [0.2, 0.0, 0.05]])
    if action == "mixed":
        actions = np.random.default_rng(3).integers(0, 4, size=(2, n))
    else:
        actions = np.full((2, n), action)
    present = np.ones((2, n), bool)
    present[1, 4] = False
    speed, turn = action_drive(p, actions)
    for w in (slice(0, 1), slice(0, 2)):  # one world (serial kernel) and two
        kw = dict(present=present[w], return_info=True)
        a = step(robots[w], rods[w], actions[w], p, rng=np.random.default_rng(7) if noisy else None,
                 **kw)
        b = drive(robots[w], rods[w], speed[w], turn[w], p, n_substeps=p.n_substeps,
                  rng=np.random.default_rng(7) if noisy else None, **kw)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2].capped_contacts, b[2].capped_contacts)
        if noisy:
            np.testing.assert_array_equal(a[2].noise_keys, b[2].noise_keys)
    if action in (1, 2, 3):
        assert not np.array_equal(b[1], rods[w])  # the robots pushed the rod


def test_explicit_noise_classes_equal_the_default_rule():
    p = PhysicsParams.experiment()
    robots = touching(6, seed=4)[None]
    speed = np.array([[0.0, 1.0, 0.6, 0.0, 0.3, -0.5]])
    turn = np.array([[0.0, 0.0, 0.16, -0.1, 0.0, 0.02]])
    cls = np.array([[forces.STATIONARY, forces.FORWARD, forces.TURNING, forces.TURNING,
                     forces.FORWARD, forces.TURNING]])
    keys = np.array([12345], dtype=np.uint64)
    a = drive(robots, VERTICAL[None], speed, turn, p, n_substeps=40, noise_keys=keys)
    b = drive(robots, VERTICAL[None], speed, turn, p, n_substeps=40, noise_keys=keys,
              noise_class=cls)
    np.testing.assert_array_equal(a[0], b[0])
    # another class changes the noise (forward instead of turning: no extra diffusion)
    c = drive(robots, VERTICAL[None], speed, turn, p, n_substeps=40, noise_keys=keys,
              noise_class=np.where(cls == forces.TURNING, forces.FORWARD, cls))
    assert not np.array_equal(a[0][0, 2], c[0][0, 2])


def test_continuous_drive_is_the_euler_integral():
    """A free robot (noiseless): heading theta_k = theta_0 + k w dt, position += v dt (cos, sin)
    of the heading at the start of each substep."""
    p = PhysicsParams.experiment()
    v, w, k = 0.8, 0.07, 37
    robots = np.array([[[3.0, -2.0, 0.4]]])
    out, _ = drive(robots, np.zeros((1, 0, 3)), [[v]], [[w]], p, n_substeps=k)
    th = 0.4 + w * p.dt_s * np.arange(k)
    x = 3.0 + (v * p.dt_s * np.cos(th)).sum()
    y = -2.0 + (v * p.dt_s * np.sin(th)).sum()
    # the kernel turns a cached heading vector (Taylor increments) and sums in another order
    np.testing.assert_allclose(out[0, 0], [x, y, 0.4 + k * w * p.dt_s], rtol=0, atol=1e-12)
    back, _ = drive(robots, np.zeros((1, 0, 3)), [[-v]], [[0.0]], p, n_substeps=k)
    assert back[0, 0, 0] < 3.0 and back[0, 0, 2] == 0.4  # negative speed: backwards


def test_drive_has_no_stop_rule():
    p = PhysicsParams.experiment()  # stop rule at 6 um / pi/5
    robots = np.array([[[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]]])
    far = np.array([[[1e5, 1e5, 0.0]]])
    stepped, _ = step(robots, far, [[1, 2]], p)
    driven, _ = drive(robots, far, [[p.v_forward_um_s, p.v_turn_um_s]],
                      [[0.0, p.omega_turn_rad_s]], p, n_substeps=p.n_substeps)
    assert 6.0 <= stepped[0, 0, 0] < 6.5  # the stop rule ended the forward drive
    assert driven[0, 0, 0] == pytest.approx(p.v_forward_um_s * p.action_duration_s)  # 10 um
    assert stepped[0, 1, 2] < math.pi / 5 + 0.1
    assert driven[0, 1, 2] == pytest.approx(p.omega_turn_rad_s * p.action_duration_s)


def test_absent_robots_ignore_their_drive_and_replay_from_keys():
    p = PhysicsParams.experiment()
    robots = touching(4, seed=5)[None]
    present = np.array([[True, False, True, True]])
    speed = np.full((1, 4), 1.0)
    out, _, info = drive(robots, VERTICAL[None], speed, np.zeros((1, 4)), p, n_substeps=30,
                         rng=np.random.default_rng(0), present=present, return_info=True)
    np.testing.assert_array_equal(out[0, 1], robots[0, 1])
    again, _ = drive(robots, VERTICAL[None], speed, np.zeros((1, 4)), p, n_substeps=30,
                     noise_keys=info.noise_keys, present=present)
    np.testing.assert_array_equal(out, again)


@pytest.mark.parametrize("kw,exc,match", [
    (dict(speed_um_s=np.zeros((1, 3))), ValueError, "speed_um_s must have shape"),
    (dict(turn_rate_rad_s=[[0.0, math.nan]]), ValueError, "turn_rate_rad_s contains NaN"),
    (dict(speed_um_s=np.ones((1, 2), bool)), TypeError, "speed_um_s must be a real numeric"),
    (dict(n_substeps=0), ValueError, "n_substeps must be an integer >= 1"),
    (dict(n_substeps=2.5), ValueError, "n_substeps must be an integer >= 1"),
    (dict(noise_class=[[0, 3]]), ValueError, "noise_class must be in 0..2"),
    (dict(noise_class=[[0.0, 1.0]]), TypeError, "noise_class must be integers"),
    (dict(noise_class=[[0, 1]], speed_um_s=[[0.5, 1.0]]), ValueError,
     "noise_class 0 .stationary. needs zero speed and turn"),
    (dict(params="experiment"), TypeError, "params must be a PhysicsParams"),
])
def test_bad_drive_input_raises_clear_error(kw, exc, match):
    args = dict(robots=np.zeros((1, 2, 3)) + [[[0, 0, 0], [20, 0, 0]]], rods=np.zeros((1, 0, 3)),
                speed_um_s=[[0.0, 1.0]], turn_rate_rad_s=[[0.0, 0.0]],
                params=PhysicsParams.experiment(), n_substeps=15)
    args.update(kw)
    with pytest.raises(exc, match=match):
        drive(args.pop("robots"), args.pop("rods"), args.pop("speed_um_s"),
              args.pop("turn_rate_rad_s"), args.pop("params"), **args)


def test_frames_with_the_stop_rule_outside_reproduce_the_action_step():
    """The emulator's loop: drive one tracking frame (check_every substeps) at a time and apply
    the stop rule between frames; noiseless, this is the experiment preset's action step."""
    p = PhysicsParams.experiment()
    robots = np.concatenate([touching(6, seed=6), [[40.0, 0.0, 0.3], [60.0, 10.0, 2.0],
                                                   [80.0, -5.0, -1.0], [100.0, 0.0, 0.0]]])[None]
    actions = np.array([[1, 1, 2, 3, 0, 1, 1, 2, 3, 0]])
    want, want_rod = step(robots, VERTICAL[None], actions, p)
    speed, turn = action_drive(p, actions)
    state, rod = robots, VERTICAL[None]
    start = robots[0]
    done = 0
    while done < p.n_substeps:
        k = min(p.stop_check_every, p.n_substeps - done)
        state, rod = drive(state, rod, speed, turn, p, n_substeps=k)
        done += k
        if k == p.stop_check_every:  # the kernel checks every check_every substeps
            moved = np.hypot(*(state[0, :, :2] - start[:, :2]).T) >= p.stop_distance_um
            turned = np.abs(state[0, :, 2] - start[:, 2]) >= p.stop_angle_rad
            stop = np.where(actions[0] == 1, moved, (actions[0] >= 2) & turned)
            speed[0, stop] = 0.0
            turn[0, stop] = 0.0
    assert (speed == 0).sum() > 2  # the rule stopped robots during the action
    # each call starts from cos/sin of the heading instead of the kernel's turned cached vector
    np.testing.assert_allclose(state, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rod, want_rod, rtol=0, atol=1e-9)
