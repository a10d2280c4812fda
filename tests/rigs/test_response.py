"""The emulator's spot model: the nominal patterns give the experiment preset's per-action motion,
and misplaced, mirrored or too bright spots steer wrongly, as on the real rig."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from swarm_rl.envs.physics import PhysicsParams
from swarm_rl.rigs.response import SpotResponse, SpotResponseConfig
from swarm_rl.rigs.spots import SpotConfig, SpotPattern, spot_pattern

EXP = PhysicsParams.experiment()
POSE = np.array([[12.0, -7.0, 0.7]])  # off every symmetry axis
ONE = np.array([True])
TOL = 1e-12  # the calibration is exact up to float rounding


def drive(action, spots=SpotConfig(), model=None, pose=POSE):
    model = model or SpotResponse(spots)
    d = model.respond(pose, ONE, spot_pattern(pose, np.array([action]), ONE, spots))
    return d.speed_um_s[0], d.turn_rate_rad_s[0]


@pytest.mark.parametrize("spots", [SpotConfig(), SpotConfig(cap_trails=False),
                                   SpotConfig(bright_side_turns="toward")])
def test_nominal_patterns_give_the_experiment_presets_motion(spots):
    model = SpotResponse(spots)
    np.testing.assert_allclose(drive(0, spots, model), (0.0, 0.0), atol=TOL)
    np.testing.assert_allclose(drive(1, spots, model), (EXP.v_forward_um_s, 0.0), atol=TOL)
    np.testing.assert_allclose(drive(2, spots, model), (EXP.v_turn_um_s, EXP.omega_turn_rad_s), atol=TOL)
    np.testing.assert_allclose(drive(3, spots, model), (EXP.v_turn_um_s, -EXP.omega_turn_rad_s), atol=TOL)


def test_the_threshold_lies_between_the_stationary_and_the_dim_spot():
    model = SpotResponse()
    assert 0.3 < model.threshold_uw < 1.1


def test_a_spot_off_the_cap_barely_propels():
    model = SpotResponse()
    theta = POSE[0, 2]
    u = np.array([math.cos(theta), math.sin(theta)])
    wrong_side = SpotPattern(POSE[:, :2] + 1.5 * u, [2.7], [0])  # in front: the bare silica
    missed = SpotPattern(POSE[:, :2] + np.array([[5.0, 4.0]]), [2.7], [0])  # beside the robot
    for pattern in (wrong_side, missed):
        d = model.respond(POSE, ONE, pattern)
        assert d.speed_um_s[0] < 0.05 * EXP.v_forward_um_s  # "little propulsion": under 5 %


def test_mirrored_turn_spots_turn_the_other_way():
    # the lab's sign is "away"; a rig mis-configured as "toward" swaps the bright side
    truth = SpotResponse(SpotConfig(bright_side_turns="away"))
    wrong = SpotConfig(bright_side_turns="toward")
    pattern = spot_pattern(POSE, np.array([2]), ONE, wrong)  # meant as a left turn
    assert truth.respond(POSE, ONE, pattern).turn_rate_rad_s[0] == pytest.approx(-EXP.omega_turn_rad_s)


def test_a_mis_signed_heading_steers_to_the_wrong_side():
    # a y-down heading (theta negated) used for the spots: they land on the cap's flank
    model = SpotResponse()
    flipped = POSE * np.array([1, 1, -1])
    fwd = model.respond(POSE, ONE, spot_pattern(flipped, np.array([1]), ONE, SpotConfig()))
    left = model.respond(POSE, ONE, spot_pattern(flipped, np.array([2]), ONE, SpotConfig()))
    assert fwd.speed_um_s[0] < 0.7 * EXP.v_forward_um_s  # slower ...
    assert abs(fwd.turn_rate_rad_s[0]) > EXP.omega_turn_rad_s  # ... and veering harder than a turn
    assert left.turn_rate_rad_s[0] < 0  # a left turn goes right


def test_too_much_power_saturates():
    model = SpotResponse()
    speeds = [model.respond(POSE, ONE, spot_pattern(POSE, np.array([1]), ONE, SpotConfig(
        forward_power_uw=p))).speed_um_s[0] for p in (2.7, 5.0, 10.0, 50.0)]
    assert speeds[0] < speeds[1] and speeds[2] == speeds[3]
    assert speeds[3] == pytest.approx(model.gain_speed * (4.0 - model.threshold_uw))


def test_spots_act_by_position_not_by_owner_and_vectorise():
    model = SpotResponse()
    rng = np.random.default_rng(3)
    poses = np.column_stack([np.arange(6) * 20.0, rng.uniform(-5, 5, 6), rng.uniform(-3, 3, 6)])
    actions = rng.integers(0, 4, 6)
    present = np.array([True, True, False, True, True, True])
    pattern = spot_pattern(poses, actions, present, SpotConfig())
    both = model.respond(poses, present, pattern)
    for i in range(6):
        one = model.respond(poses[i:i + 1], present[i:i + 1], pattern)
        assert one.speed_um_s[0] == pytest.approx(both.speed_um_s[i], abs=TOL)
    assert both.speed_um_s[2] == 0.0 and both.absorbed_uw[2] == 0.0
    # robot 1's spot lands on robot 0 when robot 0 sits where robot 1 is
    stray = SpotPattern(pattern.pos_um[pattern.owner == 1], pattern.power_uw[pattern.owner == 1],
                        np.full((pattern.owner == 1).sum(), 1))
    assert model.respond(poses[1:2], ONE, stray).absorbed_uw[0] > 0.5
    assert model.respond(poses[:1], ONE, stray).absorbed_uw[0] == pytest.approx(0.0, abs=1e-12)


def test_calibration_refuses_impossible_targets():
    fast_turns = types.SimpleNamespace(v_forward_um_s=1.0, v_turn_um_s=2.5, omega_turn_rad_s=0.16)
    with pytest.raises(ValueError, match="twice the forward"):
        SpotResponse(physics=fast_turns)
    slow_turns = types.SimpleNamespace(v_forward_um_s=1.0, v_turn_um_s=0.1, omega_turn_rad_s=0.16)
    with pytest.raises(ValueError, match="threshold"):
        SpotResponse(physics=slow_turns)  # threshold above the dim spot
    with pytest.raises(ValueError, match="saturation"):
        SpotResponse(config=SpotResponseConfig(saturation_uw=2.0))
    with pytest.raises(ValueError, match="spot_width_um"):
        SpotResponseConfig(spot_width_um=0.0)


def test_bad_input_is_refused():
    model = SpotResponse()
    with pytest.raises(ValueError, match="shape"):
        model.respond(np.zeros((2, 2)), np.ones(2, bool), SpotPattern.empty())
    with pytest.raises(ValueError, match="finite"):
        model.respond(np.full((1, 3), np.nan), ONE, SpotPattern.empty())
    with pytest.raises(TypeError, match="SpotPattern"):
        model.respond(POSE, ONE, [])


def test_the_reach_cut_changes_nothing_against_all_pairs():
    model = SpotResponse()
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(-12, 12, (8, 2)), rng.uniform(-3, 3, 8)])  # crowded
    pattern = spot_pattern(poses, rng.integers(0, 4, 8), np.ones(8, bool), SpotConfig())
    got = model.respond(poses, np.ones(8, bool), pattern)
    # every robot-spot pair, straight from the module docstring's formula
    heading = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
    left = np.stack([-heading[:, 1], heading[:, 0]], -1)
    rel = pattern.pos_um[None] - poses[:, None, :2]
    along, lat = (rel * -heading[:, None]).sum(-1), (rel * left[:, None]).sum(-1)
    d = np.clip(model.cap_share(along, lat) * pattern.power_uw - model.threshold_uw, 0,
                4.0 - model.threshold_uw)
    np.testing.assert_allclose(got.speed_um_s, model.gain_speed * d.sum(1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got.turn_rate_rad_s, -model.gain_turn * (d * lat).sum(1) / 3.0,
                               rtol=1e-12, atol=1e-15)  # float rounding only
