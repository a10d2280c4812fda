"""The laser interlock: owns the driver's "off". The control loop runs inside ``with
Interlock(driver, clock) as lock:`` and sends through ``lock.send``; every way out passes here and
leaves ``driver.last_pattern`` empty. Knows nothing of robots, tracking or actions.

Exit paths (each has a test in ``tests/rigs/test_safety.py``; the driver-side ones in
``tests/rigs/test_drivers.py``, the tracking-side ones in ``tests/rigs/test_control.py``):

1. normal exit of the ``with`` block -> off;
2. an exception in the policy (any exception raised in the block) -> off, re-raised;
3. an exception in tracking (the frame source or tracker raises in the block) -> off, re-raised;
4. a driver failure in ``lock.send`` (``DriverError``, a broken connection) -> off, re-raised;
5. a late acknowledgement (``LateAcknowledgement`` from the stream driver) -> off, re-raised;
6. a pattern the scanner cannot realise (``ValueError`` from the schedule or device range) -> off;
7. Ctrl-C (SIGINT, handler installed while active) -> off, ``KeyboardInterrupt``, handler restored;
8. SIGTERM (handler installed while active) -> off, ``Terminated``, handler restored;
9. watchdog: no tracking frame within ``frame_deadline_s`` (default two tracking periods),
   found by ``check`` on the injected clock -> off, ``WatchdogTimeout``;
10. watchdog: the loop stalls (no ``heartbeat`` within ``stall_deadline_s``) -> off, ``WatchdogTimeout``;
11. watchdog thread (optional, for the real clock): the loop is stuck and calls nothing -> the
    thread switches off (a send hung in the loop's thread is aborted by closing the device
    connection); the next call into the interlock raises ``WatchdogTimeout``;
12. ``driver.off`` itself fails -> ``driver.close`` as the fallback, the error logged (re-raised on
    an otherwise clean exit);
13. after a trip the interlock refuses to send (``InterlockTripped``): the laser stays off.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
from dataclasses import dataclass

from swarm_rl.rigs.clock import Clock
from swarm_rl.rigs.spots import SpotPattern

__all__ = ["InterlockConfig", "Interlock", "InterlockTripped", "WatchdogTimeout", "Terminated"]

log = logging.getLogger(__name__)


class InterlockTripped(RuntimeError):
    """The interlock has switched the laser off and refuses to go on."""


class WatchdogTimeout(InterlockTripped):
    """No tracking frame, or no heartbeat of the loop, within its deadline."""


class Terminated(SystemExit):
    """SIGTERM arrived while the interlock was active (exit status 128 + 15)."""


@dataclass(frozen=True)
class InterlockConfig:
    """Deadlines and handlers of the interlock. Frozen; validated."""

    tracking_period_s: float = 0.3
    """Expected time between tracking frames, s (the paper's 3-4 Hz)."""
    frame_deadline_s: float | None = None
    """Longest wait for a tracking frame before the watchdog trips, s; None: two tracking periods."""
    stall_deadline_s: float | None = None
    """Longest time between loop heartbeats before the watchdog trips, s; None: two periods."""
    handle_signals: bool = True
    """Install SIGINT/SIGTERM handlers while active (main thread only; restored on exit)."""
    watchdog_thread: bool = False
    """Also run the watchdog in a background thread (for the real clock: it switches the laser
    off even when the loop is stuck and calls nothing)."""
    poll_s: float = 0.02
    """How often the watchdog thread looks at the clock, s of real time."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        for key in ("tracking_period_s", "frame_deadline_s", "stall_deadline_s", "poll_s"):
            value = getattr(self, key)
            if value is None and key in ("frame_deadline_s", "stall_deadline_s"):
                continue
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}.{key} must be a finite number > 0, got {value!r}")
        for key in ("handle_signals", "watchdog_thread"):
            if not isinstance(getattr(self, key), bool):
                raise TypeError(f"{name}.{key} must be a bool, got {getattr(self, key)!r}")

    @property
    def frame_deadline(self) -> float:
        return 2.0 * self.tracking_period_s if self.frame_deadline_s is None else self.frame_deadline_s

    @property
    def stall_deadline(self) -> float:
        return 2.0 * self.tracking_period_s if self.stall_deadline_s is None else self.stall_deadline_s


class Interlock:
    """Context manager that keeps ``driver`` safe: off on entry, off on every exit, off when a
    watchdog deadline on ``clock`` passes or a send fails. Use ``frame(t_s)`` for every tracking
    frame, ``heartbeat()`` once per loop pass, ``send(pattern)`` instead of ``driver.send`` and
    ``check()`` to run the watchdog. Single use."""

    def __init__(self, driver, clock: Clock, config: InterlockConfig | None = None) -> None:
        for attr in ("send", "off", "close", "last_pattern"):
            if not hasattr(driver, attr):
                raise TypeError(f"driver must be a LaserDriver (missing {attr!r}), "
                                f"got {type(driver).__name__}")
        if not (hasattr(clock, "now_s") and hasattr(clock, "sleep_until")):
            raise TypeError(f"clock must be a Clock, got {type(clock).__name__}")
        self.driver, self.clock = driver, clock
        self.config = config if config is not None else InterlockConfig()
        if not isinstance(self.config, InterlockConfig):
            raise TypeError(f"config must be an InterlockConfig, got {type(self.config).__name__}")
        self.tripped: str | None = None
        """Why the interlock switched off (None while running normally)."""
        self.tripped_event = threading.Event()
        self._state = "new"
        self._last_frame_s = self._last_beat_s = math.nan
        self._saved_handlers: dict[int, object] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._exiting = False

    # ------------------------------------------------------------------ context
    def __enter__(self) -> "Interlock":
        if self._state != "new":
            raise RuntimeError("an Interlock is used once; make a new one")
        self._state = "active"
        self.driver.off()  # start from a known state
        self._last_frame_s = self._last_beat_s = self.clock.now_s()
        if self.config.handle_signals:
            self._install_handlers()
        if self.config.watchdog_thread:
            self._thread = threading.Thread(target=self._watch, name="laser-watchdog", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._exiting = True  # a second Ctrl-C during the off below is only logged
        try:
            if exc_type is not None and self.tripped is None:
                self.tripped = f"{exc_type.__name__}: {exc}"
            failure = self._safe_off()
        finally:
            self._stop.set()
            if self._thread is not None and self._thread is not threading.current_thread():
                self._thread.join(timeout=5.0)
            self._restore_handlers()
            self._state = "done"
        if failure is not None and exc_type is None:
            raise failure
        return False

    # ------------------------------------------------------------------ loop API
    def frame(self, t_s: float) -> None:
        """A tracking frame with time stamp ``t_s`` (on the clock) arrived."""
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)):
            raise ValueError(f"frame time stamp must be a finite number of seconds, got {t_s!r}")
        self._last_frame_s = max(self._last_frame_s, float(t_s))

    def heartbeat(self) -> None:
        """The control loop is alive."""
        self._last_beat_s = self.clock.now_s()

    def check(self, now_s: float | None = None) -> None:
        """Run the watchdog at ``now_s`` (default: the clock's now); switches off and raises
        ``WatchdogTimeout`` if a deadline has passed, ``InterlockTripped`` if already tripped."""
        self._require_active()
        reason = self._expired(self.clock.now_s() if now_s is None else now_s)
        if reason is not None:
            self._trip(reason)
            raise WatchdogTimeout(reason)

    def send(self, pattern: SpotPattern) -> SpotPattern:
        """Check the watchdog, then put ``pattern`` in force; any failure switches off and re-raises."""
        self.check()
        try:
            return self.driver.send(pattern)
        except BaseException as err:
            self._trip(f"send failed: {type(err).__name__}: {err}")
            raise

    def off(self) -> None:
        """Switch the laser off without tripping (e.g. between actions)."""
        self.driver.off()

    # ------------------------------------------------------------------ internals
    def _require_active(self) -> None:
        if self._state != "active":
            raise RuntimeError(f"the interlock is {self._state}; use it inside its with block")
        if self.tripped is not None:
            raise (WatchdogTimeout if "watchdog" in self.tripped else InterlockTripped)(
                f"interlock tripped ({self.tripped}); the laser is off")

    def _expired(self, now_s: float) -> str | None:
        cfg = self.config
        if now_s - self._last_frame_s > cfg.frame_deadline:
            return (f"watchdog: no tracking frame for {now_s - self._last_frame_s:.3f} s "
                    f"(deadline {cfg.frame_deadline:.3f} s)")
        if now_s - self._last_beat_s > cfg.stall_deadline:
            return (f"watchdog: control loop stalled for {now_s - self._last_beat_s:.3f} s "
                    f"(deadline {cfg.stall_deadline:.3f} s)")
        return None

    def _trip(self, reason: str) -> None:
        if self.tripped is None:
            self.tripped = reason
            log.error("laser interlock tripped: %s", reason)
        self._safe_off()
        self.tripped_event.set()

    def _safe_off(self) -> BaseException | None:
        """driver.off, and driver.close if that fails; returns the off error (None if none)."""
        try:
            self.driver.off()
            return None
        except BaseException as err:  # never let an off failure leave the laser on
            log.critical("laser off failed (%s: %s); closing the driver", type(err).__name__, err)
            try:
                self.driver.close()
            except BaseException as close_err:
                log.critical("closing the driver failed too: %s", close_err)
            return err
        finally:
            if not self.driver.last_pattern.is_off:
                log.critical("the driver still reports %d spots after off", self.driver.last_pattern.n_spots)

    def _watch(self) -> None:
        while not self._stop.wait(self.config.poll_s):
            if self.tripped is not None:
                return
            reason = self._expired(self.clock.now_s())
            if reason is not None:
                self._trip(reason + " (watchdog thread)")
                return

    # ------------------------------------------------------------------ signals
    def _install_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            log.warning("Interlock outside the main thread: no SIGINT/SIGTERM handlers installed")
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._saved_handlers[signum] = signal.getsignal(signum)
            signal.signal(signum, self._on_signal)

    def _restore_handlers(self) -> None:
        for signum, handler in self._saved_handlers.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._saved_handlers.clear()

    def _on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self._exiting:
            log.warning("%s during the laser off; finishing the off first", name)
            return
        self.tripped = name
        log.error("laser interlock: %s received", name)
        if signum == signal.SIGTERM:
            raise Terminated(128 + signum)
        raise KeyboardInterrupt
