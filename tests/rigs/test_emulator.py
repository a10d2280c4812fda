"""The emulator: frames on the injected clock, laser patterns drive the physics through the spot
response (the nominal forward pattern is the engine's forward drive), a mis-signed spot layout
turns the wrong way, robots outside the camera's field are not filmed, real-time catch-up."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm_rl.envs.physics import PhysicsParams, drive
from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.emulator import Emulator, EmulatorConfig
from swarm_rl.rigs.spots import SpotConfig, spot_pattern
from swarm_rl.rigs.tracking import detect

EXP = PhysicsParams.experiment()
SMALL = EmulatorConfig(shape_px=(256, 256), um_per_px=0.6, noise=False)  # 154 um across
ROD = np.array([[0.0, 0.0, math.pi / 2]])


def emulator(config=SMALL, seed=0):
    clock = VirtualClock()
    return Emulator(config, seed, clock=clock), clock


def test_frames_come_at_the_tracking_rate_on_the_virtual_clock():
    emu, clock = emulator()
    emu.place(np.array([[30.0, 20.0, 0.4]]), ROD)
    stamps = []
    for k, (frame, t_s) in zip(range(3), emu):
        assert frame.shape == (256, 256) and frame.dtype == np.uint8
        stamps.append(t_s)
    np.testing.assert_allclose(stamps, [0.3, 0.6, 0.9], atol=1e-12)  # sums of 0.3
    assert clock.now_s() == stamps[-1]
    # laser off and no noise: nothing moves
    np.testing.assert_array_equal(emu.true_state().robots_um, [[30.0, 20.0, 0.4]])


def test_the_nominal_forward_pattern_is_the_engines_forward_drive():
    emu, _ = emulator()
    start = np.array([[30.0, -20.0, 2.2], [-30.0, 25.0, -0.7]])
    emu.place(start, ROD)
    emu.driver.send(spot_pattern(start, np.array([1, 0]), np.ones(2, bool), SpotConfig()))
    emu.frame()
    n_sub = SMALL.substeps_per_frame
    want, _ = drive(start[None], ROD[None], np.array([[EXP.v_forward_um_s, 0.0]]), np.zeros((1, 2)), EXP,
                    n_substeps=n_sub)
    # the spot response is calibrated to exactly these values; 1e-9 um: float rounding of the gains
    np.testing.assert_allclose(emu.true_state().robots_um, want[0], atol=1e-9)
    moved = np.hypot(*(emu.true_state().robots_um[0, :2] - start[0, :2]))
    assert moved == pytest.approx(EXP.v_forward_um_s * SMALL.frame_period_s, rel=1e-6)


@pytest.mark.parametrize("controller_sense, turns", [("away", +1.0), ("toward", -1.0)])
def test_a_mis_signed_spot_layout_turns_the_wrong_way(controller_sense, turns):
    emu, _ = emulator()  # the particles' true response: SpotConfig() ("away")
    start = np.array([[20.0, 10.0, 0.3]])
    emu.place(start, np.zeros((0, 3)))
    pattern = spot_pattern(start, np.array([2]), np.ones(1, bool),  # 2 = turn left (CCW)
                           SpotConfig(bright_side_turns=controller_sense))
    emu.driver.send(pattern)
    emu.frame()
    turned = emu.true_state().robots_um[0, 2] - start[0, 2]
    assert turned * turns == pytest.approx(EXP.omega_turn_rad_s * SMALL.frame_period_s, rel=1e-6)


def test_robots_outside_the_camera_field_are_not_filmed():
    emu, _ = emulator()
    inside, outside = [30.0, 20.0, 0.0], [90.0, 0.0, 0.0]  # the field ends at +-76.8 um
    emu.place(np.array([inside, outside]), ROD)
    frame, _ = emu.frame()
    assert emu.true_state().in_frame.tolist() == [True, False]
    found = detect(frame, emu.calibration).robots_um
    assert len(found) == 1 and np.hypot(*(found[0, :2] - inside[:2])) < 0.3  # 0.3 um: half a px
    emu.remove([0])
    frame, _ = emu.frame()
    assert len(detect(frame, emu.calibration).robots_um) == 0
    assert emu.true_state().present.tolist() == [False, True]


class LateClock:
    """A clock that is already ``lag_s`` late whenever the emulator asks (a slow real rig)."""

    def __init__(self, lag_s: float) -> None:
        self.t, self.lag_s, self.waits = 0.0, lag_s, []

    def now_s(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.waits.append(t_s)
        self.t = max(self.t, t_s) + self.lag_s


def test_a_late_clock_skips_frame_ticks_and_integrates_their_time():
    clock = LateClock(lag_s=0.45)
    emu = Emulator(SMALL, 0, clock=clock)
    emu.place(np.array([[0.0, 30.0, 0.0]]), np.zeros((0, 3)))
    stamps = [emu.frame()[1] for _ in range(3)]
    assert clock.waits == stamps
    # after 0.3 s the clock reads 0.75 s: the next tick at 0.9 s (0.6 s passed), then 1.5 s
    np.testing.assert_allclose(stamps, [0.3, 0.9, 1.5], atol=1e-9)
    assert emu.physics_time_s == pytest.approx(1.5, abs=1e-9)  # the skipped ticks were integrated


def test_config_is_validated():
    with pytest.raises(ValueError, match="whole number"):
        EmulatorConfig(frame_period_s=0.31)
    with pytest.raises(ValueError, match="shape_px"):
        EmulatorConfig(shape_px=(8, 8))
    with pytest.raises(ValueError, match="cap_trails"):
        EmulatorConfig(spots=SpotConfig(cap_trails=False))
    with pytest.raises(TypeError, match="physics"):
        EmulatorConfig(physics="experiment")
