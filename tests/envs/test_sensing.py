"""Cone perception and touch (MODEL.md §3): golden values, a numpy oracle, masks, invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs import sensing
from swarm_rl.envs.sensing import observe, rod_beads, rod_distance

SPACING = 96.0 / 59.0  # bead spacing of the default rod, um
VERTICAL_ROD = np.array([[[0.0, 0.0, math.pi / 2]]])  # (W=1, R=1, 3), the rod of MODEL.md §13
FAR_ROD = np.array([[[1e4, 1e4, 0.0]]])  # a rod out of the way
TRANSPORT = dict(cones=10, cone_angle=6.2832)  # the transport task's cones (MODEL.md §3.1)
ROTATION = dict(cones=5, cone_angle=math.pi)


# ---------------------------------------------------------------------------------------------
# A direct transcription of MODEL.md §3.2 and §3.5 in float64 numpy, one world at a time.


def _oracle_block(obs_pose, pts, sigma, cones, cone_angle, seen):
    """obs_pose (N, 3), pts (P, 2), seen (N, P) bool -> (N, cones) summed contributions."""
    d = pts[None, :, :] - obs_pose[:, None, :2]  # (N, P, 2)
    r = np.hypot(d[..., 0], d[..., 1]) + 1e-10
    t = (np.arctan2(d[..., 1], d[..., 0]) - obs_pose[:, 2:3]) / (2 * np.pi)
    alpha = (t - np.floor(t + 0.5)) * 2 * np.pi
    w = 0.5 * np.arctan2(0.01, r)
    v = np.minimum(sigma / r, 1.0)
    edges = -cone_angle / 2 + cone_angle * np.arange(cones + 1) / cones
    overlap = np.maximum(0.0, np.minimum(alpha[..., None] + w[..., None], edges[1:])
                         - np.maximum(alpha[..., None] - w[..., None], edges[:-1]))
    contrib = v[..., None] * overlap / (2 * w[..., None])
    contrib *= (seen & (np.abs(alpha) < cone_angle / 2 + w))[..., None]
    return contrib.sum(axis=1)


def _oracle(robots, rods, cones, cone_angle, target=None, obstacles=None, present=None,
            team=None):
    n_worlds, n = robots.shape[:2]
    present = np.ones((n_worlds, n), bool) if present is None else present
    beads = rod_beads(rods)  # (W, R, M, 2)
    obs = []
    touch = np.zeros((n_worlds, n), bool)
    for w in range(n_worlds):
        pose, here = robots[w], present[w]
        others = here[None, :] & ~np.eye(n, dtype=bool)
        parts = [_oracle_block(pose, pose[:, :2], 6.0, cones, cone_angle, others)]
        rod_block = 0.0
        for r in range(rods.shape[1]):
            mine = (np.ones(n, bool) if team is None
                    else np.broadcast_to(team, (n_worlds, n))[w] == r)
            seen = np.broadcast_to(mine[:, None], (n, beads.shape[2]))
            rod_block = rod_block + _oracle_block(pose, beads[w, r], SPACING, cones, cone_angle,
                                                  seen)
        parts.append(rod_block)
        if target is not None:
            pts = rod_beads(target[:, None, :])[w, 0]
            parts.append(_oracle_block(pose, pts, SPACING, cones, cone_angle,
                                       np.ones((n, 60), bool)))
        if obstacles is not None:
            pts = obstacles if obstacles.ndim == 2 else obstacles[w]
            parts.append(_oracle_block(pose, pts, SPACING, cones, cone_angle,
                                       np.ones((n, len(pts)), bool)))
        obs.append(np.concatenate(parts, axis=1) * here[:, None])
        # touch: near bead, then grow through the contact graph until nothing changes
        near = np.linalg.norm(pose[:, None, :2] - beads[w].reshape(-1, 2)[None], axis=-1).min(1)
        adj = np.linalg.norm(pose[:, None, :2] - pose[None, :, :2], axis=-1) < 8.5
        adj &= here[:, None] & here[None, :]
        t_w = (near <= 8.5) & here
        while True:
            grown = t_w | (adj & t_w[None, :]).any(axis=1)
            if (grown == t_w).all():
                break
            t_w = grown
        touch[w] = t_w
    return np.stack(obs), touch


def _random_scene(rng, n_worlds=3, n=12, n_rods=1, spread_um=40.0):
    robots = np.concatenate([rng.uniform(-spread_um, spread_um, (n_worlds, n, 2)),
                             rng.uniform(-20.0, 20.0, (n_worlds, n, 1))], axis=-1)  # wound headings
    rods = np.concatenate([rng.uniform(-20.0, 20.0, (n_worlds, n_rods, 2)),
                           rng.uniform(-10.0, 10.0, (n_worlds, n_rods, 1))], axis=-1)
    return robots, rods


def _on_edges(rng, cones, cone_angle):
    """One world per (edge, offset): a robot at the origin whose heading puts its neighbour on, or
    a fraction of the half-width w away from, a cone edge (the split path of the binning)."""
    neighbour = np.array([17.0, 5.0])
    w = 0.5 * math.atan2(0.01, np.hypot(*neighbour))
    edges = -cone_angle / 2 + cone_angle * np.arange(cones + 1) / cones
    offsets = np.array([-2.0, -1.0, -0.5, 0.0, 0.3, 1.0, 2.0]) * w
    headings = (math.atan2(5.0, 17.0) - (edges[:, None] + offsets[None, :])).ravel()
    robots = np.zeros((len(headings), 2, 3))  # (W, N=2, 3)
    robots[:, 0, 2] = headings + 2 * np.pi * rng.integers(-3, 4, len(headings))
    robots[:, 1, :2] = neighbour
    return robots


# ---------------------------------------------------------------------------------------------
# Golden values (MODEL.md §13 item 6, §3.2)


def test_golden_robot_touching_the_rod():
    obs, touch = observe(np.array([[[-6.0, 0.0, 0.0]]]), VERTICAL_ROD, **ROTATION)
    # 1e-3: the golden values are quoted to 3 decimals from the float32 Fortran
    np.testing.assert_allclose(obs[0, 0, 5:], [1.680, 0.844, 0.537, 0.844, 1.680], atol=1e-3)
    np.testing.assert_array_equal(obs[0, 0, :5], 0.0)
    assert touch[0, 0]


def test_golden_second_robot_touches_through_the_chain():
    robots = np.array([[[-6.0, 0.0, 0.0], [-12.5, 0.0, 0.0]]])
    obs, touch = observe(robots, VERTICAL_ROD, **ROTATION)
    assert obs[0, 1, 2] == pytest.approx(0.923, abs=1e-3)  # 3 decimals quoted (MODEL.md §13)
    assert rod_distance(robots, VERTICAL_ROD)[0, 1] > 8.5  # it does not touch the rod itself
    assert touch[0].tolist() == [True, True]


def test_golden_robot_far_from_the_rod():
    obs, touch = observe(np.array([[[-30.0, 40.0, math.pi / 2]]]), VERTICAL_ROD, **ROTATION)
    assert obs[0, 0, 5] == pytest.approx(0.267, abs=1e-3)  # 3 decimals quoted (MODEL.md §13)
    assert not touch[0, 0]


@pytest.mark.parametrize("cone_angle", [2 * math.pi, 6.2832])
def test_neighbour_behind_is_half_counted_in_360_degrees(cone_angle):
    robots = np.array([[[0.0, 0.0, 0.0], [-6.5, 0.0, 0.0]]])  # neighbour straight behind
    obs, _ = observe(robots, FAR_ROD, cones=10, cone_angle=cone_angle)
    w = 0.5 * math.atan2(0.01, 6.5)
    # the wrap sends the bearing to -pi: only cone 0 sees it, over [-pi - w, -pi + w] clipped at
    # its edge -C/2 (6.2832 / 2 lies 7e-6 rad beyond pi)
    expected = 6.0 / 6.5 * (w + cone_angle / 2 - math.pi) / (2 * w)
    assert obs[0, 0, 0] == pytest.approx(expected, rel=1e-6)  # float32 output
    assert obs[0, 0, 0] == pytest.approx(0.46, abs=0.01)  # MODEL.md §3.2: "0.46 instead of 0.92"
    np.testing.assert_array_equal(obs[0, 0, 1:10], 0.0)
    side = observe(np.array([[[0.0, 0.0, 0.0], [0.0, 6.5, 0.0]]]), FAR_ROD, cones=10,
                   cone_angle=cone_angle)[0]
    assert side[0, 0, :10].sum() == pytest.approx(6.0 / 6.5, rel=1e-6)  # float32 output


def test_far_neighbour_straight_behind_lands_in_cone_0_as_the_wrap_says():
    # bearing -pi after the wrap; 1000 um away its half-width 5e-6 rad fits inside the 7.3e-6 rad
    # by which the transport cones (6.2832) reach past -pi, so cone 0 gets all of it
    robots = np.array([[[0.0, 0.0, 0.0], [-1000.0, 0.0, 0.0]]])
    obs, _ = observe(robots, FAR_ROD, **TRANSPORT)
    assert obs[0, 0, 0] == pytest.approx(6.0 / 1000.0, rel=1e-6)  # float32 output
    np.testing.assert_array_equal(obs[0, 0, 1:10], 0.0)


def test_object_on_a_cone_edge_is_split_evenly():
    # 180 deg / 5 cones: the edge between cones 1 and 2 lies 18 deg to the right of the heading
    heading = math.radians(18.0)
    robots = np.array([[[0.0, 0.0, heading], [10.0, 0.0, 0.0]]])
    obs, _ = observe(robots, FAR_ROD, **ROTATION)
    np.testing.assert_allclose(obs[0, 0, :5], [0.0, 0.3, 0.3, 0.0, 0.0], atol=1e-6)  # float32


# ---------------------------------------------------------------------------------------------
# Against the oracle


@pytest.mark.parametrize("cones,cone_angle", [(5, math.pi), (10, 6.2832), (10, 2 * math.pi),
                                              (3, 1.0), (1, 0.3)])
def test_matches_the_oracle_on_random_scenes(cones, cone_angle):
    rng = np.random.default_rng(cones)
    robots, rods = _random_scene(rng, n_rods=2)
    target = rods[:, 0] + [30.0, -10.0, 1.0]
    obstacles = rng.uniform(-50.0, 50.0, (3, 5, 2))
    obs, touch = observe(robots, rods, cones=cones, cone_angle=cone_angle, target=target,
                         obstacles=obstacles)
    want, want_touch = _oracle(robots, rods, cones, cone_angle, target, obstacles)
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)  # float32 output
    np.testing.assert_array_equal(touch, want_touch)


def test_matches_the_oracle_with_present_and_team_masks():
    rng = np.random.default_rng(11)
    robots, rods = _random_scene(rng, n_worlds=3, n=14, n_rods=3, spread_um=25.0)
    present = rng.random((3, 14)) < 0.7
    team = rng.integers(0, 3, (3, 14))
    obs, touch = observe(robots, rods, **TRANSPORT, present=present, team=team)
    want, want_touch = _oracle(robots, rods, **TRANSPORT, present=present, team=team)
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)  # float32 output
    np.testing.assert_array_equal(touch, want_touch)
    assert want_touch.any() and not want_touch.all()  # the scene exercises both outcomes


@pytest.mark.parametrize("cones,cone_angle", [(5, math.pi), (10, 6.2832), (10, 2 * math.pi)])
def test_matches_the_oracle_on_and_near_cone_edges(cones, cone_angle):
    robots = _on_edges(np.random.default_rng(1), cones, cone_angle)
    rods = FAR_ROD.repeat(len(robots), 0)
    obs, _ = observe(robots, rods, cones=cones, cone_angle=cone_angle)
    want, _ = _oracle(robots, rods, cones, cone_angle)
    assert ((want[:, 0, :cones] > 0).sum(-1) == 2).sum() >= cones - 1  # split objects are tested
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)  # float32 output


@pytest.mark.parametrize("cones,cone_angle", [(5, math.pi), (3, 1.0)])
def test_a_rod_just_behind_the_observer_matches_the_oracle(cones, cone_angle):
    # Robots facing -x at local x = -d of a nearly vertical rod and target: for d below PART_SIZE
    # the edge beads are partly seen (|alpha| - pi/2 ~ d / r against w ~ 0.005 / r), above it the
    # kernel skips the whole segment as behind the observer. Both must equal the oracle.
    gaps = np.array([0.002, 0.004, 0.006, 0.0105, 0.0115, 0.02, 1.0, -0.004])
    rods = np.array([[[0.0, 0.0, math.pi / 2 + 1e-5]]]).repeat(len(gaps), 0)
    robots = np.zeros((len(gaps), 2, 3))
    robots[:, 0] = np.stack([-gaps, np.full_like(gaps, 20.0), np.full_like(gaps, math.pi)], -1)
    robots[:, 1] = [-30.0, -70.0, 0.0]
    target = np.array([[0.0, 80.0, math.pi / 2]]).repeat(len(gaps), 0)
    obs, _ = observe(robots, rods, cones=cones, cone_angle=cone_angle, target=target)
    want, _ = _oracle(robots, rods, cones, cone_angle, target=target)
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)  # float32 output
    if cone_angle == math.pi:
        assert (want[:2, 0, cones:2 * cones].sum(-1) > 0).all()  # d < PART_SIZE / 2: partly seen
        np.testing.assert_array_equal(want[2:7, 0, cones:], 0.0)  # unseen (skipped from 0.011)


def test_large_swarm_matches_the_oracle_on_both_kernel_paths():
    rng = np.random.default_rng(5)
    robots, rods = _random_scene(rng, n_worlds=1, n=500, spread_um=150.0)
    obs, touch = observe(robots, rods, **TRANSPORT)  # 500 * 560 pairs: the threaded path
    want, want_touch = _oracle(robots, rods, **TRANSPORT)
    np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-5)  # float32 of sums up to ~50
    np.testing.assert_array_equal(touch, want_touch)
    assert robots.shape[1] * (robots.shape[1] + 60) >= sensing._PARALLEL_MIN_PAIRS


def test_float32_binning_errors_are_well_within_the_margin():
    # pass 1 bins in float32: its bearing (offsets rounded to float32, the rotation, the
    # polynomial) and its cone edges k dc - C/2 must each stay far inside _BEARING_EPS32
    rng = np.random.default_rng(2)
    m = 20000
    scale = 10.0 ** rng.uniform(-3, 3, (m, 1))  # um
    d = np.concatenate([rng.normal(0.0, 1.0, (m, 2)) * scale,
                        [[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1e-30]]])
    theta = rng.uniform(-1e3, 1e3, len(d))  # wound headings
    theta[-7:] = 0.0
    f32 = np.float32
    got = np.array([sensing._bearing32(f32(x), f32(y), f32(math.cos(t)), f32(math.sin(t)))
                    for (x, y), t in zip(d, theta)], dtype=np.float64)
    want = np.arctan2(d[:, 1], d[:, 0]) - theta
    err = np.abs((got - want + np.pi) % (2 * np.pi) - np.pi)
    assert err.max() < 0.25 * sensing._BEARING_EPS32
    for cones, cone_angle in [(5, math.pi), (10, 6.2832), (10, 2 * math.pi), (3, 1.0), (1, 0.3)]:
        k = np.arange(cones + 1, dtype=np.float32)
        low32 = k * f32(cone_angle / cones) - f32(0.5 * cone_angle)
        edges = -cone_angle / 2 + cone_angle * np.arange(cones + 1) / cones
        assert np.abs(low32.astype(np.float64) - edges).max() < 0.25 * sensing._BEARING_EPS32


# ---------------------------------------------------------------------------------------------
# Touch (MODEL.md §3.5)


def test_touch_thresholds_are_inclusive_for_the_rod_and_strict_for_the_chain():
    geometry = dict(rod_length_um=118.0, n_beads=60)  # bead spacing 2: exact bead positions
    rod = np.array([[[0.0, 0.0, 0.0]]])  # horizontal, last bead at (59, 0)
    robots = np.array([[[59.0 + 8.5, 0.0, 0.0],  # exactly 8.5 from the last bead: touches
                        [59.0 + 17.0, 0.0, 0.0],  # exactly 8.5 from robot 0: not chained
                        [0.0, 50.0, 0.0]]])
    assert rod_distance(robots, rod, **geometry)[0, 0] == 8.5
    _, touch = observe(robots, rod, **ROTATION, **geometry)
    assert touch[0].tolist() == [True, False, False]
    robots[0, 1, 0] -= 1e-9  # just under 8.5 from robot 0
    assert observe(robots, rod, **ROTATION, **geometry)[1][0].tolist() == [True, True, False]


def test_touch_propagates_along_a_long_chain_in_any_order():
    chain = np.zeros((1, 8, 3))
    chain[0, :, 0] = -6.0 - 7.0 * np.array([7, 3, 0, 5, 1, 6, 2, 4])  # shuffled, 7 um apart
    _, touch = observe(chain, VERTICAL_ROD, **ROTATION)
    assert touch.all()


def test_rod_distance_and_beads():
    beads = rod_beads(VERTICAL_ROD)
    assert beads.shape == (1, 1, 60, 2)
    ends = beads[0, 0, [0, -1]]
    np.testing.assert_allclose(ends, [[0.0, -48.0], [0.0, 48.0]], atol=1e-12)  # float64 geometry
    np.testing.assert_allclose(np.diff(beads[0, 0, :, 1]), SPACING, rtol=1e-12)  # float64 sums
    d = rod_distance(np.array([[[-6.0, 0.0, 0.0], [0.0, 60.0, 1.0]]]), VERTICAL_ROD)
    np.testing.assert_allclose(d, [[math.hypot(6.0, SPACING / 2), 12.0]], rtol=1e-12)  # float64
    two = np.array([[[0.0, 0.0, math.pi / 2], [100.0, 0.0, math.pi / 2]]])
    assert rod_distance(np.array([[[94.0, 0.0, 0.0]]]), two)[0, 0] == pytest.approx(
        math.hypot(6.0, SPACING / 2), rel=1e-12)  # the nearest of any rod; float64



def test_rod_distance_equals_the_nearest_of_all_beads():
    """The O(1) rule (the bead nearest in axial coordinate) against every bead, many rods."""
    rng = np.random.default_rng(7)
    robots = np.concatenate([rng.uniform(-80, 80, (3, 200, 2)), rng.uniform(0, 6.3, (3, 200, 1))], -1)
    rods = np.concatenate([rng.uniform(-30, 30, (3, 2, 2)), rng.uniform(-4, 4, (3, 2, 1))], -1)
    beads = rod_beads(rods).reshape(3, 1, -1, 2)  # (W, 1, R * M, 2)
    brute = np.sqrt(((robots[:, :, None, :2] - beads) ** 2).sum(-1)).min(-1)
    np.testing.assert_allclose(rod_distance(robots, rods), brute, rtol=1e-12, atol=1e-12)

# ---------------------------------------------------------------------------------------------
# Masks


@pytest.mark.parametrize("absent_coordinates", ["kept", "nan"])
def test_absent_robot_is_the_same_as_no_robot(absent_coordinates):
    rng = np.random.default_rng(3)
    robots, rods = _random_scene(rng, n_worlds=2, n=10, spread_um=15.0)
    present = np.ones((2, 10), bool)
    present[0, 3] = present[1, 7] = False
    given = robots.copy()
    if absent_coordinates == "nan":
        given[~present] = np.nan  # lost robots need no coordinates
    obs, touch = observe(given, rods, **TRANSPORT, present=present)
    for w, gone in [(0, 3), (1, 7)]:
        keep = np.arange(10) != gone
        sub_obs, sub_touch = observe(robots[w:w + 1, keep], rods[w:w + 1], **TRANSPORT)
        np.testing.assert_allclose(obs[w, keep], sub_obs[0], rtol=1e-6, atol=1e-6)  # float32 sums
        np.testing.assert_array_equal(touch[w, keep], sub_touch[0])
        np.testing.assert_array_equal(obs[w, gone], 0.0)
        assert not touch[w, gone]


def test_absent_robot_breaks_the_touch_chain():
    robots = np.array([[[-6.0, 0.0, 0.0], [-13.0, 0.0, 0.0], [-20.0, 0.0, 0.0]]])
    assert observe(robots, VERTICAL_ROD, **ROTATION)[1].all()
    present = np.array([[True, False, True]])
    _, touch = observe(robots, VERTICAL_ROD, **ROTATION, present=present)
    assert touch[0].tolist() == [True, False, False]


def test_team_sees_only_its_own_rod_but_touches_any():
    rng = np.random.default_rng(4)
    robots, _ = _random_scene(rng, n_worlds=2, n=8, spread_um=30.0)
    rods = np.array([[[-20.0, 0.0, 0.3], [25.0, 10.0, 2.0]]]).repeat(2, 0)
    robots[:, 0, :2] = [-20.0, 6.0]  # touching rod 0
    team = np.array([1, 0, 1, 0, 1, 0, 1, 0])
    obs, touch = observe(robots, rods, **ROTATION, team=team)
    for r in range(2):
        alone, _ = observe(robots, rods[:, r:r + 1], **ROTATION)
        mine = team == r
        np.testing.assert_array_equal(obs[:, mine], alone[:, mine])  # same kernel, same sums
    _, all_rods_touch = observe(robots, rods, **ROTATION)
    np.testing.assert_array_equal(touch, all_rods_touch)
    assert touch[:, 0].all()  # robot 0 (team 1) touches rod 0
    per_world = observe(robots, rods, **ROTATION, team=np.broadcast_to(team, (2, 8)))[0]
    np.testing.assert_array_equal(per_world, obs)


def test_target_and_obstacle_blocks_see_points_like_a_rod():
    rng = np.random.default_rng(6)
    robots, rods = _random_scene(rng, n_worlds=2, n=6)
    beads = rod_beads(rods)[:, 0]  # (W, 60, 2)
    obs, _ = observe(robots, rods, **TRANSPORT, target=rods[:, 0], obstacles=beads)
    np.testing.assert_array_equal(obs[..., 20:30], obs[..., 10:20])  # same points, same sums
    np.testing.assert_array_equal(obs[..., 30:40], obs[..., 10:20])
    shared = observe(robots, rods, **TRANSPORT, obstacles=beads[0])[0]
    per_world = observe(robots, rods, **TRANSPORT, obstacles=beads[[0, 0]])[0]
    np.testing.assert_array_equal(shared, per_world)


# ---------------------------------------------------------------------------------------------
# Shapes, dtypes, invariances


@pytest.mark.parametrize("with_target", [False, True])
@pytest.mark.parametrize("n_obstacles", [None, 0, 4])
def test_shapes_and_dtypes(with_target, n_obstacles):
    rng = np.random.default_rng(7)
    robots, rods = _random_scene(rng, n_worlds=3, n=5)
    target = np.zeros((3, 3)) if with_target else None
    obstacles = None if n_obstacles is None else rng.uniform(-9, 9, (n_obstacles, 2))
    obs, touch = observe(robots.astype(np.float32), rods, cones=7, cone_angle=2.0,
                         target=target, obstacles=obstacles)
    blocks = 2 + with_target + (n_obstacles is not None)
    assert obs.shape == (3, 5, 7 * blocks) and obs.dtype == np.float32
    assert touch.shape == (3, 5) and touch.dtype == np.bool_
    assert rod_distance(robots, rods).shape == (3, 5)
    empty, empty_touch = observe(np.zeros((2, 0, 3)), np.zeros((2, 1, 3)), **ROTATION)
    assert empty.shape == (2, 0, 10) and empty_touch.shape == (2, 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_rotating_and_translating_the_scene_changes_nothing(seed):
    rng = np.random.default_rng(seed)
    robots, rods = _random_scene(rng, n_worlds=2, n=15, n_rods=2)
    target = np.array([[10.0, 20.0, 0.4], [-5.0, 3.0, 2.0]])
    obstacles = rng.uniform(-40, 40, (6, 2))
    angle, shift = rng.uniform(-np.pi, np.pi), rng.uniform(-300, 300, 2)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def move(poses):
        out = poses.copy()
        out[..., :2] = poses[..., :2] @ rot.T + shift
        out[..., 2] += angle
        return out

    kwargs = dict(cones=5, cone_angle=math.pi)  # 180 deg: nothing seen near the +-pi seam
    obs, touch = observe(robots, rods, **kwargs, target=target, obstacles=obstacles)
    moved, moved_touch = observe(move(robots), move(rods), **kwargs, target=move(target),
                                 obstacles=obstacles @ rot.T + shift)
    np.testing.assert_allclose(moved, obs, atol=1e-5)  # float32 output, float64 geometry
    np.testing.assert_array_equal(moved_touch, touch)


def test_heading_winding_changes_nothing():
    rng = np.random.default_rng(8)
    robots, rods = _random_scene(rng, n_worlds=1, n=10)
    wound = robots.copy()
    wound[..., 2] += 2 * np.pi * rng.integers(-50, 50, (1, 10))
    obs = observe(robots, rods, **TRANSPORT)[0]
    np.testing.assert_allclose(observe(wound, rods, **TRANSPORT)[0], obs, atol=1e-5)  # float32


# ---------------------------------------------------------------------------------------------
# Bad input


GOOD = dict(robots=np.zeros((2, 3, 3)), rods=np.zeros((2, 1, 3)), cones=5, cone_angle=math.pi)


@pytest.mark.parametrize("change,error,match", [
    (dict(robots=np.zeros((2, 3))), ValueError, "robots must have shape"),
    (dict(robots=np.zeros((2, 3, 2))), ValueError, "robots must have shape"),
    (dict(rods=np.zeros((3, 1, 3))), ValueError, "rods has 3 worlds"),
    (dict(rods=np.zeros((2, 3))), ValueError, "rods must have shape"),
    (dict(robots=np.full((2, 3, 3), np.nan)), ValueError, "non-finite"),
    (dict(rods=np.full((2, 1, 3), np.inf)), ValueError, "non-finite"),
    (dict(robots=np.zeros((2, 3, 3), complex)), TypeError, "real numbers"),
    (dict(cones=0), ValueError, "cones must be >= 1"),
    (dict(cones=2.0), TypeError, "cones must be an int"),
    (dict(cones=True), TypeError, "cones must be an int"),
    (dict(cone_angle=0.0), ValueError, "cone_angle"),
    (dict(cone_angle=2 * math.pi + 0.02), ValueError, "cone_angle"),
    (dict(cone_angle=math.nan), ValueError, "cone_angle"),
    (dict(target=np.zeros((3, 3))), ValueError, "target has 3 worlds"),
    (dict(target=np.zeros((2, 2))), ValueError, "target must have shape"),
    (dict(target=np.full((2, 3), np.nan)), ValueError, "non-finite"),
    (dict(obstacles=np.zeros((4, 3))), ValueError, "obstacles must have shape"),
    (dict(obstacles=np.zeros((3, 4, 2))), ValueError, "obstacles has 3 worlds"),
    (dict(present=np.ones((2, 3), int)), TypeError, "present must be a bool"),
    (dict(present=np.ones((2, 4), bool)), ValueError, "present must have shape"),
    (dict(team=np.zeros(3)), TypeError, "team must be an integer"),
    (dict(team=np.zeros(4, int)), ValueError, "team must have shape"),
    (dict(team=np.array([0, 1, 0])), ValueError, "team values must index"),
    (dict(n_beads=1), ValueError, "n_beads"),
    (dict(rod_length_um=-1.0), ValueError, "rod_length_um"),
])
def test_bad_input_is_rejected_with_a_clear_error(change, error, match):
    with pytest.raises(error, match=match):
        observe(**{**GOOD, **change})


def test_non_finite_present_robot_is_rejected():
    robots = np.zeros((1, 2, 3))
    robots[0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        observe(robots, np.zeros((1, 1, 3)), **ROTATION, present=np.array([[True, True]]))


def test_observe_returns_the_rod_distance_it_used_for_touch():
    from swarm_rl.envs.sensing import observe as _observe, rod_distance as _rod_distance

    rng = np.random.default_rng(3)
    robots = np.stack([rng.uniform(-30, 30, (2, 12)), rng.uniform(-60, 60, (2, 12)),
                       rng.uniform(0, 6.3, (2, 12))], -1)
    rods = np.array([[[0.0, 0.0, np.pi / 2]], [[5.0, -3.0, 0.3]]])
    obs, touch, dist = _observe(robots, rods, cones=5, cone_angle=np.pi, return_distance=True)
    obs2, touch2 = _observe(robots, rods, cones=5, cone_angle=np.pi)
    np.testing.assert_array_equal(obs, obs2)
    np.testing.assert_array_equal(touch, touch2)
    np.testing.assert_array_equal(dist, _rod_distance(robots, rods))
