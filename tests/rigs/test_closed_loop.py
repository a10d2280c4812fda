"""The control pieces together, noiselessly, on one free robot: interlock -> action loop -> memory
driver -> spot response -> a unicycle integrator between frames. One action on this stand-in rig
ends where the experiment preset's own step (with its built-in stop rule) ends."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_rl.envs.physics import PhysicsParams, step
from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.control import ActionLoop, ControlConfig, run_action
from swarm_rl.rigs.drivers import MemoryDriver
from swarm_rl.rigs.response import SpotResponse
from swarm_rl.rigs.safety import Interlock, InterlockConfig

EXP = PhysicsParams.experiment()
FRAME_S = EXP.dt_s * EXP.stop_check_every  # 0.3 s: the preset checks its stop rule at this rate
START = np.array([[40.0, -25.0, 0.9]])
ONE = np.array([True])


def rig_action(action):
    clock = VirtualClock()
    driver = MemoryDriver(clock)
    response = SpotResponse()
    state = START.copy()

    def frames():
        while True:
            yield clock.now_s(), state.copy(), ONE
            for _ in range(EXP.stop_check_every):  # the robot moves under the spots in force
                d = response.respond(state, ONE, driver.last_pattern)
                theta = state[0, 2]
                state[0, :2] += d.speed_um_s[0] * EXP.dt_s * np.array([np.cos(theta), np.sin(theta)])
                state[0, 2] += d.turn_rate_rad_s[0] * EXP.dt_s
                clock.advance(EXP.dt_s)

    loop = ActionLoop(1, ControlConfig(action_period_s=EXP.action_duration_s))
    with Interlock(driver, clock, InterlockConfig(tracking_period_s=FRAME_S, handle_signals=False)) as lock:
        run_action(loop, lock, frames(), np.array([action]))
    assert driver.last_pattern.is_off
    return loop.t_last_s, state[0]


@pytest.mark.parametrize("action", [0, 1, 2, 3])
def test_one_rig_action_matches_the_experiment_preset(action):
    t_end, rig = rig_action(action)
    # the action ends at the first frame at or after its 10 s (frames every 0.3 s: at 10.2 s)
    assert EXP.action_duration_s <= t_end < EXP.action_duration_s + FRAME_S
    sim = step(START[None], np.zeros((1, 0, 3)), np.array([[action]]), EXP)[0][0, 0]
    # within one tracking period of motion: the stop rule fires at a frame, and the spots lag
    # the robot by up to one frame
    np.testing.assert_allclose(rig[:2], sim[:2], atol=EXP.v_forward_um_s * FRAME_S)
    assert abs(rig[2] - sim[2]) <= EXP.omega_turn_rad_s * FRAME_S
    moved = np.hypot(*(rig[:2] - START[0, :2]))
    if action == 1:
        assert EXP.stop_distance_um <= moved < EXP.stop_distance_um + 0.5  # 0.5: one frame at 1 um/s + lag
    if action in (2, 3):
        turned = (rig[2] - START[0, 2]) * (1 if action == 2 else -1)
        assert EXP.stop_angle_rad <= turned < EXP.stop_angle_rad + EXP.omega_turn_rad_s * FRAME_S
