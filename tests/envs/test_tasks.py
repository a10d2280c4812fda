"""Task definitions: configs, start grids, obstacle layouts, performance and success (MODEL.md §1.4,
§4.1, §4.5, §5). Pure numpy, no physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs.tasks import (MultiRodConfig, RotationConfig, TransportConfig, grid_sites,
                                 make_task, multi_rod_performance, obstacle_layout,
                                 rotation_performance, segment_points, signed_rotation, start_grid,
                                 target_distance, task_performance, transport_performance,
                                 transport_success, wrap_angle)

VERTICAL = np.array([[[0.0, 0.0, np.pi / 2]]])  # (W=1, R=1, 3): the start rod


def test_wrap_angle_matches_the_authors_formula():
    t = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -7.0, 6.2])
    w = wrap_angle(t)
    assert ((w >= -np.pi) & (w < np.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(t), atol=1e-12)
    assert w[1] == pytest.approx(-np.pi)  # [-pi, pi): +pi maps to -pi


def test_segment_points_span_the_rod_length():
    pts = segment_points(VERTICAL, 96.0, 60)
    assert pts.shape == (1, 1, 60, 2)
    np.testing.assert_allclose(pts[0, 0, 0], [0.0, -48.0], atol=1e-12)
    np.testing.assert_allclose(pts[0, 0, -1], [0.0, 48.0], atol=1e-12)
    np.testing.assert_allclose(np.diff(pts[0, 0, :, 1]), 96.0 / 59)


def test_rotation_performance_is_the_wrapped_magnitude():
    after = VERTICAL + [0.0, 0.0, 0.1]
    assert rotation_performance(VERTICAL, after)[0, 0] == pytest.approx(0.1)
    assert rotation_performance(after, VERTICAL)[0, 0] == pytest.approx(0.1)
    # across the branch cut: 3.1 -> -3.1 is a rotation by 2 pi - 6.2, not 6.2
    a, b = np.array([[[0, 0, 3.1]]]), np.array([[[0, 0, -3.1]]])
    assert rotation_performance(a, b)[0, 0] == pytest.approx(2 * np.pi - 6.2)
    assert signed_rotation(a, b)[0, 0] == pytest.approx(2 * np.pi - 6.2)
    # unwrapped angles (never wrapped in the state) count by their difference only
    assert rotation_performance(VERTICAL + [0, 0, 4 * np.pi], after)[0, 0] == pytest.approx(0.1)


def test_multi_rod_performance_is_signed_by_the_sense():
    before = np.zeros((1, 2, 3))
    after = np.array([[[0, 0, 0.2], [0, 0, 0.2]]])
    np.testing.assert_allclose(multi_rod_performance(before, after, [[1.0, -1.0]]), [[0.2, -0.2]])
    np.testing.assert_allclose(task_performance("multi_rod", before, after, sense=[[1, -1]]), [[0.2, -0.2]])


def test_target_distance_takes_the_better_numbering():
    target = np.array([[0.0, 0.0, np.pi / 2]])
    assert target_distance(VERTICAL, target)[0, 0] == pytest.approx(0.0, abs=1e-12)
    flipped = VERTICAL + [0.0, 0.0, np.pi]  # same segment, beads numbered the other way
    assert target_distance(flipped, target)[0, 0] == pytest.approx(0.0, abs=1e-9)
    shifted = VERTICAL + [3.0, 4.0, 0.0]
    assert target_distance(shifted, target)[0, 0] == pytest.approx(5.0)
    # perpendicular through the centre: mean |t_k - b_k| = mean sqrt(2) |s_k| over the offsets
    cross = np.array([[[0.0, 0.0, 0.0]]])
    s = (np.arange(60) - 29.5) * 96 / 59
    assert target_distance(cross, target)[0, 0] == pytest.approx(np.mean(np.sqrt(2) * np.abs(s)))


def test_transport_performance_is_the_decrease_of_v():
    target = np.array([[30.0, 40.0, np.pi / 2]])  # the start rod moved by 50 um
    closer = VERTICAL + [3.0, 4.0, 0.0]
    np.testing.assert_allclose(transport_performance(VERTICAL, closer, target), [[5.0]], atol=1e-9)
    np.testing.assert_allclose(transport_performance(closer, VERTICAL, target), [[-5.0]], atol=1e-9)


@pytest.mark.parametrize("shift, mean_ok, every_ok", [(5.0, True, True), (7.0, True, False),
                                                      (9.0, False, False)])
def test_success_criteria_on_shifted_rods(shift, mean_ok, every_ok):
    target = np.array([[0.0, 0.0, np.pi / 2]])
    rods = VERTICAL + [shift, 0.0, 0.0]  # every segment distance equals the shift
    assert transport_success(rods, target, "mean")[0] == mean_ok  # mean < 8
    assert transport_success(rods, target, "every")[0] == every_ok  # every < 6


def test_every_criterion_is_stricter_for_a_tilted_rod():
    # tilted by 0.2 rad about the centre: end segments ~9.6 um, mean ~4.8 um
    target = np.array([[0.0, 0.0, np.pi / 2]])
    rods = VERTICAL + [0.0, 0.0, 0.2]
    assert transport_success(rods, target, "mean")[0]
    assert not transport_success(rods, target, "every")[0]
    assert transport_success(rods, target, "every", dist_um=10.0)[0]


def test_grid_matches_the_papers_examples():
    sites = grid_sites(30)  # sN = 6: 9 columns x 8 rows
    assert len(sites) == 72
    np.testing.assert_allclose(np.unique(sites[:, 0]), [-55, -45, -35, -25, -15, 15, 25, 35, 45])
    np.testing.assert_allclose(np.unique(sites[:, 1]), np.arange(-40, 31, 10))
    assert len(grid_sites(40)) == 90  # sN = 7: 10 columns x 9 rows


@pytest.mark.parametrize("n", [1, 30, 101, 1000])
def test_start_grid_holds_any_n_on_distinct_sites(n):
    robots = start_grid(n, np.random.default_rng(0))
    assert robots.shape == (n, 3)
    assert len(np.unique(robots[:, :2], axis=0)) == n
    assert (np.abs(robots[:, 0]) >= 15.0).all()  # the 10 um corridor beside the rod
    assert ((robots[:, 2] >= 0) & (robots[:, 2] < 2 * np.pi)).all()
    if n > 1:
        d = np.linalg.norm(robots[:, None, :2] - robots[None, :, :2], axis=-1)
        assert d[~np.eye(n, dtype=bool)].min() >= 10.0 - 1e-9  # no initial overlaps
    np.testing.assert_array_equal(robots, start_grid(n, np.random.default_rng(0)))


def test_obstacle_layouts():
    points, robot_dx, rod_dx, target = obstacle_layout("random")
    assert points.shape == (7, 2) and robot_dx == rod_dx == 0.0 and target is None
    wall, robot_dx, _, _ = obstacle_layout("wall")
    assert wall.shape == (60, 2) and np.allclose(wall[:, 0], -52.0) and robot_dx == -100.0
    assert np.allclose(obstacle_layout("wall_close")[0][:, 0], -40.0)
    tube, robot_dx, rod_dx, target = obstacle_layout("target_inside_tube")
    assert tube.shape == (300, 2) and (robot_dx, rod_dx) == (-92.0, -40.0)
    np.testing.assert_allclose(target, [0.0, 0.0, 0.0])
    # a channel |y| = 20 between x = -25 and 25, closed above and below by walls at x = +-25
    channel = np.isclose(np.abs(tube[:, 1]), 20.0)
    assert channel.sum() == 60 and (np.abs(tube[channel, 0]) < 25.0).all()
    np.testing.assert_allclose(np.abs(tube[~channel, 0]), 25.0)
    assert (np.abs(tube[~channel, 1]) > 20.0).all() and np.abs(tube[:, 1]).max() == pytest.approx(118.0)
    np.testing.assert_allclose(obstacle_layout("target_across_tube")[3], [70.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="obstacles must be one of"):
        obstacle_layout("maze")


def test_transport_start_puts_the_target_50um_away():
    task = make_task("transport", TransportConfig(n_agents=30))
    for seed in range(5):
        s = task.start(np.random.default_rng(seed))
        assert np.hypot(*s.target[:2]) == pytest.approx(50.0)
        np.testing.assert_allclose(s.rods, [[0.0, 0.0, np.pi / 2]])
    obst = make_task("transport", TransportConfig(n_agents=30, obstacles="wall",
                                                  target_distance_um=60.0))
    s = obst.start(np.random.default_rng(0))
    np.testing.assert_allclose(s.target, [60.0, 0.0, 0.0])  # the authors' obstacle target
    assert s.robots[:, 0].max() < -50.0  # robots moved behind the wall


def test_multi_rod_start_teams_and_senses():
    task = make_task("multi_rod", MultiRodConfig(n_agents=10, n_rods=3))
    assert task.teams == (4, 3, 3)
    np.testing.assert_array_equal(task.team, [0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
    s = task.start(np.random.default_rng(0))
    assert s.rods.shape == (3, 3) and np.allclose(np.diff(s.rods[:, 0]), task.rod_spacing_um)
    assert set(s.sense) <= {-1.0, 1.0}
    for r, sl in enumerate([slice(0, 4), slice(4, 7), slice(7, 10)]):  # each team by its rod
        assert np.abs(s.robots[sl, 0] - s.rods[r, 0]).max() < task.rod_spacing_um / 2
    fixed = make_task("multi_rod", MultiRodConfig(n_agents=4, n_rods=2, senses=(1, -1)))
    np.testing.assert_allclose(fixed.start(np.random.default_rng(0)).sense, [1.0, -1.0])
    with pytest.raises(ValueError, match="too small"):
        make_task("multi_rod", MultiRodConfig(n_agents=6, n_rods=2, rod_spacing_um=50.0))


@pytest.mark.parametrize("cls, kwargs, match", [
    (RotationConfig, dict(n_agents=0), "n_agents"),
    (RotationConfig, dict(n_agents=1001), "n_agents"),
    (RotationConfig, dict(n_agents=5, max_steps=0), "max_steps"),
    (RotationConfig, dict(n_agents=5, obstacles="maze"), "obstacles"),
    (RotationConfig, dict(n_agents=5, arena_size_um=(600.0,)), "arena_size_um"),
    (TransportConfig, dict(n_agents=5, success="median"), "success"),
    (MultiRodConfig, dict(n_agents=5, teams=(2, 2, 2)), "teams"),
    (MultiRodConfig, dict(n_agents=5, senses=(1, 0, 1)), "senses"),
    (MultiRodConfig, dict(n_agents=5, group_map="each"), "group_map"),
    (MultiRodConfig, dict(n_agents=5, obstacles="random"), "obstacles"),
    (MultiRodConfig, dict(n_agents=2, n_rods=3), "at least one robot"),
])
def test_bad_configs_raise(cls, kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        cls(**kwargs)


def test_config_defaults_follow_the_paper():
    assert RotationConfig(n_agents=30).max_steps == 370
    t = TransportConfig(n_agents=30)
    assert (t.max_steps, t.cones, t.success, t.success_dist_um) == (3000, 10, "mean", 8.0)
    assert TransportConfig(n_agents=30, success="every").success_dist_um == 6.0
    assert math.isclose(RotationConfig(n_agents=1).cone_angle_rad, math.pi)


def test_tasks_are_registered_classes_owning_their_defaults():
    from swarm_rl.envs.tasks import TASKS, MultiRodTask, RotationTask, TransportTask, task_class

    assert TASKS == {"rotation": RotationTask, "transport": TransportTask, "multi_rod": MultiRodTask}
    assert [TASKS[t].physics_defaults["fr_rod"] for t in TASKS] == [4.0, 3.0, 4.0]  # MODEL.md §8
    assert RotationTask.training_defaults("torque") == {"gamma": 0.999, "lr_critic": 0.1}
    assert TransportTask.training_defaults("counterfactual") == {"gamma": 0.999, "lr_critic": 5e-6}
    with pytest.raises(ValueError, match="no training defaults for reward 'shaped'"):
        RotationTask.training_defaults("shaped")
    with pytest.raises(ValueError, match="valid tasks"):
        task_class("rotate")
    assert TransportTask.terminates and not RotationTask.terminates and MultiRodTask.has_sense


def test_a_new_task_class_registers_itself_and_names_must_be_unique():
    from swarm_rl.envs.tasks import TASKS, RotationTask

    class Spin(RotationTask):
        name = "spin_test"

    try:
        assert TASKS["spin_test"] is Spin
        with pytest.raises(ValueError, match="taken"):
            type("Again", (RotationTask,), {"name": "spin_test"})
    finally:
        del TASKS["spin_test"]


def test_agent_groups_and_scoring_without_an_instance():
    from swarm_rl.envs.tasks import MultiRodTask, TransportTask

    teams = make_task("multi_rod", MultiRodConfig(n_agents=5, n_rods=2, group_map="teams"))
    assert teams.agent_groups() == [("team0", slice(0, 3)), ("team1", slice(3, 5))]
    one = make_task("multi_rod", MultiRodConfig(n_agents=5, n_rods=2))
    assert one.agent_groups() == [("agents", slice(0, 5))] and one.n_rods == 2
    target = np.array([[0.0, 0.0, np.pi / 2]])
    assert TransportTask.step_success(VERTICAL + [7.0, 0, 0], target=target, success="every") == [False]
    assert TransportTask.step_success(VERTICAL + [7.0, 0, 0], target=target) == [True]
    with pytest.raises(ValueError, match="needs sense"):
        MultiRodTask.step_performance(VERTICAL, VERTICAL)
    with pytest.raises(TypeError, match="needs a TransportConfig"):
        make_task("transport", RotationConfig(n_agents=3))


def test_make_env_applies_the_task_physics_defaults_unless_given():
    from swarm_rl.envs import make_env

    assert make_env("transport", n_agents=2).params.fr_rod == 3.0
    assert make_env("transport", n_agents=2, fr_rod=5.0).params.fr_rod == 5.0
