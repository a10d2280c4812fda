"""Multi-rod demo logic: team assignment and re-checks, the sense rule's hysteresis, the loop's
clean stop on Ctrl-C and on errors (backend closed, recording kept), rods.csv's columns."""

import csv
import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from swarm_rl.mirror import MirroredPolicy, ObservationLayout
from swarm_rl.multirod import (CSV_COLUMNS, DemoState, MultiRodPilot, RodLog, SenseConfig,
                               SenseController, TeamAssigner, TeamConfig, rod_segment_distance,
                               rod_turn, run_demo)

RODS = np.array([[0.0, 0.0, math.pi / 2], [200.0, 0.0, math.pi / 2]])  # two vertical rods


def test_rod_segment_distance_is_the_distance_to_the_axis_segment():
    robots = np.array([[10.0, 0.0, 0.0], [0.0, 60.0, 0.0], [190.0, -48.0, 1.0]])
    d = rod_segment_distance(robots, RODS, 96.0)
    np.testing.assert_allclose(d[:, 0], [10.0, 12.0, math.hypot(190.0, 0.0)])  # beside, past the end
    np.testing.assert_allclose(d[2, 1], 10.0)


def test_nearest_assignment_puts_each_robot_on_its_nearest_rod():
    robots = np.array([[-20.0, 5.0, 0.0], [30.0, -40.0, 2.0], [170.0, 0.0, 0.0], [260.0, 50.0, 0.0]])
    teams = TeamAssigner(TeamConfig(), 96.0)
    np.testing.assert_array_equal(teams.start(robots, RODS), [0, 0, 1, 1])


def test_explicit_assignment_is_taken_as_given_and_checked():
    robots = np.array([[-20.0, 5.0, 0.0], [170.0, 0.0, 0.0]])
    teams = TeamAssigner(TeamConfig(assign="explicit", explicit=(1, 0), recheck_every=0), 96.0)
    np.testing.assert_array_equal(teams.start(robots, RODS), [1, 0])  # against the geometry
    team, moved = teams.update(robots, RODS, np.ones(2, bool), 1)
    np.testing.assert_array_equal(team, [1, 0])  # recheck_every=0: never re-checked
    assert not moved.any()
    with pytest.raises(ValueError, match="3 entries but the backend has 2 robots"):
        TeamAssigner(TeamConfig(assign="explicit", explicit=(0, 1, 1)), 96.0).start(robots, RODS)
    with pytest.raises(ValueError, match="rod 2"):
        TeamAssigner(TeamConfig(assign="explicit", explicit=(0, 2)), 96.0).start(robots, RODS)
    with pytest.raises(ValueError, match="needs explicit"):
        TeamConfig(assign="explicit")
    with pytest.raises(ValueError, match="assign"):
        TeamConfig(assign="closest")


def test_recheck_moves_a_robot_that_wandered_to_another_rod_with_a_margin():
    robots = np.array([[-20.0, 5.0, 0.0], [20.0, 0.0, 0.0], [180.0, 0.0, 0.0]])
    teams = TeamAssigner(TeamConfig(recheck_every=2, switch_margin_um=10.0), 96.0)
    teams.start(robots, RODS)
    present = np.ones(3, bool)
    robots[1, 0] = 104.0  # 104 um from rod 0, 96 from rod 1: nearer, but within the margin
    team, moved = teams.update(robots, RODS, present, 2)
    np.testing.assert_array_equal(team, [0, 0, 1])
    robots[1, 0] = 150.0  # now 50 um nearer rod 1
    team, moved = teams.update(robots, RODS, present, 3)  # not a re-check action (every 2)
    np.testing.assert_array_equal(team, [0, 0, 1])
    team, moved = teams.update(robots, RODS, present, 4)
    np.testing.assert_array_equal(team, [0, 1, 1])
    np.testing.assert_array_equal(moved, [False, True, False])
    robots[0, 0] = 190.0
    team, _ = teams.update(robots, RODS, np.array([False, True, True]), 6)  # absent: keeps its team
    assert team[0] == 0


def test_sense_rule_commits_then_switches_after_settling_and_a_fresh_window():
    senses = SenseController(SenseConfig(window=3, settle=2, threshold_rad=0.05), [1, -1])
    assert not senses.mirrored.any()
    # rod 0 turns with its command, rod 1 (commanded CW) turns CCW: 0.03 rad per action
    flags = [senses.update([0.03, 0.03])[1] for _ in range(11)]
    # switch once the window is full (3 x 0.03 > 0.05 wrong), then 2 actions skipped and a
    # fresh window of 3 before the next switch: actions 3, 8, 13, ...
    assert flags == [False, False, True, True, True, True, True, False, False, False, False]
    np.testing.assert_array_equal(senses.switches, [0, 2])
    # rotation in the commanded sense never switches
    for _ in range(10):
        senses.update([0.03, -0.03])
    np.testing.assert_array_equal(senses.switches, [0, 2])
    # inside the dead band: no switch however long
    for _ in range(10):
        senses.update([-0.01, 0.01])
    np.testing.assert_array_equal(senses.switches, [0, 2])


def test_sense_prior_starts_teams_commanded_against_it_mirrored():
    np.testing.assert_array_equal(SenseController(SenseConfig(prior=1), [1, -1, 1]).mirrored,
                                  [False, True, False])
    np.testing.assert_array_equal(SenseController(SenseConfig(prior=-1), [1, -1]).mirrored, [True, False])
    with pytest.raises(ValueError, match="\\+1 \\(CCW\\) or -1"):
        SenseController(SenseConfig(), [1, 0])
    with pytest.raises(ValueError, match="window"):
        SenseConfig(window=0)
    with pytest.raises(ValueError, match="settle"):
        SenseConfig(settle=-1)


def test_rod_turn_unwraps_across_the_rods_half_turn_symmetry():
    before = np.array([[0, 0, math.pi / 2 - 0.01], [0, 0, 0.3]])
    after = np.array([[0, 0, -math.pi / 2 + 0.01], [0, 0, 0.28]])  # a tracker's angle mod pi
    np.testing.assert_allclose(rod_turn(before, after), [0.02, -0.02], atol=1e-12)  # float64 rounding


class _TurningBackend:
    """Rod r turns by spin[r] * (fraction of its team turning left - turning right) per action."""

    rod_length_um = 96.0

    def __init__(self, n_per_rod=4, spin=(0.1, 0.1), interrupt_at=None, fail_at=None):
        self.spin = np.asarray(spin)
        rods = np.array([[200.0 * r, 0.0, math.pi / 2] for r in range(len(spin))])
        robots = np.concatenate([[[200.0 * r + 10.0 * (1 + i), 0.0, math.pi] for i in range(n_per_rod)]
                                 for r in range(len(spin))])
        self.start = DemoState(robots, rods, np.ones(len(robots), bool), 0.0)
        self.interrupt_at, self.fail_at = interrupt_at, fail_at
        self.steps, self.closed = 0, False

    def reset(self):
        self.state = self.start
        return self.state

    def step(self, actions):
        if self.steps == self.interrupt_at:
            raise KeyboardInterrupt
        if self.steps == self.fail_at:
            raise RuntimeError("tracking lost")
        team = (self.state.robots[:, 0] // 100).astype(int) // 2
        rods = self.state.rods.copy()
        for r in range(len(rods)):
            a = actions[team == r]
            rods[r, 2] += self.spin[r] * ((a == 2).mean() - (a == 3).mean())
        self.steps += 1
        self.state = DemoState(self.state.robots, rods, self.state.present, 10.0 * self.steps)
        return self.state

    def close(self):
        self.closed = True


def _always_left_pilot(commanded, window=2):
    """A 'policy' that always turns left (CCW): its mirror image always turns right."""
    net = torch.nn.Linear(10, 4)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.tensor([0.0, 0.0, 10.0, 0.0]))
    class Argmax(torch.nn.Module):  # logits -> action, as a deterministic actor would
        def forward(self, logits):
            return logits.argmax(-1)

    policy = TensorDictModule(torch.nn.Sequential(net, Argmax()), in_keys=[("agents", "observation")],
                              out_keys=[("agents", "action")])
    observe = lambda robots, rods, present, team: np.zeros((len(robots), 10), np.float32)  # noqa: E731
    return MultiRodPilot(MirroredPolicy(policy, ObservationLayout(cones=5, blocks=2)), observe,
                         TeamAssigner(TeamConfig(), 96.0),
                         SenseController(SenseConfig(window=window, settle=0, threshold_rad=0.05),
                                         commanded))


def test_run_demo_mirrors_the_team_commanded_against_the_policy(tmp_path):
    backend = _TurningBackend()
    result = run_demo(backend, _always_left_pilot([1, -1]), 10, [RodLog(tmp_path)])
    assert backend.closed and not result.interrupted and result.actions == 10
    a, b = result.rods
    # rod 1 turns CCW for 2 actions (the window), then its team mirrors and it turns CW
    assert a.turned_rad == pytest.approx(1.0) and b.turned_rad == pytest.approx(-0.6)  # 10 x 0.1; 2 up 8 down
    assert (a.switches, b.switches) == (0, 1) and a.in_commanded_sense and b.in_commanded_sense
    assert a.mean_abs_omega == pytest.approx(0.1) and a.team_size == 4
    rows = list(csv.reader(open(tmp_path / "rods.csv")))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 1 + 11 * 2
    last = rows[-1]
    assert last[:3] == ["10", "100", "1"] and float(last[3]) == pytest.approx(-0.6) and last[4] == "-1"
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_ctrl_c_stops_cleanly_with_the_recording_kept(tmp_path):
    backend = _TurningBackend(interrupt_at=3)
    result = run_demo(backend, _always_left_pilot([1, 1]), 10, [RodLog(tmp_path, tensorboard=False)])
    assert result.interrupted and result.actions == 3 and backend.closed
    rows = list(csv.reader(open(tmp_path / "rods.csv")))
    assert len(rows) == 1 + 4 * 2  # the start and the 3 complete actions
    assert result.rods[0].turned_rad == pytest.approx(0.3)


def test_an_error_closes_the_backend_and_the_files_then_propagates(tmp_path):
    backend = _TurningBackend(fail_at=2)
    log = RodLog(tmp_path, tensorboard=False)
    with pytest.raises(RuntimeError, match="tracking lost"):
        run_demo(backend, _always_left_pilot([1, 1]), 10, [log])
    assert backend.closed and log._file.closed
    assert len(list(csv.reader(open(tmp_path / "rods.csv")))) == 1 + 3 * 2


def test_run_demo_refuses_senses_for_another_number_of_rods(tmp_path):
    backend = _TurningBackend()
    with pytest.raises(ValueError, match="3 commanded senses for a backend with 2 rods"):
        run_demo(backend, _always_left_pilot([1, 1, 1]), 5)
    assert backend.closed
