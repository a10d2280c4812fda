"""Spot patterns per action (geometry on a pose off every symmetry axis, both turn senses, both
cap conventions), the safety clamp and the scan schedule (dwell and amplitude per spot): the
paper's 200-robot swarms realised with the defaults, and the patterns beyond the device refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.rigs.spots import (PowerLimits, ScannerLimits, ScanSchedule, SpotConfig, SpotPattern,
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
    # the whole steps each needs at full amplitude (0.5 uW a step at 1000 uW peak: 0.6, 5.4, 3.4,
    # 2.2 rounded up), then the 1986 spare steps shared in proportion to 0.3 : 2.7 : 1.7 : 1.1
    np.testing.assert_array_equal(s.dwell_steps, [1 + 102, 6 + 924, 4 + 582, 3 + 376])
    np.testing.assert_allclose(s.power_uw, p.power_uw, rtol=1e-15)  # float64: an ulp at most
    np.testing.assert_allclose(s.amplitude, 5.8 / 1000, rtol=1e-2)  # equal but for whole steps
    assert_wire_precision(s, p)
    np.testing.assert_allclose(s.dwell_s, s.dwell_steps * 10e-6)
    assert s.duty == pytest.approx(1998 / 2000)
    assert s.power_fraction == pytest.approx(5.8 / 1000)


def assert_wire_precision(schedule, pattern):
    """The float32 amplitude the wire carries realises every power to float32 precision."""
    a32 = schedule.amplitude.astype(np.float32).astype(np.float64)
    on_wire = schedule.peak_power_uw * a32 * schedule.dwell_steps / schedule.cycle_steps
    np.testing.assert_allclose(on_wire, pattern.power_uw, rtol=2.0 ** -24 + 1e-15)  # f32 rounding
    assert (a32 > 0).all() and (a32 <= 1).all()


def test_average_power_is_peak_times_amplitude_times_share_of_cycle():
    device = ScannerLimits(peak_power_uw=50.0, cycle_s=0.01)  # 1000 steps
    s = build_schedule(SpotPattern(np.zeros((1, 2)), [2.7], [0]), device)
    assert s.dwell_steps[0] == 1000  # a lone spot holds the beam the whole cycle
    assert s.amplitude[0] == pytest.approx(2.7 / 50.0, rel=1e-15)  # float64 rounding
    assert s.power_uw[0] == 50.0 * s.amplitude[0] * 1000 / 1000 == pytest.approx(2.7, rel=1e-15)


def paper_swarm(actions, n=200, seed=0):
    """n robots spread over the 600 x 700 um field of view, with the given actions (n,)."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(0, 600, n), rng.uniform(0, 700, n), rng.uniform(-3, 3, n)])
    return spot_pattern(poses, np.asarray(actions), np.ones(n, bool), SpotConfig())


SWARMS = {
    "all forward": np.ones(200, np.int64),  # 200 spots, 540 uW
    "all stationary": np.zeros(200, np.int64),  # 200 spots, 60 uW
    "mixed with turns": np.random.default_rng(1).integers(0, 4, 200),  # ~300 spots
    "all turning": np.tile([2, 3], 100),  # 400 spots, 560 uW: the most the paper's powers need
}


@pytest.mark.parametrize("name", sorted(SWARMS))
def test_the_papers_200_robots_are_realised_with_the_defaults(name):
    p = paper_swarm(SWARMS[name])
    device = ScannerLimits()
    clamped, changed = clamp_powers(p, PowerLimits())
    assert not changed  # the default safety limits let the paper's swarm through
    s = build_schedule(p, device)
    np.testing.assert_allclose(s.power_uw, p.power_uw, rtol=1e-15)  # float64: an ulp at most
    assert_wire_precision(s, p)
    assert s.dwell_steps.sum() <= s.cycle_steps and (s.dwell_steps >= 1).all()
    assert (s.amplitude > 0).all() and (s.amplitude <= 1).all()
    # the spare steps went to the spots: the beam is blanked for less than one step per spot
    assert s.cycle_steps - s.dwell_steps.sum() < p.n_spots
    np.testing.assert_allclose(p.robot_power_uw(200), SpotConfig().table()[1].sum(1)[SWARMS[name]],
                               rtol=1e-12)  # spot sums per robot: float rounding


def test_a_90_robot_multi_rod_demo_fits_and_the_peak_power_is_the_only_ceiling():
    # 90 robots (forward and turns, 247.5 uW) exceed the old default peak power of 200 uW, and a
    # higher peak power made dwell-only steps too coarse for 0.3 uW (0.5 uW a step at 1000 uW);
    # with amplitude control they are realised exactly at 300 uW and at the default 1000 uW
    actions = np.array([1] * 45 + [2] * 45)
    p = paper_swarm(actions, n=90)
    assert p.total_power_uw == pytest.approx(45 * 2.7 + 45 * 2.8)
    s = build_schedule(p, ScannerLimits(peak_power_uw=300.0))
    np.testing.assert_allclose(s.power_uw, p.power_uw, rtol=1e-15)  # float64: an ulp at most
    s = build_schedule(p, ScannerLimits())  # the default 1000 uW
    np.testing.assert_allclose(s.power_uw, p.power_uw, rtol=1e-15)  # float64: an ulp at most
    with pytest.raises(ValueError, match=r"247\.5 uW in total, more than the peak power"):
        build_schedule(p, ScannerLimits(peak_power_uw=200.0))  # beyond any dwell and amplitude
    # just above the total, whole steps do not fit: each spot needs ceil(p x 2000 / 251) steps
    with pytest.raises(ValueError, match="2025 whole dwell steps.*peak_power_uw = 251.0"):
        build_schedule(p, ScannerLimits(peak_power_uw=251.0))


def test_a_full_cycle_at_full_amplitude_is_the_ceiling():
    device = ScannerLimits(peak_power_uw=10.0, cycle_s=0.001)  # 100 steps, 0.1 uW each at amplitude 1
    exact = SpotPattern(np.zeros((4, 2)), [2.5, 2.5, 2.5, 2.5], np.arange(4))  # 10 uW: all of it
    s = build_schedule(exact, device)
    np.testing.assert_array_equal(s.dwell_steps, [25, 25, 25, 25])
    np.testing.assert_array_equal(s.amplitude, 1.0)
    with pytest.raises(ValueError, match=r"10\.4 uW in total.*peak_power_uw = 10\.0"):
        build_schedule(exact.with_powers([2.6, 2.6, 2.6, 2.6]), device)
    # under the peak power in total, but whole steps at amplitude 1 do not fit: 34 + 34 + 33 > 100
    with pytest.raises(ValueError, match="101 whole dwell steps.*100 steps of a cycle"):
        build_schedule(SpotPattern(np.zeros((3, 2)), [3.34, 3.34, 3.3], np.arange(3)), device)


def test_schedule_refuses_what_the_device_cannot_do():
    many = SpotPattern(np.zeros((5, 2)), np.full(5, 1.0), np.arange(5))
    with pytest.raises(ValueError, match="at most 4 per cycle"):
        build_schedule(many, ScannerLimits(max_spots_per_cycle=4))
    with pytest.raises(ValueError, match="peak_power_uw = 4.0"):
        build_schedule(many, ScannerLimits(peak_power_uw=4.0))
    with pytest.raises(ValueError, match="min_dwell_steps = 500 .* holds at most 4"):
        build_schedule(many, ScannerLimits(min_dwell_steps=500))  # 2000 steps
    # beyond the defaults: 201 robots of 2.7 uW exceed nothing, 371 exceed the 1000 uW peak power
    build_schedule(paper_swarm(np.ones(201, np.int64), n=201), ScannerLimits())
    with pytest.raises(ValueError, match="1002 uW in total, more than the peak power"):
        build_schedule(paper_swarm(np.ones(371, np.int64), n=371), ScannerLimits())
    with pytest.raises(ValueError, match="at most 1024 per cycle"):
        build_schedule(SpotPattern(np.zeros((1025, 2)), np.full(1025, 0.3), np.arange(1025)),
                       ScannerLimits())


def test_amplitude_bits_quantise_within_the_tolerance():
    device = ScannerLimits(amplitude_bits=14)
    lone = SpotPattern(np.zeros((1, 2)), [0.3], [0])  # amplitude 3e-4 over the whole cycle
    s = build_schedule(lone, device)
    level = s.amplitude[0] * (2 ** 14 - 1)
    assert level == pytest.approx(round(level), abs=1e-9)  # a whole level
    assert s.power_uw[0] == pytest.approx(0.3, rel=1e-4)  # the dwell picked to fit the level
    on_wire = np.float32(s.amplitude[0]) * (2 ** 14 - 1)
    assert round(float(on_wire)) == round(level)  # the float32 names the same level
    coarse = build_schedule(lone, ScannerLimits(amplitude_bits=8))
    # 0.3 uW = 1000 uW x (1 / 255) x 153 / 2000: one level, a shorter dwell
    assert coarse.dwell_steps[0] == 153 and coarse.amplitude[0] == 1 / 255
    assert coarse.power_uw[0] == pytest.approx(0.3, rel=1e-12)  # float rounding
    with pytest.raises(ValueError, match="power_tolerance"):  # on/off only: 0.5 uW steps
        build_schedule(lone, ScannerLimits(amplitude_bits=1))
    with pytest.raises(ValueError, match="smallest nonzero amplitude"):  # < 1/2 level x 1 step
        build_schedule(SpotPattern(np.zeros((1, 2)), [0.0009], [0]), ScannerLimits(amplitude_bits=8))
    swarm = paper_swarm(SWARMS["mixed with turns"])
    fine = build_schedule(swarm, device)  # amplitudes ~0.5: levels of 1/16383 barely matter
    assert fine.dwell_steps.sum() <= fine.cycle_steps
    np.testing.assert_allclose(fine.power_uw, swarm.power_uw, rtol=1e-4)  # ~half a level at ~0.5


def test_realised_powers_give_the_same_schedule_again():
    # a replayed log or a re-sent realised pattern must not move a dwell step
    device = ScannerLimits()
    for name in sorted(SWARMS):
        p = paper_swarm(SWARMS[name])
        s = build_schedule(p, device)
        again = build_schedule(p.with_powers(s.power_uw), device)
        np.testing.assert_array_equal(again.dwell_steps, s.dwell_steps)
        np.testing.assert_array_equal(again.amplitude, s.amplitude)


def test_schedule_of_nothing_is_all_blank():
    s = build_schedule(SpotPattern.empty(), ScannerLimits())
    assert s.duty == 0.0 and s.dwell_steps.shape == (0,) and s.amplitude.shape == (0,)


def test_schedule_arrays_are_validated():
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        ScanSchedule(np.array([10]), 2000, 1e5, 1000.0, np.array([1.5]))
    with pytest.raises(ValueError, match="two"):
        ScanSchedule(np.array([10, 10]), 2000, 1e5, 1000.0, np.array([0.5]))
    legacy = ScanSchedule(np.array([27]), 2000, 1e5, 200.0)  # no amplitude: full amplitude
    assert legacy.power_uw[0] == pytest.approx(2.7)


@pytest.mark.parametrize("kwargs", [dict(step_rate_hz=0.0), dict(min_dwell_steps=0),
                                    dict(max_spots_per_cycle=2.5), dict(cycle_s=1e-6),
                                    dict(amplitude_bits=0), dict(amplitude_bits=14.0),
                                    dict(amplitude_bits=17),
                                    dict(peak_power_uw=math.inf)])
def test_scanner_limits_are_validated(kwargs):
    with pytest.raises(ValueError):
        ScannerLimits(**kwargs)
