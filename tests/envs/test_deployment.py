"""The simulator as a demo backend, and the team-restricted perception fed to the policy."""

import math

import numpy as np
import pytest

from swarm_rl.envs.deployment import ConeObserver, SimBackend
from swarm_rl.envs.physics import PhysicsParams
from swarm_rl.envs.sensing import observe
from swarm_rl.envs.tasks import team_slices


def test_sim_backend_starts_on_the_multi_rod_layout_and_is_seeded():
    backend = SimBackend(PhysicsParams.experiment(), (4, 6), seed=3)
    state = backend.reset()
    assert state.robots.shape == (10, 3) and state.rods.shape == (2, 3) and state.present.all()
    assert state.time_s == 0.0
    np.testing.assert_allclose(state.rods[:, 2], math.pi / 2)  # vertical rods on the x axis
    assert state.rods[1, 0] - state.rods[0, 0] >= 200.0
    for r, sl in enumerate(team_slices((4, 6))):  # robots placed team by team around their rod
        assert (np.abs(state.robots[sl, 0] - state.rods[r, 0]) < 60.0).all()
    actions = np.ones(10, dtype=np.int64)
    a = [backend.step(actions) for _ in range(2)][-1]
    assert a.time_s == 20.0  # 10 s lab actions
    backend.reset()
    b = [backend.step(actions) for _ in range(2)][-1]
    np.testing.assert_array_equal(a.robots, b.robots)  # same seed, same noise
    assert not np.array_equal(a.robots, state.robots)


def test_sim_backend_refuses_bad_input():
    backend = SimBackend(PhysicsParams.reference(), (3,))
    with pytest.raises(RuntimeError, match="before reset"):
        backend.step(np.zeros(3, np.int64))
    backend.reset()
    with pytest.raises(ValueError, match="shape \\(3,\\)"):
        backend.step(np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="action ids"):
        backend.step(np.array([0, 1, 7]))
    with pytest.raises(ValueError, match="team_sizes"):
        SimBackend(PhysicsParams.reference(), (3, 0))


def test_cone_observer_shows_each_robot_its_own_teams_rod_only():
    backend = SimBackend(PhysicsParams.reference(), (5, 5), seed=0, rod_spacing_um=120.0)
    state = backend.reset()
    team = np.repeat([0, 1], 5)
    obs = ConeObserver()(state.robots, state.rods, state.present, team)
    assert obs.shape == (10, 10) and obs.dtype == np.float32
    for r in range(2):  # the rod block equals a world holding only that team's rod
        alone, _ = observe(state.robots[None], state.rods[None, r:r + 1], cones=5, cone_angle=math.pi)
        np.testing.assert_array_equal(obs[team == r], alone[0][team == r])
    both, _ = observe(state.robots[None], state.rods[None], cones=5, cone_angle=math.pi)
    assert not np.array_equal(obs, both[0])  # 120 um apart: robots see the other rod without teams
