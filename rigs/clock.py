"""Clocks for the rig: every time-dependent piece (control loop, watchdog, drivers, emulator)
takes one injected clock instead of reading the time or sleeping on its own.

``RealClock`` is the monotonic wall clock of a live rig; ``VirtualClock`` is advanced explicitly
(tests, the emulator), so a 10 s action runs as fast as the machine allows. Times in seconds.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "RealClock", "VirtualClock"]


@runtime_checkable
class Clock(Protocol):
    """What the rig asks of a clock: the time now and a wait until a given time, both in s."""

    def now_s(self) -> float:
        """Current time, s (monotonic; the origin is the clock's own)."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return once ``now_s() >= t_s`` (at once if that time has passed)."""
        ...


def _check_time(name: str, t_s: float) -> float:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
        raise ValueError(f"{name} must be a finite number of seconds, got {t_s!r}")
    return float(t_s)


class RealClock:
    """The monotonic wall clock (``time.monotonic``); ``sleep_until`` really sleeps."""

    def now_s(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        t_s = _check_time("t_s", t_s)
        while True:  # time.sleep may wake early on some platforms; loop until due
            remaining = t_s - time.monotonic()
            if remaining <= 0.0:
                return
            time.sleep(remaining)


class VirtualClock:
    """A clock that only moves when told: ``advance(dt_s)``, ``set(t_s)`` or ``sleep_until``
    (which jumps to the wake-up time at once). Never runs backwards; thread-safe reads."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = _check_time("start_s", start_s)
        self._lock = threading.Lock()

    def now_s(self) -> float:
        with self._lock:
            return self._t_s

    def advance(self, dt_s: float) -> float:
        """Move forward by ``dt_s`` >= 0 seconds; returns the new time."""
        dt_s = _check_time("dt_s", dt_s)
        if dt_s < 0.0:
            raise ValueError(f"VirtualClock.advance needs dt_s >= 0, got {dt_s!r}")
        with self._lock:
            self._t_s += dt_s
            return self._t_s

    def set(self, t_s: float) -> None:
        """Jump to ``t_s``, which must not be earlier than now."""
        t_s = _check_time("t_s", t_s)
        with self._lock:
            if t_s < self._t_s:
                raise ValueError(f"VirtualClock cannot run backwards: now {self._t_s!r}, asked {t_s!r}")
            self._t_s = t_s

    def sleep_until(self, t_s: float) -> None:
        t_s = _check_time("t_s", t_s)
        with self._lock:
            self._t_s = max(self._t_s, t_s)
