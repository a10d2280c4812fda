"""Spot patterns per action (geometry on a pose off every symmetry axis, both turn senses, both
cap conventions), the safety clamp and the scan schedule's realisable and refused patterns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.rigs.spots import (PowerLimits, ScannerLimits, SpotConfig, SpotPattern,
                                 build_schedule, clamp_powers, spot_pattern)

THETA = 0.3  # a heading on no symmetry axis: a swapped sign or axis moves the spot elsewhere
POSE = np.array([[10.0, -5.0, THETA]])
U = np.array([math.cos(THETA), math.sin(THETA)])  # heading
L = np.array([-math.sin(THETA), math.cos(THETA)])  # robot's left (CCW of the heading, y up)


def pattern_for(action, config=SpotConfig(), pose=POSE):
    return spot_pattern(pose, np.array([action]), np.array([True]), config)


def test_forward_is_one_spot_on_the_trailing_cap_at_2_7_uw():
    p = pattern_for(1)
    np.testing.assert_allclose(p.pos_um, [POSE[0, :2] - 1.5 * U], atol=1e-12)  # float rounding
    np.testing.assert_array_equal(p.power_uw, [2.7])
    np.testing.assert_array_equal(p.owner, [0])


def test_stationary_is_the_same_place_at_0_3_uw():
    fwd, still = pattern_for(1), pattern_for(0)
    np.testing.assert_array_equal(still.pos_um, fwd.pos_um)
    np.testing.assert_array_equal(still.power_uw, [0.3])


def test_leading_cap_puts_the_spot_in_front():
    p = pattern_for(1, SpotConfig(cap_trails=False))
    np.testing.assert_allclose(p.pos_um, [POSE[0, :2] + 1.5 * U], atol=1e-12)  # float rounding


def sides(pattern):
    """(left spot power, right spot power) of a one-robot turn pattern, by the side the spot lies."""
    rel = pattern.pos_um - POSE[0, :2]
    lateral = rel @ L
    assert np.all(np.abs(np.abs(lateral) - 1.5) < 1e-12) and lateral[0] * lateral[1] < 0  # rounding
    np.testing.assert_allclose(rel @ U, [-1.5, -1.5], atol=1e-12)  # both on the trailing cap
    return pattern.power_uw[lateral > 0][0], pattern.power_uw[lateral < 0][0]


def test_turns_with_away_put_the_bright_spot_on_the_far_side():
    # "away": a brighter spot on the left turns right, so a left (CCW) turn is bright on the right
    assert sides(pattern_for(2)) == (1.1, 1.7)
    assert sides(pattern_for(3)) == (1.7, 1.1)


def test_turns_with_toward_mirror_the_powers():
    config = SpotConfig(bright_side_turns="toward")
    assert sides(pattern_for(2, config)) == (1.7, 1.1)
    assert sides(pattern_for(3, config)) == (1.1, 1.7)


def test_vectorised_over_robots_and_absent_robots_get_no_spots():
    poses = np.array([[0.0, 0.0, 0.0], [np.nan, np.nan, np.nan], [20.0, 30.0, -1.0], [5, 5, 2.0]])
    actions = np.array([2, 1, 1, 0])
    present = np.array([True, False, True, True])
    p = spot_pattern(poses, actions, present, SpotConfig())
    np.testing.assert_array_equal(p.owner, [0, 0, 2, 3])
    np.testing.assert_allclose(p.robot_power_uw(4), [2.8, 0.0, 2.7, 0.3], atol=1e-12)  # sums
    single = [pattern_for(a, pose=poses[i:i + 1]) for i, a in ((0, 2), (2, 1), (3, 0))]
    np.testing.assert_array_equal(p.pos_um, np.concatenate([s.pos_um for s in single]))


def test_nobody_present_is_the_laser_off():
    p = spot_pattern(np.zeros((3, 3)), np.zeros(3, np.int64), np.zeros(3, bool), SpotConfig())
    assert p.is_off and p.pos_um.shape == (0, 2)
    assert SpotPattern.empty().is_off


@pytest.mark.parametrize("kwargs, match", [
    (dict(forward_offset_um=(-1.0, 0.0)), "off the cap"),
    (dict(turn_offset_um=(1.5, 2.9)), "off the cap"),
    (dict(turn_offset_um=(1.5, -1.5)), "left-side"),
    (dict(turn_dim_uw=1.8), "brighter side"),
    (dict(stationary_power_uw=3.0), "below forward"),
    (dict(forward_power_uw=math.nan), "finite"),
    (dict(bright_side_turns="left"), "bright_side_turns"),
    (dict(forward_offset_um=(1.0,)), "two finite"),
])
def test_spot_config_rejects_bad_calibration(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpotConfig(**kwargs)


def test_spot_config_rejects_unknown_options():
    with pytest.raises(TypeError):
        SpotConfig(forward_power=2.7)


@pytest.mark.parametrize("poses, actions, present, match", [
    (np.zeros((2, 2)), [0, 0], [True, True], "shape"),
    (np.zeros((2, 3)), [0, 4], [True, True], "0..3"),
    (np.zeros((2, 3)), [0.0, 1.0], [True, True], "integers"),
    (np.zeros((2, 3)), [0, 1], [1, 1], "bool"),
    (np.array([[0, 0, 0], [np.nan, 0, 0]]), [0, 1], [True, True], "finite poses"),
])
def test_spot_pattern_rejects_bad_robots(poses, actions, present, match):
    with pytest.raises(ValueError, match=match):
        spot_pattern(poses, np.asarray(actions), np.asarray(present), SpotConfig())


def test_pattern_arrays_are_validated_and_read_only():
    with pytest.raises(ValueError, match="> 0"):
        SpotPattern(np.zeros((1, 2)), np.zeros(1))
    with pytest.raises(ValueError, match="disagree"):
        SpotPattern(np.zeros((2, 2)), np.ones(1))
    p = pattern_for(1)
    with pytest.raises(ValueError):
        p.power_uw[0] = 100.0


def test_clamp_per_spot_then_in_total():
    p = SpotPattern(np.zeros((3, 2)), np.array([9.0, 2.0, 1.0]), np.arange(3))
    clamped, changed = clamp_powers(p, PowerLimits(max_spot_uw=4.0, max_total_uw=100.0))
    assert changed
    np.testing.assert_array_equal(clamped.power_uw, [4.0, 2.0, 1.0])
    clamped, changed = clamp_powers(p, PowerLimits(max_spot_uw=4.0, max_total_uw=3.5))
    np.testing.assert_allclose(clamped.power_uw, [2.0, 1.0, 0.5])  # 7 uW scaled to 3.5
    assert clamped.total_power_uw == pytest.approx(3.5)
    same, changed = clamp_powers(pattern_for(1), PowerLimits())
    assert not changed and same.power_uw[0] == 2.7


def test_schedule_realises_the_paper_powers_exactly():
    poses = np.array([[0, 0, 0.0], [10, 0, 0.0], [20, 0, 0.0]])
    p = spot_pattern(poses, np.array([0, 1, 3]), np.ones(3, bool), SpotConfig())
    s = build_schedule(p, ScannerLimits())
    assert s.cycle_steps == 2000  # 20 ms at 100 kHz
    np.testing.assert_array_equal(s.dwell_steps, [3, 27, 17, 11])  # 0.1 uW per step at 200 uW peak
    np.testing.assert_allclose(s.power_uw, p.power_uw, rtol=1e-12)  # float rounding only
    np.testing.assert_allclose(s.dwell_s, [30e-6, 270e-6, 170e-6, 110e-6])
    assert s.duty == pytest.approx(58 / 2000)


def test_average_power_is_peak_times_share_of_cycle():
    device = ScannerLimits(peak_power_uw=50.0, cycle_s=0.01)  # 1000 steps, 0.05 uW per step
    s = build_schedule(SpotPattern(np.zeros((1, 2)), [2.7], [0]), device)
    assert s.dwell_steps[0] == 54
    assert s.power_uw[0] == pytest.approx(50.0 * 54 / 1000)


def test_schedule_refuses_what_the_device_cannot_do():
    many = SpotPattern(np.zeros((5, 2)), np.full(5, 1.0), np.arange(5))
    with pytest.raises(ValueError, match="at most 4"):
        build_schedule(many, ScannerLimits(max_spots_per_cycle=4))
    with pytest.raises(ValueError, match="peak power"):
        build_schedule(many, ScannerLimits(peak_power_uw=4.0))
    with pytest.raises(ValueError, match="shortest dwell"):
        build_schedule(SpotPattern(np.zeros((1, 2)), [0.04], [0]), ScannerLimits())
    with pytest.raises(ValueError, match="power_tolerance"):  # 0.3 uW at 0.25 uW resolution
        build_schedule(SpotPattern(np.zeros((1, 2)), [0.3], [0]), ScannerLimits(peak_power_uw=500.0))
    with pytest.raises(ValueError, match="shortest dwell"):
        build_schedule(SpotPattern(np.zeros((1, 2)), [0.2], [0]), ScannerLimits(min_dwell_steps=3))


def test_schedule_of_nothing_is_all_blank():
    s = build_schedule(SpotPattern.empty(), ScannerLimits())
    assert s.duty == 0.0 and s.dwell_steps.shape == (0,)


@pytest.mark.parametrize("kwargs", [dict(step_rate_hz=0.0), dict(min_dwell_steps=0),
                                    dict(max_spots_per_cycle=2.5), dict(cycle_s=1e-6)])
def test_scanner_limits_are_validated(kwargs):
    with pytest.raises(ValueError):
        ScannerLimits(**kwargs)
