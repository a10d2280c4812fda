"""The action loop: spots follow the tracked poses, the stop rule (forward and both turns, across
the +-pi wrap), lost and found robots, the boundary override (the simulator's rule, pinned
against SwarmEnv._arena_override) and intruders, and one action through the interlock."""

from __future__ import annotations

import logging
import math
import types

import numpy as np
import pytest

from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.control import NO_SPOTS, ActionLoop, ControlConfig, arena_override, run_action
from swarm_rl.rigs.drivers import MemoryDriver
from swarm_rl.rigs.safety import Interlock, InterlockConfig
from swarm_rl.rigs.spots import SpotConfig, spot_pattern

DT = 0.3  # tracking period, s
ONE = np.array([True])


def pose(x, y, theta):
    return np.array([[x, y, theta]], dtype=np.float64)


def test_spots_follow_the_robot_every_frame():
    loop = ActionLoop(1)
    p0 = loop.begin_action(np.array([1]), pose(0, 0, 0.3), ONE, 0.0)
    p1 = loop.update(pose(2.0, 1.0, 0.5), ONE, DT)
    np.testing.assert_allclose(p0.pos_um, spot_pattern(pose(0, 0, 0.3), [1], ONE, SpotConfig()).pos_um)
    np.testing.assert_allclose(p1.pos_um, spot_pattern(pose(2, 1, 0.5), [1], ONE, SpotConfig()).pos_um)
    assert p1.power_uw.tolist() == [2.7]


def test_forward_stops_after_6_um_from_its_start():
    loop = ActionLoop(1)
    theta = 0.3
    u = np.array([math.cos(theta), math.sin(theta)])
    loop.begin_action(np.array([1]), pose(5, -5, theta), ONE, 0.0)
    powers = []
    for k in range(1, 9):
        x, y = np.array([5, -5]) + k * 0.9 * u  # 0.9 um per frame
        powers.append(loop.update(pose(x, y, theta), ONE, k * DT).power_uw[0])
    # 6.3 um (frame 7) is the first at >= 6 um; 5.4 um (frame 6) is not yet
    assert powers == [2.7] * 6 + [0.3, 0.3]
    assert loop.stopped[0] and loop.applied[0] == 0
    # a robot pushed back to its start stays stopped for the rest of the action
    assert loop.update(pose(5, -5, theta), ONE, 9 * DT).power_uw[0] == 0.3


@pytest.mark.parametrize("action, sense", [(2, 1.0), (3, -1.0)])
def test_turns_stop_after_pi_over_5_the_commanded_way_across_the_wrap(action, sense):
    loop = ActionLoop(1)
    theta0 = 3.0 * sense  # the turn crosses +-pi
    loop.begin_action(np.array([action]), pose(0, 0, theta0), ONE, 0.0)
    n_spots = []
    for k in range(1, 9):
        theta = wrap(theta0 + sense * 0.1 * k)  # 0.1 rad per frame, tracked wrapped
        n_spots.append(loop.update(pose(0, 0, theta), ONE, k * DT).n_spots)
    # pi/5 = 0.628 rad: reached at frame 7 (0.7 rad)
    assert n_spots == [2] * 6 + [1, 1] and loop.stopped[0]


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_turning_the_wrong_way_does_not_stop_a_turn():
    loop = ActionLoop(1)
    loop.begin_action(np.array([2]), pose(0, 0, 0.0), ONE, 0.0)
    for k in range(1, 12):
        assert loop.update(pose(0, 0, -0.1 * k), ONE, k * DT).n_spots == 2  # left turn, drifts right
    assert not loop.stopped[0]


def test_lost_robots_get_no_spots_and_keep_their_action_when_found_again():
    loop = ActionLoop(2)
    poses = np.array([[0, 0, 0.0], [20, 0, 1.0]])
    both = np.array([True, True])
    loop.begin_action(np.array([1, 1]), poses, both, 0.0)
    p = loop.update(poses, np.array([True, False]), DT)
    assert p.owner.tolist() == [0] and loop.lost.tolist() == [False, True]
    assert loop.applied.tolist() == [1, NO_SPOTS]
    p = loop.update(poses, both, 2 * DT)  # one frame without its track: forward again
    assert p.owner.tolist() == [0, 1] and p.power_uw.tolist() == [2.7, 2.7]
    assert loop.applied.tolist() == [1, 1] and loop.lost[1] and not loop.found.any()


def test_a_robot_found_again_stops_by_its_distance_from_the_actions_start():
    loop = ActionLoop(1)
    loop.begin_action(np.array([1]), pose(0, 0, 0.0), ONE, 0.0)
    loop.update(pose(4.0, 0, 0.0), ONE, DT)
    loop.update(pose(np.nan, np.nan, np.nan), np.array([False]), 2 * DT)  # dropped: no spots
    assert loop.update(pose(5.5, 0, 0.0), ONE, 3 * DT).power_uw.tolist() == [2.7]  # 5.5 um < 6
    assert loop.update(pose(6.2, 0, 0.0), ONE, 4 * DT).power_uw.tolist() == [0.3] and loop.stopped[0]


def test_a_turn_found_again_counts_the_turn_made_while_lost():
    loop = ActionLoop(1)
    loop.begin_action(np.array([2]), pose(0, 0, 3.0), ONE, 0.0)  # left, across the +-pi wrap
    loop.update(pose(0, 0, 3.2 - 2 * math.pi), ONE, DT)
    loop.update(pose(0, 0, 0.0), np.array([False]), 2 * DT)
    assert loop.update(pose(0, 0, 3.5 - 2 * math.pi), ONE, 3 * DT).n_spots == 2  # 0.5 rad < pi/5
    assert loop.update(pose(0, 0, 3.65 - 2 * math.pi), ONE, 4 * DT).n_spots == 1  # 0.65 rad


def test_a_slot_given_to_a_new_robot_is_stationary_and_flagged():
    loop = ActionLoop(2)
    poses = np.array([[0, 0, 0.0], [20, 0, 1.0]])
    both = np.array([True, True])
    loop.begin_action(np.array([1, 1]), poses, both, 0.0)
    loop.update(poses, np.array([True, False]), DT)
    other = poses + [[0, 0, 0], [0, 30, 0]]  # another robot, 30 um away, took slot 1
    p = loop.update(other, both, 2 * DT, new=np.array([False, True]))
    assert p.power_uw.tolist() == [2.7, 0.3] and loop.found.tolist() == [False, True]
    assert loop.update(other, both, 3 * DT).power_uw.tolist() == [2.7, 0.3]
    with pytest.raises(ValueError, match="new must be"):
        loop.update(poses, both, 4 * DT, new=np.array([1, 0]))


def test_nan_poses_warn_and_count_as_lost(caplog):
    loop = ActionLoop(2)
    poses = np.array([[0, 0, 0.0], [20, 0, 1.0]])
    both = np.array([True, True])
    loop.begin_action(np.array([1, 2]), poses, both, 0.0)
    bad = poses.copy()
    bad[1, 2] = np.nan
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.control"):
        p = loop.update(bad, both, DT)
    assert p.owner.tolist() == [0] and loop.lost[1] and "non-finite" in caplog.text


def test_an_empty_frame_switches_every_spot_off_without_crashing():
    loop = ActionLoop(3)
    loop.begin_action(np.array([1, 1, 1]), np.zeros((3, 3)), np.ones(3, bool), 0.0)
    assert loop.update(np.full((3, 3), np.nan), np.zeros(3, bool), DT).is_off
    assert loop.lost.all()


def test_found_robots_are_stationary_and_flagged():
    loop = ActionLoop(2)
    poses = np.array([[0, 0, 0.0], [20, 0, 1.0]])
    loop.begin_action(np.array([1, 1]), poses, np.array([True, False]), 0.0)
    p = loop.update(poses, np.array([True, True]), DT)
    assert p.power_uw.tolist() == [2.7, 0.3]
    assert loop.found.tolist() == [False, True] and not loop.intruder.any()


def test_action_period_and_time_order():
    loop = ActionLoop(1, ControlConfig(action_period_s=1.0))
    loop.begin_action(np.array([0]), pose(0, 0, 0), ONE, 5.0)
    assert not loop.done(5.9) and loop.done(5.0 + 0.1 * 10)
    loop.update(pose(0, 0, 0), ONE, 5.3)
    with pytest.raises(ValueError, match="earlier"):
        loop.update(pose(0, 0, 0), ONE, 5.2)


# ---------------------------------------------------------------------------------- override
def test_robot_at_the_edge_is_turned_inward_then_driven_in_and_stays_flagged():
    loop = ActionLoop(1)  # field 600 x 700 um, margin 10: x beyond +-290 is in the margin
    p = loop.begin_action(np.array([1]), pose(295.0, 40.0, 0.0), ONE, 0.0)  # heading out
    assert loop.overridden[0] and loop.applied[0] in (2, 3) and p.n_spots == 2
    inward = math.atan2(-40.0, -295.0)
    loop.update(pose(294.0, 40.0, inward + 0.2), ONE, DT)
    assert loop.applied[0] == 1  # within pi/4 of the centre: forward
    loop.update(pose(280.0, 38.0, inward), ONE, 2 * DT)  # back inside the margin line
    assert loop.overridden[0] and loop.applied[0] == 1  # still steered and masked this action
    loop.begin_action(np.array([0]), pose(280.0, 38.0, inward), ONE, 10.0)
    assert not loop.overridden[0] and loop.applied[0] == 0  # the next action is the policy's


def test_override_happens_mid_action_and_uses_the_y_edge_and_the_centre():
    config = ControlConfig(field_centre_um=(100.0, -50.0))
    loop = ActionLoop(1, config)
    loop.begin_action(np.array([1]), pose(100.0, 280.0, math.pi / 2), ONE, 0.0)  # 330 from centre
    assert not loop.overridden[0]
    loop.update(pose(100.0, 291.0, math.pi / 2), ONE, DT)  # y - centre = 341 > 340
    assert loop.overridden[0] and loop.applied[0] in (2, 3)


def test_override_off_leaves_edge_robots_to_the_policy():
    loop = ActionLoop(1, ControlConfig(override=False))
    loop.begin_action(np.array([1]), pose(295.0, 0.0, 0.0), ONE, 0.0)
    assert not loop.overridden[0] and loop.applied[0] == 1


def test_particles_entering_from_outside_are_driven_out():
    loop = ActionLoop(3)
    poses = np.array([[0, 0, 0.0], [-298.0, 10.0, 0.5], [0.0, 100.0, 0.0]])
    loop.begin_action(np.array([0, 0, 0]), poses, np.array([True, False, False]), 0.0)
    loop.update(poses, np.array([True, True, True]), DT)
    assert loop.intruder.tolist() == [False, True, False]  # slot 2 appeared inside: found
    assert loop.overridden.tolist() == [False, True, False]
    # driven away from the centre: outward is ~pi from heading 0.5 -> a turn, then forward
    assert loop.applied[1] in (2, 3)
    poses[1, 2] = math.pi
    loop.update(poses, np.ones(3, bool), 2 * DT)
    assert loop.applied[1] == 1
    loop.update(poses, np.array([True, False, True]), 3 * DT)  # gone out of view
    assert not loop.intruder[1]


def test_robots_in_the_margin_at_the_first_frame_are_robots_not_intruders():
    loop = ActionLoop(1)
    loop.begin_action(np.array([1]), pose(-295.0, 0.0, 0.0), ONE, 0.0)
    assert not loop.intruder[0] and loop.overridden[0] and loop.applied[0] == 1  # inward = +x


def test_the_rig_rule_is_the_simulators_rule():
    from swarm_rl.envs.env import SwarmEnv
    from swarm_rl.envs.tasks import RotationConfig

    rng = np.random.default_rng(1)
    robots = np.concatenate([rng.uniform(-330, 330, (4, 50, 2)), rng.uniform(-4, 4, (4, 50, 1))], -1)
    actions = rng.integers(0, 4, (4, 50))
    cfg = RotationConfig(n_agents=50, arena=True)
    sim = SwarmEnv._arena_override(types.SimpleNamespace(config=cfg, _robots=robots), actions)
    rig = arena_override(robots, actions, size_um=cfg.arena_size_um, margin_um=cfg.arena_margin_um,
                         heading_tol_rad=cfg.arena_heading_tol_rad)
    assert sim[1].any() and not sim[1].all()  # both cases occur
    np.testing.assert_array_equal(rig[0], sim[0])
    np.testing.assert_array_equal(rig[1], sim[1])
    defaults = ControlConfig()
    assert (defaults.field_size_um, defaults.margin_um, defaults.heading_tol_rad) == (
        cfg.arena_size_um, cfg.arena_margin_um, cfg.arena_heading_tol_rad)


# ---------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs", [dict(action_period_s=0.0), dict(margin_um=-1.0),
                                    dict(field_size_um=(10.0, 700.0)), dict(heading_tol_rad=4.0),
                                    dict(field_centre_um=(0.0,)), dict(stop_angle_rad=math.nan)])
def test_control_config_is_validated(kwargs):
    with pytest.raises(ValueError):
        ControlConfig(**kwargs)


def test_bad_frames_are_errors():
    loop = ActionLoop(2)
    with pytest.raises(RuntimeError, match="before begin_action"):
        loop.update(np.zeros((2, 3)), np.ones(2, bool), 0.0)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        loop.begin_action(np.zeros(2, np.int64), np.zeros((3, 3)), np.ones(2, bool), 0.0)
    with pytest.raises(ValueError, match="bool"):
        loop.begin_action(np.zeros(2, np.int64), np.zeros((2, 3)), np.ones(2), 0.0)
    with pytest.raises(ValueError, match="0..3"):
        loop.begin_action(np.array([0, 7]), np.zeros((2, 3)), np.ones(2, bool), 0.0)
    with pytest.raises(ValueError, match="finite"):
        loop.begin_action(np.zeros(2, np.int64), np.zeros((2, 3)), np.ones(2, bool), math.nan)


# ---------------------------------------------------------------------------------- one action
def scripted_frames(clock, n_frames, speed_um_per_frame=0.5, fail_at=None):
    """Frames of one robot moving along +x, stamped on the virtual clock (advanced per frame)."""
    for k in range(n_frames):
        if k == fail_at:
            raise OSError("tracker crashed")
        yield clock.now_s(), pose(k * speed_um_per_frame, 0.0, 0.0), ONE
        clock.advance(DT)


def make_rig():
    clock = VirtualClock()
    driver = MemoryDriver(clock)
    lock = Interlock(driver, clock, InterlockConfig(tracking_period_s=DT, handle_signals=False))
    return clock, driver, lock


def test_run_action_sends_a_pattern_per_frame_until_the_period_ends():
    clock, driver, lock = make_rig()
    loop = ActionLoop(1, ControlConfig(action_period_s=3.0))
    with lock:
        n = run_action(loop, lock, scripted_frames(clock, 100), np.array([1]))
        assert n == 11  # frames at 0, 0.3, ..., 3.0 s
        assert driver.n_sends == 10 and driver.sent_at_s == pytest.approx(2.7)
        assert driver.last_pattern.power_uw.tolist() == [2.7]  # 4.5 um moved: not stopped yet
    assert driver.last_pattern.is_off


def test_run_action_tracking_failure_switches_off():
    clock, driver, lock = make_rig()
    with pytest.raises(OSError, match="tracker"):
        with lock:
            run_action(ActionLoop(1), lock, scripted_frames(clock, 100, fail_at=4), np.array([1]))
    assert driver.n_sends == 4 and driver.last_pattern.is_off


def test_run_action_frame_source_ending_early_switches_off():
    clock, driver, lock = make_rig()
    with pytest.raises(RuntimeError, match="ended"):
        with lock:
            run_action(ActionLoop(1), lock, scripted_frames(clock, 5), np.array([1]))
    assert driver.last_pattern.is_off


def test_run_action_frames_stop_coming_trips_the_watchdog():
    from swarm_rl.rigs.safety import WatchdogTimeout
    clock, driver, lock = make_rig()

    def stale_frames():
        yield from scripted_frames(clock, 3)
        while True:  # the camera repeats an old time stamp: no new frame
            clock.advance(DT)
            yield 0.6, pose(0, 0, 0), ONE  # the last frame's stamp

    with pytest.raises(WatchdogTimeout):
        with lock:
            run_action(ActionLoop(1), lock, stale_frames(), np.array([1]))
    assert driver.last_pattern.is_off


def test_run_action_over_the_stream_to_the_scanner_and_recorded(tmp_path):
    from swarm_rl.rigs.drivers import RecordingDriver, StreamDriver, replay
    from swarm_rl.rigs.scanner_stub import ScannerServer

    clock = VirtualClock()
    with ScannerServer(lifetime_s=20.0) as server:
        stream = StreamDriver(clock, server.address[1], ack_timeout_s=0.5)  # 0.5 s: loaded machine
        driver = RecordingDriver(tmp_path / "laser.jsonl", clock, inner=stream)
        with Interlock(driver, clock, InterlockConfig(tracking_period_s=DT, handle_signals=False)) as lock:
            run_action(ActionLoop(1, ControlConfig(action_period_s=1.5)), lock,
                       scripted_frames(clock, 100), np.array([1]))
            assert server.laser_on and len(server.spots) == 1
        assert not server.laser_on and driver.last_pattern.is_off
        driver.close()
        assert server.wait_for(lambda s: s.connections_served == 1)
    sent = [e[0] for e in server.events if e[2] == "OK"]
    assert sent == ["HELLO", "OFF"] + ["PATTERN"] * 5 + ["OFF", "OFF", "BYE"]
    events = [e.event for e in replay(tmp_path / "laser.jsonl")]
    assert events == ["off"] + ["pattern"] * 5 + ["off", "close"]
