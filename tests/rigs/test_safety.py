"""The interlock: every exit path of rigs/safety.py's list leaves driver.last_pattern empty.
Each test first puts a pattern in force, so an interlock that did nothing would fail it."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.drivers import DriverError, LateAcknowledgement, MemoryDriver, StreamDriver
from swarm_rl.rigs.safety import (Interlock, InterlockConfig, InterlockTripped, Terminated,
                                  WatchdogTimeout)
from swarm_rl.rigs.scanner_stub import ScannerServer
from swarm_rl.rigs.spots import ScannerLimits, SpotConfig, SpotPattern, spot_pattern

PATTERN = spot_pattern(np.array([[0.0, 0.0, 0.3], [20.0, 5.0, -2.0]]), np.array([1, 2]),
                       np.ones(2, bool), SpotConfig())
PERIOD = 0.3  # tracking period of these tests, s


def make(**config):
    clock = VirtualClock(100.0)
    driver = MemoryDriver(clock)
    return clock, driver, Interlock(driver, clock, InterlockConfig(tracking_period_s=PERIOD, **config))


def lit(lock, clock):
    """One healthy loop pass that switches the laser on."""
    lock.frame(clock.now_s())
    lock.heartbeat()
    lock.send(PATTERN)
    assert not lock.driver.last_pattern.is_off


class PolicyError(Exception):
    pass


def test_path_1_normal_exit_switches_off():
    clock, driver, lock = make()
    with lock:
        lit(lock, clock)
    assert driver.last_pattern.is_off and lock.tripped is None


def test_path_2_exception_in_the_policy_switches_off():
    clock, driver, lock = make()
    with pytest.raises(PolicyError):
        with lock:
            lit(lock, clock)
            raise PolicyError("policy blew up")
    assert driver.last_pattern.is_off and "PolicyError" in lock.tripped


def test_path_3_exception_in_tracking_switches_off():
    clock, driver, lock = make()

    def frames():
        yield clock.now_s()
        raise OSError("camera unplugged")

    with pytest.raises(OSError, match="camera"):
        with lock:
            for t_s in frames():
                lock.frame(t_s)
                lock.send(PATTERN)
    assert driver.last_pattern.is_off


def test_path_4_driver_failure_switches_off():
    clock, driver, lock = make()

    def broken_send(pattern):
        raise DriverError("controller fault")

    with pytest.raises(DriverError):
        with lock:
            lit(lock, clock)
            driver.send = broken_send
            lock.send(PATTERN)
    assert driver.last_pattern.is_off and "controller fault" in lock.tripped


def test_path_5_late_acknowledgement_switches_off():
    clock = VirtualClock()
    with ScannerServer(lifetime_s=20.0, withhold_acks_after=2) as server:
        driver = StreamDriver(clock, server.address[1], ack_timeout_s=0.5)  # 0.5 s: loaded machine
        lock = Interlock(driver, clock, InterlockConfig(tracking_period_s=PERIOD))
        with pytest.raises(LateAcknowledgement):
            with lock:
                lock.frame(clock.now_s())
                lock.send(PATTERN)  # acknowledged: on
                assert server.laser_on
                lock.send(PATTERN)  # not acknowledged
        assert driver.last_pattern.is_off
        assert server.wait_for(lambda s: not s.laser_on and s.connections_served == 1)
        driver.close()


@pytest.mark.parametrize("device, match", [
    (ScannerLimits(max_spots_per_cycle=2), "at most 2"),  # too many spots
    (ScannerLimits(peak_power_uw=5.0), "5.5 uW in total, more than the peak power"),  # 2.7+2.8
])
def test_path_6_unrealisable_pattern_switches_off(device, match):
    clock = VirtualClock()
    driver = MemoryDriver(clock, device=device)
    lock = Interlock(driver, clock, InterlockConfig(tracking_period_s=PERIOD))
    with pytest.raises(ValueError, match=match):
        with lock:
            lock.send(SpotPattern([[0.0, 0.0]], [2.7], [0]))
            assert not driver.last_pattern.is_off
            lock.send(PATTERN)  # 3 spots
    assert driver.last_pattern.is_off


def test_path_7_ctrl_c_switches_off_and_restores_the_handler():
    before = signal.getsignal(signal.SIGINT)
    clock, driver, lock = make()
    with pytest.raises(KeyboardInterrupt):
        with lock:
            lit(lock, clock)
            assert signal.getsignal(signal.SIGINT) != before
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):  # the handler runs at the next bytecode boundary
                lock.heartbeat()
    assert driver.last_pattern.is_off and lock.tripped == "SIGINT"
    assert signal.getsignal(signal.SIGINT) is before


def test_path_8_sigterm_switches_off_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    clock, driver, lock = make()
    with pytest.raises(Terminated) as info:
        with lock:
            lit(lock, clock)
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):
                lock.heartbeat()
    assert info.value.code == 128 + signal.SIGTERM
    assert driver.last_pattern.is_off and signal.getsignal(signal.SIGTERM) is before


def test_path_9_watchdog_no_tracking_frame():
    clock, driver, lock = make()
    with pytest.raises(WatchdogTimeout, match="no tracking frame"):
        with lock:
            lit(lock, clock)
            clock.advance(2 * PERIOD)  # exactly the default deadline: still fine
            lock.heartbeat()
            lock.check()
            assert not driver.last_pattern.is_off
            clock.advance(0.01)
            lock.heartbeat()  # the loop runs, but the camera has gone quiet
            lock.check()
    assert driver.last_pattern.is_off


def test_path_10_watchdog_loop_stall():
    clock, driver, lock = make(stall_deadline_s=1.0)
    with pytest.raises(WatchdogTimeout, match="stalled"):
        with lock:
            lit(lock, clock)
            clock.advance(1.01)
            lock.frame(clock.now_s())  # frames keep arriving, the loop does not beat
            lock.send(PATTERN)
    assert driver.last_pattern.is_off


def test_path_11_watchdog_thread_switches_off_a_stuck_loop():
    clock, driver, lock = make(watchdog_thread=True, poll_s=0.005)
    with pytest.raises(WatchdogTimeout, match="tripped"):
        with lock:
            lit(lock, clock)
            clock.advance(1.0)  # the loop is stuck and calls nothing
            assert lock.tripped_event.wait(5.0)  # bounded wait for the watchdog thread
            assert driver.last_pattern.is_off
            lock.send(PATTERN)  # the loop comes back: refused
    assert driver.last_pattern.is_off and "watchdog thread" in lock.tripped


def test_path_12_off_failure_falls_back_to_close():
    clock, driver, lock = make()
    closed, armed = [], []
    real_off, real_close = driver.off, driver.close

    def failing_off():
        real_off()  # the driver clears its pattern, then the hardware reports a fault
        if armed:
            raise DriverError("off not confirmed")

    driver.off = failing_off
    driver.close = lambda: closed.append(True) or real_close()
    with pytest.raises(DriverError, match="off not confirmed"):
        with lock:
            lit(lock, clock)
            armed.append(True)
    assert closed and driver.closed and driver.last_pattern.is_off


def test_path_13_a_tripped_interlock_refuses_to_send():
    clock, driver, lock = make()
    with pytest.raises(InterlockTripped):
        with lock:
            lit(lock, clock)
            clock.advance(5.0)
            with pytest.raises(WatchdogTimeout):
                lock.check()
            clock.set(clock.now_s())
            lock.frame(clock.now_s())
            lock.heartbeat()
            lock.send(PATTERN)  # deadlines met again, but the trip sticks
    assert driver.last_pattern.is_off


def test_interlock_starts_off_is_single_use_and_validates():
    clock = VirtualClock()
    driver = MemoryDriver(clock)
    driver.send(PATTERN)
    lock = Interlock(driver, clock)
    with lock:
        assert driver.last_pattern.is_off  # entry switches off
    with pytest.raises(RuntimeError, match="used once"):
        lock.__enter__()
    with pytest.raises(RuntimeError, match="with block"):
        lock.send(PATTERN)
    with pytest.raises(ValueError, match="tracking_period_s"):
        InterlockConfig(tracking_period_s=0.0)
    with pytest.raises(TypeError, match="LaserDriver"):
        Interlock(object(), clock)
    assert InterlockConfig(tracking_period_s=0.25).frame_deadline == 0.5
