"""RigEnv on the emulator: the simulator's specs per task, check_env_specs, a random episode whose
tracked states match the emulator's truth, wrong steering from a mis-signed spot layout, robots
lost at the field's edge or overridden there, counterfactual credit on tracked states, and every
error path of a step ending with the laser off.

Small rigs for speed: 256 x 256 frames at 0.6 um/px (154 um across), 3 s actions (10 frames)."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from swarm_rl import keys as K
from swarm_rl.credit import CounterfactualCredit
from swarm_rl.envs.env import make_env
from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.control import ControlConfig
from swarm_rl.rigs.drivers import DriverError, MemoryDriver
from swarm_rl.rigs.emulator import Emulator, EmulatorConfig
from swarm_rl.rigs.env import RIG, RIG_METRICS, RigAborted, RigBackend, RigEnv, make_rig_env
from swarm_rl.rigs.safety import InterlockConfig
from swarm_rl.rigs.spots import ScannerLimits, SpotConfig

SMALL = EmulatorConfig(shape_px=(256, 256), um_per_px=0.6, noise=False)
OPTIONS = dict(emulator=SMALL, n_substeps=150, max_steps=3)  # 150 x 20 ms: 3 s actions
ROD = [[0.0, 0.0, math.pi / 2]]


def small_env(task="rotation", n_agents=4, seed=0, **options):
    return make_rig_env(task, n_agents=n_agents, seed=seed, **{**OPTIONS, **options})


def act(env, td, actions):
    td = td.clone()
    td[K.AGENTS, K.ACTION] = torch.as_tensor(actions, dtype=torch.int64).reshape(1, -1)
    return env.step(td)["next"]


def place(env, robots):
    """Reset with the emulator's world at ``robots`` (N, 3) and the vertical rod at the origin."""
    td = env.reset()
    td[K.ROBOTS] = torch.tensor([robots], dtype=torch.float64)
    td[K.RODS] = torch.tensor([ROD], dtype=torch.float64)
    return env.reset(td, set_state=True)


# ---------------------------------------------------------------------------------- specs
@pytest.mark.parametrize("task, options", [("rotation", {}), ("transport", {}), ("multi_rod", {"n_rods": 2}),
                                           ("rotation", {"obstacles": "random"})])
def test_specs_are_the_sim_envs(task, options):
    sim = make_env(task, n_agents=6, num_envs=1, **options)
    for metrics in (False, True):
        rig = small_env(task, n_agents=6, metrics=metrics, **options)
        obs = rig.observation_spec.clone()
        if metrics:
            assert set(obs[RIG].keys()) == set(RIG_METRICS)
            del obs[RIG]
        assert obs == sim.observation_spec
        assert rig.action_spec == sim.action_spec
        assert rig.reward_spec == sim.reward_spec
        assert rig.done_spec == sim.done_spec
        assert rig.state_spec == sim.state_spec
        rig.close()


@pytest.mark.parametrize("task", ["rotation", "transport"])
def test_check_env_specs(task):
    env = small_env(task)
    check_env_specs(env, seed=0)
    env.close()
    assert env.driver.last_pattern.is_off


# ---------------------------------------------------------------------------------- episodes
def test_a_random_episode_tracks_the_true_state():
    env = small_env(n_agents=5)
    td = env.reset()
    emu = env.backend.emulator
    errors = []
    for _ in range(3):
        td = act(env, td, torch.randint(0, 4, (5,)))
        assert env.driver.last_pattern.is_off  # off between actions
        truth = emu.true_state()
        tracked = td[K.ROBOTS][0].numpy()[td[K.AGENTS, K.PRESENT][0].numpy()]
        # each tracked slot's nearest true robot
        d = np.hypot(*(tracked[:, None, :2] - truth.robots_um[None, :, :2]).transpose(2, 0, 1)).min(1)
        errors.extend(d.tolist())
        rig = {k: float(v) for k, v in td[RIG].items()}
        assert rig["frame_rate_hz"] == pytest.approx(1 / 0.3, rel=1e-6)  # frames every 0.3 s
        assert rig["frames"] == 11 and rig["aborted"] == 0.0  # 0 s .. 3 s: 11 frames
        assert rig["laser_power_uw"] > 0
        assert rig["laser_duty"] == 1.0  # robots in view all along: spots in every frame interval
        # the emulator's scanner: the default 1000 uW peak; 1e-6: float32 metrics
        assert rig["laser_power_fraction"] == pytest.approx(rig["laser_power_uw"] / 1000.0, rel=1e-6)
    assert td["truncated"].item() and td["done"].item()  # max_steps = 3
    assert len(errors) >= 12 and np.median(errors) < 0.2  # the 0.2 um tracking target
    rod_true, rod_tracked = emu.true_state().rods_um[0], td[K.RODS][0, 0].numpy()
    assert np.hypot(*(rod_true[:2] - rod_tracked[:2])) < 0.5  # 0.5 um: the rod is found less sharply
    frame = env.render(size_px=128)  # the simulator's drawing of the tracked state
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()
    with pytest.raises(ValueError, match="num_envs"):
        small_env(num_envs=2)


def test_rollout_with_the_random_policy_ends_at_max_steps():
    env = small_env(n_agents=4, max_steps=2)
    data = env.rollout(10, break_when_any_done=True)
    assert data.batch_size == torch.Size([1, 2]) and data["next", "done"][0, -1].item()
    assert torch.isfinite(data["next", K.AGENTS, K.OBSERVATION]).all()
    env.close()


@pytest.mark.parametrize("sense", ["away", "toward"])
def test_a_mis_signed_spot_layout_steers_the_wrong_way(sense):
    env = small_env(n_agents=1, spots=SpotConfig(bright_side_turns=sense))  # truth: "away"
    td = place(env, [[40.0, 25.0, 0.3]])
    theta0 = env.backend.emulator.true_state().robots_um[0, 2]
    act(env, td, [2])  # turn left (CCW)
    turned = env.backend.emulator.true_state().robots_um[0, 2] - theta0
    # the right sign turns CCW, the mis-signed one CW, both at the calibrated 0.16 rad/s for the
    # whole 3 s action (pi/5, the stop angle, takes 4 s); 0.05 rad: the spots lag a frame behind
    want = 0.16 * 3.0 * (1.0 if sense == "away" else -1.0)
    assert turned == pytest.approx(want, abs=0.05)
    env.close()


def test_a_robot_driven_out_of_the_field_is_lost():
    control = ControlConfig(action_period_s=3.0, field_size_um=(150.0, 150.0), override=False,
                            stop_distance_um=6.0)
    env = small_env(n_agents=2, control=control, max_steps=5)
    td = place(env, [[-30.0, 20.0, 0.0], [73.0, -20.0, 0.0]])  # the frame ends at x = 76.8 um
    edge = int(np.argmax(td[K.ROBOTS][0, :, 0].numpy()))
    lost = 0.0
    for _ in range(3):  # 3 um per action (1 um/s): out of the frame during the second or third
        td = act(env, td, [1, 1])
        lost += float(td[RIG, "lost"])
    assert not td[K.AGENTS, K.PRESENT][0, edge].item() and lost >= 1
    # lost once partly out of the frame (its centre within a radius of the edge); no spots since
    assert env.backend.emulator.true_state().robots_um[edge, 0] > 76.8 - 3.0
    assert td[K.AGENTS, K.PRESENT][0, 1 - edge].item()
    env.close()


def test_the_boundary_override_turns_edge_robots_inward_and_masks_them():
    env = small_env(n_agents=2)  # default field: the camera's 153.6 um, margin 10 um
    td = place(env, [[-30.0, 20.0, 0.0], [70.0, -20.0, 0.0]])
    edge = int(np.argmax(td[K.ROBOTS][0, :, 0].numpy()))
    actions = [1, 1]
    td = act(env, td, actions)
    assert td[K.AGENTS, K.OVERRIDDEN][0].tolist() == [i == edge for i in range(2)]  # out of training
    assert td[K.AGENTS, K.PRESENT][0].tolist() == [True, True]  # still in the world
    assert td[K.AGENTS, K.APPLIED_ACTION][0, edge].item() in (2, 3)  # turning towards the centre
    assert float(td[RIG, "overrides"]) == 1.0
    env.close()


class SpyModel:
    """A re-simulation model that keeps the requests it is asked."""

    def __init__(self, model):
        self.model, self.requests = model, []
        self.records_noise = model.records_noise

    def counterfactual_performance(self, request):
        self.requests.append(request)
        return self.model.counterfactual_performance(request)

    def success(self, rods, *, target):
        return self.model.success(rods, target=target)


def test_overridden_robots_stay_in_the_next_steps_credit_physics():
    env = small_env(n_agents=3)
    td = place(env, [[-30.0, 20.0, 0.0], [70.0, -20.0, 0.0], [-5.0, -10.0, 0.0]])  # one at the edge
    edge = int(np.argmax(td[K.ROBOTS][0, :, 0].numpy()))
    td = act(env, td, [1, 1, 1])
    assert td[K.AGENTS, K.OVERRIDDEN][0].tolist() == [i == edge for i in range(3)]
    spy = SpyModel(env.sim_model())
    credit = CounterfactualCredit(spy, candidates="all")
    root = td.clone()
    root[K.AGENTS, K.ACTION] = torch.ones(1, 3, dtype=torch.int64)
    nxt = env.step(root)["next"]
    credit.compute(root, nxt)
    (request,) = spy.requests
    assert request.present.tolist() == [[True, True, True]]  # the edge robot pushes in the re-simulation
    np.testing.assert_array_equal(request.robots[0], root[K.ROBOTS][0].numpy())
    env.close()


def test_a_robot_whose_track_drops_for_a_frame_keeps_its_action_and_trains():
    env = small_env(n_agents=2)
    td = place(env, [[-20.0, 20.0, 0.0], [20.0, -20.0, 0.0]])
    emu = env.backend.emulator
    render = emu.camera.render
    calls = []

    def hide_robot_0_once(robots, *args, **kwargs):  # the third frame of the action misses robot 0
        calls.append(1)
        if len(calls) == 3:
            far = np.linalg.norm(robots[:, :2] - robots[0, :2], axis=1) > 1e-9
            robots, kwargs = robots[far], {**kwargs, "driven": None}
        return render(robots, *args, **kwargs)

    emu.camera.render = hide_robot_0_once
    start = emu.true_state().robots_um.copy()
    td = act(env, td, [1, 0])
    loop = env.last_loop
    slot = int(np.argmin(np.linalg.norm(td[K.ROBOTS][0, :, :2].numpy() - [-20.0, 20.0], axis=1)))
    assert loop.lost[slot] and not loop.found.any()
    assert td[K.AGENTS, K.PRESENT][0].all() and not td[K.AGENTS, K.OVERRIDDEN][0].any()
    moved = np.linalg.norm(emu.true_state().robots_um[0, :2] - start[0, :2])
    # driven on after the gap: ~0.9 um/s for 3 s (~2.7 um); stationary from frame 3 on, < 1 um
    assert moved > 2.0 and loop.applied[slot] == 1
    assert td[K.AGENTS, K.APPLIED_ACTION][0, slot].item() == 1
    env.close()


def test_counterfactual_credit_runs_on_tracked_states():
    base = small_env(n_agents=6)
    env = TransformedEnv(base, CounterfactualCredit(base.sim_model(), candidates="all"))
    data = env.rollout(2, policy=lambda td: td.set((K.AGENTS, K.ACTION), torch.ones(1, 6, dtype=torch.int64)))
    reward = data["next", K.AGENTS, K.REWARD]
    assert reward.shape == (1, 2, 6, 1) and torch.isfinite(reward).all()
    assert data["next", "credit", "computed"].all()  # all forward: re-simulated every step
    assert (reward != 0).any()
    base.close()


# ---------------------------------------------------------------------------------- bad input, safety
class Source:
    """The emulator's frames, spoiled on demand: ``spoil(k, frame) -> frame`` from ``start`` on
    (counted in frames after it is set), or ``end``/``raise_`` at the next frame."""

    def __init__(self, emulator):
        self.emulator, self.spoil, self.end, self.raise_ = emulator, None, False, None

    def __iter__(self):
        k = 0
        for frame, t_s in self.emulator:
            if self.end:
                return
            if self.raise_ is not None:
                raise self.raise_
            if self.spoil is not None:
                frame = self.spoil(k, frame)
                k += 1
            yield frame, t_s

    def close(self):
        self.emulator.close()


class FlakyDriver(MemoryDriver):
    def __init__(self, clock, **kwargs):
        super().__init__(clock, **kwargs)
        self.fail_after = None

    def _emit(self, pattern, schedule, spots_dev, t_s):
        if self.fail_after is not None and self.n_sends >= self.fail_after:
            raise DriverError("scanner unplugged")
        super()._emit(pattern, schedule, spots_dev, t_s)


def spoilable_env(n_agents=3, **driver_options):
    template = make_env("rotation", n_agents=n_agents, num_envs=1, physics="experiment", n_substeps=150,
                        max_steps=5)
    clock = VirtualClock()
    driver = FlakyDriver(clock, **driver_options)
    emu = Emulator(SMALL, 0, clock=clock, driver=driver)
    source = Source(emu)
    backend = RigBackend(source=source, driver=driver, calibration=emu.calibration, clock=clock,
                         control=ControlConfig(action_period_s=3.0, field_size_um=(150.0, 150.0)),
                         interlock=InterlockConfig(tracking_period_s=0.3), emulator=emu)
    env = RigEnv(template, backend, seed=1)
    return env, source, env.reset()


FORWARD = [1, 1, 1]


@pytest.mark.parametrize("spoil, message", [
    (lambda k, f: f.astype(np.int32), "unusable"),  # a corrupted frame: wrong pixel type
    (lambda k, f: f[:, :, None].repeat(2, axis=2), "unusable"),  # wrong shape
    (lambda k, f: np.zeros_like(f), "no robot"),  # an empty (black) frame
])
def test_unusable_frames_from_some_point_end_the_episode_with_the_laser_off(spoil, message, caplog):
    env, source, td = spoilable_env()
    source.spoil = lambda k, f: f if k < 4 else spoil(k, f)
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.env"):
        td = act(env, td, FORWARD)
    assert message in caplog.text and "cannot go on" in caplog.text
    assert env.driver.last_pattern.is_off and env.driver.n_sends >= 4  # it was on before
    assert td["truncated"].item() and float(td[RIG, "aborted"]) == 1.0
    # the watchdog trips 2 periods (0.6 s) after the last good frame: at the second bad frame
    # or the third (0.6 s sums of 0.3 s frame times round either side of the deadline)
    assert float(td[RIG, "bad_frames"]) in (2.0, 3.0)
    env.close()


def test_one_bad_frame_is_skipped_and_the_action_goes_on(caplog):
    env, source, td = spoilable_env()
    source.spoil = lambda k, f: np.zeros_like(f) if k == 3 else f
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.env"):
        td = act(env, td, FORWARD)
    assert "no robot" in caplog.text
    assert not td["truncated"].item() and float(td[RIG, "bad_frames"]) == 1.0
    assert td[K.AGENTS, K.PRESENT].all() and env.driver.last_pattern.is_off
    env.close()


def nan_pose_in_frame(env, frame):
    """Make the tracker report slot 0's pose as NaN in the ``frame``-th tracked frame (1-based)."""
    update = env.tracker.update_detections
    calls = []

    def spoiled(det, t_s):
        state = update(det, t_s)
        calls.append(t_s)
        if len(calls) == frame:
            state.robots_um[0] = np.nan
        return state

    env.tracker.update_detections = spoiled


def test_nan_poses_warn_and_the_robot_counts_as_lost(caplog):
    env, source, td = spoilable_env()
    nan_pose_in_frame(env, 4)
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.env"):
        td = act(env, td, FORWARD)
    assert "non-finite" in caplog.text
    assert env.last_loop.lost.tolist() == [True, False, False]  # lost for a frame: no spots then
    assert td[K.AGENTS, K.OVERRIDDEN][0].tolist() == [False, False, False]  # found again: its action
    assert td[K.AGENTS, K.PRESENT][0].tolist() == [True, True, True]
    assert torch.isfinite(td[K.ROBOTS]).all() and env.driver.last_pattern.is_off
    env.close()


def test_laser_metrics_count_the_frames_without_spots_and_use_the_scanners_peak_power():
    env, source, td = spoilable_env(n_agents=1, device=ScannerLimits(peak_power_uw=250.0))
    nan_pose_in_frame(env, 4)  # the only robot untracked in one frame: no spot for its interval
    seen, send = [], env.driver.send

    def record(pattern):  # the patterns as realised (clamped, scheduled)
        seen.append(send(pattern))
        return seen[-1]

    env.driver.send = record
    rig = {k: float(v) for k, v in act(env, td, [1])[RIG].items()}
    assert rig["frames"] == 11 and len(seen) == 10  # 10 patterns: one per frame interval
    assert sum(p.is_off for p in seen) == 1
    assert rig["laser_duty"] == pytest.approx(0.9, rel=1e-6)  # 1e-6: float32 metrics
    power_uw = np.mean([p.total_power_uw for p in seen])
    assert rig["laser_power_uw"] == pytest.approx(power_uw, rel=1e-6)
    assert rig["laser_power_fraction"] == pytest.approx(power_uw / 250.0, rel=1e-6)
    env.close()


def test_a_vanished_robot_is_lost_without_a_crash():
    env, source, td = spoilable_env()
    emu = env.backend.emulator
    slot_xy = td[K.ROBOTS][0, :, :2].numpy()
    gone = 1
    slot = int(np.argmin(np.hypot(*(slot_xy - emu.true_state().robots_um[gone, :2]).T)))
    emu.remove([gone])
    td = act(env, td, FORWARD)
    assert td[K.AGENTS, K.PRESENT][0].tolist() == [i != slot for i in range(3)]
    assert float(td[RIG, "lost"]) == 1.0 and env.driver.last_pattern.is_off
    td = act(env, td, FORWARD)  # and the next step goes on without it
    assert not td[K.AGENTS, K.PRESENT][0, slot].item()
    env.close()


def test_a_driver_failure_raises_with_the_laser_off():
    env, source, td = spoilable_env()
    env.driver.fail_after = env.driver.n_sends + 3
    with pytest.raises(DriverError, match="unplugged"):
        act(env, td, FORWARD)
    assert env.driver.last_pattern.is_off
    env.close()


@pytest.mark.parametrize("error", [KeyboardInterrupt(), RuntimeError("camera driver crashed")])
def test_an_interrupt_or_a_tracking_crash_raises_with_the_laser_off(error):
    env, source, td = spoilable_env()
    update = env.tracker.update_detections
    calls = []

    def crash(det, t_s):
        calls.append(t_s)
        if len(calls) == 3:
            raise error
        return update(det, t_s)

    env.tracker.update_detections = crash
    with pytest.raises(type(error)):
        act(env, td, FORWARD)
    assert env.driver.last_pattern.is_off and env.driver.n_sends >= 2
    env.close()


def test_the_source_ending_ends_the_episode_and_a_reset_then_refuses(caplog):
    env, source, td = spoilable_env()
    source.end = True
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.env"):
        td = act(env, td, FORWARD)
    assert "frame source ended" in caplog.text and td["truncated"].item()
    assert env.driver.last_pattern.is_off
    with pytest.raises(RigAborted, match="ended"):
        env.reset()
    assert env.driver.last_pattern.is_off
    env.close()


def test_bad_actions_are_refused_before_the_laser_goes_on():
    env, source, td = spoilable_env()
    sends = env.driver.n_sends
    for bad in ([1, 1, 4], [-1, 0, 0]):
        with pytest.raises(ValueError, match="actions"):
            act(env, td, bad)
    assert env.driver.n_sends == sends and env.driver.last_pattern.is_off
    env.close()


def test_close_switches_off_and_the_env_refuses_to_step():
    env, source, td = spoilable_env()
    env.driver.send(_forward_pattern(td))  # the laser on (as mid-step)
    assert not env.driver.last_pattern.is_off
    env.close()
    assert env.driver.last_pattern.is_off and env.driver.closed
    with pytest.raises(RuntimeError, match="closed"):
        act(env, td, FORWARD)


def _forward_pattern(td):
    from swarm_rl.rigs.spots import spot_pattern

    return spot_pattern(td[K.ROBOTS][0].numpy(), np.ones(3, np.int64), np.ones(3, bool), SpotConfig())


def test_make_rig_env_refuses_unknown_backends_and_options():
    with pytest.raises(ValueError, match="backend"):
        make_rig_env("rotation", n_agents=2, backend="microscope7")
    with pytest.raises(ValueError, match="unknown option"):
        make_rig_env("rotation", n_agents=2, colour="blue")
    with pytest.raises(ValueError, match="group_map"):
        make_rig_env("multi_rod", n_agents=4, n_rods=2, group_map="teams", emulator=SMALL)
    with pytest.raises(ValueError, match="experiment"):
        make_rig_env("rotation", n_agents=2, physics="reference")
    with pytest.raises(TypeError, match="EmulatorConfig"):
        make_rig_env("rotation", n_agents=2, emulator=dataclasses.asdict(SMALL))


def test_frame_px_sets_the_default_emulators_frames():
    env = make_rig_env("rotation", n_agents=2, frame_px=128)
    assert env.backend.emulator.config.shape_px == (128, 128)
    assert env.backend.control.field_size_um == pytest.approx((76.8, 76.8))  # the camera's field
    env.close()
    with pytest.raises(ValueError, match="frame_px"):
        make_rig_env("rotation", n_agents=2, frame_px=128, emulator=SMALL)


@pytest.mark.slow
def test_the_same_loop_runs_in_real_time_on_the_real_clock():
    import time

    cfg = dataclasses.replace(SMALL, frame_period_s=0.1)  # 10 Hz frames, 0.8 s actions: ~1 s real
    env = make_rig_env("rotation", n_agents=3, seed=0, emulator=cfg, clock="real", n_substeps=40,
                       max_steps=2)
    td = env.reset()
    t0 = time.monotonic()
    td = act(env, td, [1, 1, 1])
    wall = time.monotonic() - t0
    assert 0.8 <= wall < 3.0  # real time; 3 s: a loaded machine's slack
    assert float(td[RIG, "frame_rate_hz"]) == pytest.approx(10.0, rel=0.05)  # ticks on the real clock
    assert env.driver.last_pattern.is_off
    env.close()
