"""Clocks: the virtual clock moves only when told and never backwards; both meet the protocol."""

from __future__ import annotations

import math

import pytest

from swarm_rl.rigs.clock import Clock, RealClock, VirtualClock


def test_virtual_clock_advances_only_when_told():
    clock = VirtualClock(5.0)
    assert clock.now_s() == 5.0
    assert clock.advance(0.25) == 5.25
    clock.sleep_until(7.0)  # jumps, no real waiting
    assert clock.now_s() == 7.0
    clock.sleep_until(6.0)  # a past time returns at once and does not rewind
    assert clock.now_s() == 7.0
    clock.set(8.5)
    assert clock.now_s() == 8.5


@pytest.mark.parametrize("bad", [math.nan, math.inf, "1", None, True])
def test_virtual_clock_rejects_bad_times(bad):
    with pytest.raises(ValueError, match="seconds"):
        VirtualClock().advance(bad)


def test_virtual_clock_never_runs_backwards():
    clock = VirtualClock(2.0)
    with pytest.raises(ValueError, match=">= 0"):
        clock.advance(-0.1)
    with pytest.raises(ValueError, match="backwards"):
        clock.set(1.0)


def test_real_clock_is_monotonic_and_sleep_until_past_returns():
    clock = RealClock()
    a = clock.now_s()
    clock.sleep_until(a - 1.0)  # in the past: returns without sleeping
    assert clock.now_s() >= a


def test_both_clocks_meet_the_protocol():
    assert isinstance(RealClock(), Clock)
    assert isinstance(VirtualClock(), Clock)
