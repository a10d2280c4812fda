"""Laser drivers: where a spot pattern leaves the control loop for the laser. Every driver clamps
the powers (``spots.clamp_powers``), builds the scan schedule (``spots.build_schedule``), maps the
spots from um to device units (``DeviceTransform``) and hands them on: kept in memory (the
emulator), written to a replayable file, or streamed to an external scanner controller over the
binary protocol of ``docs/rig_protocol.md``. Knows nothing of robots or actions.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import os
import socket
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from typing import IO, Iterator, Protocol, runtime_checkable

import numpy as np

from swarm_rl.rigs.clock import Clock
from swarm_rl.rigs.spots import (PowerLimits, ScannerLimits, ScanSchedule, SpotPattern,
                                 build_schedule, clamp_powers)

__all__ = [
    "LaserDriver", "DeviceTransform", "MemoryDriver", "RecordingDriver", "RecordedPattern",
    "replay", "replay_onto", "StreamDriver", "DriverError", "LateAcknowledgement",
    "ProtocolError", "ScannerRejected", "MAGIC", "VERSION", "MsgType", "Status", "SPOT_DTYPE",
    "encode_frame", "decode_header", "pack_pattern", "unpack_pattern", "pack_ack", "unpack_ack",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------- errors
class DriverError(RuntimeError):
    """The driver could not put a pattern in force (the interlock then switches the laser off)."""


class LateAcknowledgement(DriverError):
    """The scanner did not acknowledge a message within the deadline."""


class ProtocolError(DriverError):
    """A malformed, oversized, out-of-order or unexpected message from the other end."""


class ScannerRejected(DriverError):
    """The scanner answered with an error status (it has switched its beam off)."""


# ---------------------------------------------------------------------------------- protocol
@runtime_checkable
class LaserDriver(Protocol):
    """What the control loop and the interlock ask of a laser. ``last_pattern`` is the pattern in
    force now (after clamping and scheduling, powers as realised); empty means off."""

    last_pattern: SpotPattern

    def send(self, pattern: SpotPattern) -> SpotPattern:
        """Put ``pattern`` in force; returns it as realised. Raises on failure."""
        ...

    def off(self) -> None:
        """Switch the beam off (``last_pattern`` becomes empty, even if this raises)."""
        ...

    def close(self) -> None:
        """Off, then release the device; idempotent."""
        ...


# ---------------------------------------------------------------------------------- device frame
@dataclass(frozen=True)
class DeviceTransform:
    """Affine map from the simulator's um frame to scanner device units: ``xy_dev = matrix @ xy_um
    + offset_dev``. Device units are whatever the controller takes (e.g. AOD drive frequencies in
    MHz); ``bounds_dev`` ((x_lo, x_hi), (y_lo, y_hi)) or None is the range it can reach. Frozen."""

    matrix: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    """2 x 2 linear part, device units per um (rotation, scale, shear, and any mirror)."""
    offset_dev: tuple[float, float] = (0.0, 0.0)
    """Device coordinates of the um origin."""
    bounds_dev: tuple[tuple[float, float], tuple[float, float]] | None = None
    """Reachable device range per axis; spots outside it are refused. None: unbounded."""
    fit_rms_dev: float | None = None
    """RMS residual of the fit that made this transform, device units (None if not fitted)."""

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, dtype=np.float64)
        if m.shape != (2, 2) or not np.isfinite(m).all() or abs(np.linalg.det(m)) < 1e-12:
            raise ValueError(f"DeviceTransform.matrix must be an invertible finite 2 x 2, "
                             f"got {self.matrix!r}")
        o = np.asarray(self.offset_dev, dtype=np.float64)
        if o.shape != (2,) or not np.isfinite(o).all():
            raise ValueError(f"DeviceTransform.offset_dev must be two finite numbers, "
                             f"got {self.offset_dev!r}")
        object.__setattr__(self, "matrix", tuple(map(tuple, m.tolist())))
        object.__setattr__(self, "offset_dev", tuple(o.tolist()))
        if self.bounds_dev is not None:
            b = np.asarray(self.bounds_dev, dtype=np.float64)
            if b.shape != (2, 2) or not np.isfinite(b).all() or not (b[:, 0] < b[:, 1]).all():
                raise ValueError(f"DeviceTransform.bounds_dev must be ((x_lo, x_hi), (y_lo, y_hi)) "
                                 f"with lo < hi, got {self.bounds_dev!r}")
            object.__setattr__(self, "bounds_dev", tuple(map(tuple, b.tolist())))

    def um_to_dev(self, xy_um) -> np.ndarray:
        """(..., 2) um -> (..., 2) device units; ValueError for points outside ``bounds_dev``."""
        xy_um = np.asarray(xy_um, dtype=np.float64)
        if xy_um.shape[-1:] != (2,):
            raise ValueError(f"um_to_dev needs (..., 2) points, got shape {xy_um.shape}")
        xy_dev = xy_um @ np.asarray(self.matrix).T + np.asarray(self.offset_dev)
        if self.bounds_dev is not None and xy_dev.size:
            b = np.asarray(self.bounds_dev)
            out = ((xy_dev < b[:, 0]) | (xy_dev > b[:, 1])).any(-1)
            if out.any():
                first = xy_um[out][0]
                raise ValueError(f"{int(out.sum())} spot(s) fall outside the scanner's range "
                                 f"{self.bounds_dev} (first at {first.tolist()} um)")
        return xy_dev

    def dev_to_um(self, xy_dev) -> np.ndarray:
        """(..., 2) device units -> (..., 2) um."""
        xy_dev = np.asarray(xy_dev, dtype=np.float64)
        return (xy_dev - np.asarray(self.offset_dev)) @ np.linalg.inv(np.asarray(self.matrix)).T

    @classmethod
    def fit(cls, points_um, points_dev, bounds_dev=None) -> "DeviceTransform":
        """Least-squares affine fit from K >= 3 non-collinear correspondences (K, 2) each (e.g.
        the beam parked at known device coordinates and located in the calibrated image)."""
        p_um = np.asarray(points_um, dtype=np.float64)
        p_dev = np.asarray(points_dev, dtype=np.float64)
        if p_um.ndim != 2 or p_um.shape[1] != 2 or p_um.shape != p_dev.shape or len(p_um) < 3:
            raise ValueError(f"fit needs two (K, 2) arrays with K >= 3, got {p_um.shape} and {p_dev.shape}")
        design = np.hstack([p_um, np.ones((len(p_um), 1))])
        if np.linalg.matrix_rank(design) < 3:
            raise ValueError("fit needs at least three non-collinear points")
        coef, *_ = np.linalg.lstsq(design, p_dev, rcond=None)  # (3, 2)
        rms = float(np.sqrt(np.mean(np.sum((design @ coef - p_dev) ** 2, -1))))
        return cls(matrix=coef[:2].T, offset_dev=coef[2], bounds_dev=bounds_dev, fit_rms_dev=rms)

    def save(self, path) -> None:
        """JSON file with the fields and a format tag."""
        data = {"format": "swarm_rl.device_transform", "version": 1, "matrix": self.matrix,
                "offset_dev": self.offset_dev, "bounds_dev": self.bounds_dev,
                "fit_rms_dev": self.fit_rms_dev}
        with open(path, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2)

    @classmethod
    def load(cls, path) -> "DeviceTransform":
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        if not isinstance(data, dict) or data.get("format") != "swarm_rl.device_transform":
            raise ValueError(f"{path} is not a swarm_rl device transform file")
        if data.get("version") != 1:
            raise ValueError(f"{path}: unsupported device transform version {data.get('version')!r}")
        fields = {k: v for k, v in data.items() if k not in ("format", "version")}
        return cls(**fields)


# ---------------------------------------------------------------------------------- base driver
class _Driver:
    """Shared pipeline: clamp, schedule, map to device units, emit; thread-safe ``off``."""

    def __init__(self, clock: Clock, *, transform: DeviceTransform | None = None,
                 device: ScannerLimits | None = None, limits: PowerLimits | None = None) -> None:
        if not (hasattr(clock, "now_s") and hasattr(clock, "sleep_until")):
            raise TypeError(f"clock must be a Clock (now_s, sleep_until), got {type(clock).__name__}")
        self.clock = clock
        self.transform = transform if transform is not None else DeviceTransform()
        self.device = device if device is not None else ScannerLimits()
        self.limits = limits if limits is not None else PowerLimits()
        for name, value, kind in (("transform", self.transform, DeviceTransform),
                                  ("device", self.device, ScannerLimits),
                                  ("limits", self.limits, PowerLimits)):
            if not isinstance(value, kind):
                raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
        if self.limits.max_total_uw > self.device.peak_power_uw:
            log.warning("PowerLimits.max_total_uw = %s uW exceeds the scanner's peak power %s uW: "
                        "patterns in between are refused by the schedule (laser off), not clamped",
                        self.limits.max_total_uw, self.device.peak_power_uw)
        self._last = SpotPattern.empty()
        self._lock = threading.RLock()
        self._closed = False
        self._off_epoch = 0  # bumped by every off: a send overtaken by an off does not count
        self.off_wait_s = 1.0
        """Longest wait of ``off`` for a send in progress in another thread before it aborts
        the device connection instead, s."""
        self.schedule: ScanSchedule | None = None
        """Schedule of the pattern in force (None when off)."""
        self.sent_at_s: float | None = None
        """Clock time at which the pattern in force was put in force (None when off)."""

    @property
    def last_pattern(self) -> SpotPattern:
        return self._last

    @property
    def closed(self) -> bool:
        return self._closed

    def prepare(self, pattern: SpotPattern) -> tuple[SpotPattern, ScanSchedule, np.ndarray]:
        """(the realised pattern, its schedule, spot positions (S, 2) in device units)."""
        clamped, changed = clamp_powers(pattern, self.limits)
        if changed:
            log.warning("laser powers clamped: %.3f uW requested, %.3f uW sent (limits %s)",
                        pattern.total_power_uw, clamped.total_power_uw, self.limits)
        schedule = build_schedule(clamped, self.device)
        realised = clamped.with_powers(schedule.power_uw) if clamped.n_spots else clamped
        return realised, schedule, self.transform.um_to_dev(realised.pos_um)

    def send(self, pattern: SpotPattern) -> SpotPattern:
        if not isinstance(pattern, SpotPattern):
            raise TypeError(f"send needs a SpotPattern, got {type(pattern).__name__}")
        with self._lock:
            if self._closed:
                raise DriverError(f"{type(self).__name__} is closed")
            realised, schedule, spots_dev = self.prepare(pattern)
            t_s = self.clock.now_s()
            epoch = self._off_epoch
            self._emit(realised, schedule, spots_dev, t_s)
            if self._off_epoch != epoch:
                raise DriverError("switched off from another thread during the send")
            self._last, self.schedule, self.sent_at_s = realised, schedule, t_s
            return realised

    def off(self) -> None:
        self._off_epoch += 1
        # bounded wait for a send in progress (a stream send ends within its ack deadline)
        locked = self._lock.acquire(timeout=self.off_wait_s)
        try:
            if not locked:
                self._abort()
            elif not self._closed:
                self._emit_off(self.clock.now_s())
        finally:
            self._last, self.schedule, self.sent_at_s = SpotPattern.empty(), None, None
            if locked:
                self._lock.release()

    def close(self) -> None:
        if self._closed:
            return
        try:
            self.off()
        finally:
            with self._lock:
                self._closed = True
                self._release()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # subclass hooks
    def _emit(self, pattern: SpotPattern, schedule: ScanSchedule, spots_dev: np.ndarray,
              t_s: float) -> None:
        """Hand the realised pattern on; raise DriverError if it is not in force."""

    def _emit_off(self, t_s: float) -> None:
        """Switch the beam off."""

    def _abort(self) -> None:
        """Off without the lock (another thread is stuck in a send)."""

    def _release(self) -> None:
        """Free the device after the final off."""


class MemoryDriver(_Driver):
    """Keeps the pattern in force in memory (``last_pattern``, ``schedule``, ``spots_dev``,
    ``sent_at_s``): what the emulator reads to drive its robots. ``n_sends`` counts sends."""

    def __init__(self, clock: Clock, **kwargs) -> None:
        super().__init__(clock, **kwargs)
        self.spots_dev = np.zeros((0, 2))
        self.n_sends = 0

    def _emit(self, pattern, schedule, spots_dev, t_s) -> None:
        self.spots_dev = spots_dev
        self.n_sends += 1

    def _emit_off(self, t_s: float) -> None:
        self.spots_dev = np.zeros((0, 2))


# ---------------------------------------------------------------------------------- recorder
LOG_FORMAT = "swarm_rl.laser_log"
LOG_VERSION = 2
"""Laser log version written (2: each pattern carries its scan schedule); 1 is still read."""


@dataclass(frozen=True)
class RecordedPattern:
    """One entry of a laser log: clock time ``t_s``, ``event`` ("pattern", "off" or "close"),
    the pattern in force from then on (empty for "off" and "close") and the scan schedule that
    realised it (dwell and amplitude per spot; None for "off" and "close", for a version-1 log,
    or when the recorded driver keeps no schedule)."""

    t_s: float
    event: str
    pattern: SpotPattern
    schedule: ScanSchedule | None = None


class RecordingDriver:
    """Writes every change of the pattern in force, with its clock time, to a JSON-lines file
    (one header line, then one object per event, flushed at once), while passing everything to
    ``inner`` (default: a ``MemoryDriver`` on the same clock and options). Each pattern is written
    with the inner driver's scan schedule (dwell steps and amplitudes). Read it with ``replay``."""

    def __init__(self, path, clock: Clock, inner: LaserDriver | None = None, **kwargs) -> None:
        if inner is not None and kwargs:
            raise TypeError(f"give the options {sorted(kwargs)} to the inner driver, not the recorder")
        self.clock = clock
        self.inner = inner if inner is not None else MemoryDriver(clock, **kwargs)
        self.path = os.fspath(path)
        self._write_lock = threading.Lock()  # the watchdog thread may record an off meanwhile
        self._file: IO[str] | None = open(self.path, "w", encoding="utf-8")
        self._write({"format": LOG_FORMAT, "version": LOG_VERSION})

    @property
    def last_pattern(self) -> SpotPattern:
        return self.inner.last_pattern

    @property
    def schedule(self) -> ScanSchedule | None:
        """The inner driver's schedule of the pattern in force (None when off or not kept)."""
        return getattr(self.inner, "schedule", None)

    def _write(self, obj: dict) -> None:
        with self._write_lock:
            if self._file is None:
                raise DriverError("RecordingDriver is closed")
            self._file.write(json.dumps(obj) + "\n")
            self._file.flush()

    def _record(self, event: str, pattern: SpotPattern, schedule: ScanSchedule | None = None) -> None:
        entry = {"t_s": self.clock.now_s(), "event": event, "pos_um": pattern.pos_um.tolist(),
                 "power_uw": pattern.power_uw.tolist(), "owner": pattern.owner.tolist()}
        if schedule is not None:
            entry["schedule"] = {"dwell_steps": schedule.dwell_steps.tolist(),
                                 "amplitude": schedule.amplitude.tolist(),
                                 "cycle_steps": schedule.cycle_steps,
                                 "step_rate_hz": schedule.step_rate_hz,
                                 "peak_power_uw": schedule.peak_power_uw}
        self._write(entry)

    def send(self, pattern: SpotPattern) -> SpotPattern:
        if self._file is None:
            raise DriverError("RecordingDriver is closed")
        realised = self.inner.send(pattern)
        schedule = self.schedule
        if schedule is not None and len(schedule.dwell_steps) != realised.n_spots:
            schedule = None  # not the schedule of this pattern (an inner driver of another kind)
        self._record("pattern", realised, schedule)
        return realised

    def off(self) -> None:
        try:
            self.inner.off()
        finally:
            if self._file is not None:
                self._record("off", SpotPattern.empty())

    def close(self) -> None:
        if self._file is None:
            return
        try:
            self.inner.close()
        finally:
            self._record("close", SpotPattern.empty())
            with self._write_lock:
                self._file.close()
                self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def replay(path) -> Iterator[RecordedPattern]:
    """The entries of a laser log in order. A truncated last line (a crash mid-write) is skipped
    with a warning; any other malformed line is a ValueError naming its line number."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().split("\n")
    complete, tail = lines[:-1], lines[-1]
    if tail:
        log.warning("%s: skipping a truncated last line (%d characters)", path, len(tail))
    if not complete:
        raise ValueError(f"{path} is empty: not a laser log")
    try:
        header = json.loads(complete[0])
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}:1 is not a laser log header: {err}") from None
    if (not isinstance(header, dict) or header.get("format") != LOG_FORMAT
            or header.get("version") not in (1, LOG_VERSION)):
        raise ValueError(f"{path}:1: expected a {LOG_FORMAT} version 1 or {LOG_VERSION} header, "
                         f"got {header!r}")
    for number, line in enumerate(complete[1:], start=2):
        try:
            entry = json.loads(line)
            event = entry["event"]
            if event not in ("pattern", "off", "close"):
                raise ValueError(f"unknown event {event!r}")
            pattern = SpotPattern(np.asarray(entry["pos_um"], np.float64).reshape(-1, 2),
                                  entry["power_uw"], entry["owner"])
            t_s = float(entry["t_s"])
            schedule = None
            if entry.get("schedule") is not None:
                sch = entry["schedule"]
                schedule = ScanSchedule(np.asarray(sch["dwell_steps"], np.int64), int(sch["cycle_steps"]),
                                        float(sch["step_rate_hz"]), float(sch["peak_power_uw"]),
                                        np.asarray(sch["amplitude"], np.float64))
                if len(schedule.dwell_steps) != pattern.n_spots:
                    raise ValueError(f"schedule of {len(schedule.dwell_steps)} spots for a pattern "
                                     f"of {pattern.n_spots}")
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"{path}:{number}: malformed laser log entry: {err}") from None
        yield RecordedPattern(t_s, event, pattern, schedule)


def replay_onto(path, driver: LaserDriver, clock: Clock) -> int:
    """Send a recorded session again, entry by entry at its recorded times (``clock.sleep_until``);
    the driver is switched off at the end and on any error. Returns the number of entries sent.
    Where the log has the recorded schedules and the driver keeps one, a replayed pattern whose
    dwell steps or amplitudes differ from the recorded ones (a driver with other
    ``ScannerLimits``) is logged as a warning, once per session."""
    count = 0
    warned = False
    try:
        for entry in replay(path):
            clock.sleep_until(entry.t_s)
            if entry.event == "pattern":
                driver.send(entry.pattern)
                now = getattr(driver, "schedule", None)
                if (not warned and entry.schedule is not None and now is not None
                        and not (np.array_equal(now.dwell_steps, entry.schedule.dwell_steps)
                                 and np.array_equal(now.amplitude, entry.schedule.amplitude))):
                    log.warning("%s: the replayed schedule differs from the recorded one (from "
                                "%.6g s on; the driver's ScannerLimits differ from the recording's?)",
                                path, entry.t_s)
                    warned = True
            else:
                driver.off()
            count += 1
    finally:
        driver.off()
    return count


# ---------------------------------------------------------------------------------- wire format
MAGIC = b"SRLS"
"""First four bytes of every frame."""
VERSION = 2
"""Protocol version carried in every frame (2: an amplitude per spot)."""
HEADER = struct.Struct("<4sBBHII")  # magic, version, type, flags, seq, payload_len
CRC = struct.Struct("<I")
PATTERN_HEAD = struct.Struct("<dIIdd")  # t_s, cycle_steps, n_spots, step_rate_hz, peak_power_uw
SPOT = struct.Struct("<ffIffi")  # x_dev, y_dev, dwell_steps, amplitude, power_uw, owner
SPOT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("dwell", "<u4"), ("a", "<f4"), ("p", "<f4"),
                       ("o", "<i4")])
"""The spot record as a numpy structured type (same layout as ``SPOT``)."""
ACK = struct.Struct("<IBBHI")  # acked_seq, status, laser_on, reserved, n_spots
TIME = struct.Struct("<d")
MAX_ACK_PAYLOAD = 256
"""Largest acknowledgement payload the driver accepts, bytes."""


class MsgType:
    """Message types (the ``type`` byte of the header)."""

    HELLO = 0x01
    PATTERN = 0x02
    OFF = 0x03
    BYE = 0x04
    ACK = 0x81
    ALL = (HELLO, PATTERN, OFF, BYE, ACK)


class Status:
    """Acknowledgement status codes; anything but OK means the scanner's beam is off and it
    closes the connection."""

    OK = 0
    BAD_FRAME = 1
    BAD_VERSION = 2
    TOO_LARGE = 3
    BAD_CHECKSUM = 4
    BAD_SEQUENCE = 5
    BAD_TYPE = 6
    BAD_PAYLOAD = 7
    OUT_OF_RANGE = 8
    NOT_READY = 9
    NAMES = {0: "OK", 1: "BAD_FRAME", 2: "BAD_VERSION", 3: "TOO_LARGE", 4: "BAD_CHECKSUM",
             5: "BAD_SEQUENCE", 6: "BAD_TYPE", 7: "BAD_PAYLOAD", 8: "OUT_OF_RANGE", 9: "NOT_READY"}


def encode_frame(msg_type: int, seq: int, payload: bytes = b"", version: int = VERSION) -> bytes:
    """Header, payload and the CRC-32 of both (little-endian throughout)."""
    head = HEADER.pack(MAGIC, version, msg_type, 0, seq & 0xFFFFFFFF, len(payload))
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode_header(head: bytes, max_payload: int) -> tuple[int, int, int, int]:
    """(version, type, seq, payload_len) of a 16-byte header; ProtocolError if it is not one of
    ours, of another version, or announces more than ``max_payload`` bytes."""
    if len(head) != HEADER.size:
        raise ProtocolError(f"header needs {HEADER.size} bytes, got {len(head)}")
    magic, version, msg_type, flags, seq, length = HEADER.unpack(head)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this end speaks {VERSION}")
    if flags != 0:
        raise ProtocolError(f"reserved flags must be 0, got {flags:#06x}")
    if length > max_payload:
        raise ProtocolError(f"payload of {length} bytes exceeds the limit of {max_payload}")
    return version, msg_type, seq, length


def check_crc(head: bytes, payload: bytes, crc: bytes) -> None:
    """ProtocolError unless ``crc`` is the CRC-32 of header + payload."""
    if CRC.unpack(crc)[0] != zlib.crc32(head + payload):
        raise ProtocolError("checksum mismatch")


def pack_pattern(t_s: float, schedule: ScanSchedule, spots_dev: np.ndarray,
                 pattern: SpotPattern) -> bytes:
    """PATTERN payload: a 32-byte head and one 24-byte record per spot."""
    n = pattern.n_spots
    head = PATTERN_HEAD.pack(t_s, schedule.cycle_steps, n, schedule.step_rate_hz,
                             schedule.peak_power_uw)
    rec = np.zeros(n, dtype=SPOT_DTYPE)
    rec["x"], rec["y"] = spots_dev[:, 0], spots_dev[:, 1]
    rec["dwell"], rec["a"] = schedule.dwell_steps, schedule.amplitude
    rec["p"], rec["o"] = pattern.power_uw, pattern.owner
    return head + rec.tobytes()


def unpack_pattern(payload: bytes) -> tuple[float, int, float, float, np.ndarray]:
    """(t_s, cycle_steps, step_rate_hz, peak_power_uw, spots) of a PATTERN payload; spots is a
    structured array with fields x, y (device units), dwell (steps), a (amplitude, fraction of the
    peak power), p (uW), o (owner). Raises ProtocolError for a payload whose size, numbers,
    amplitudes (finite, in (0, 1]) or dwell sum do not add up."""
    if len(payload) < PATTERN_HEAD.size:
        raise ProtocolError(f"PATTERN payload of {len(payload)} bytes is shorter than its head")
    t_s, cycle, n, rate, peak = PATTERN_HEAD.unpack_from(payload)
    if len(payload) != PATTERN_HEAD.size + n * SPOT.size:
        raise ProtocolError(f"PATTERN announces {n} spots but carries {len(payload)} bytes")
    rec = np.frombuffer(payload, offset=PATTERN_HEAD.size, count=n, dtype=SPOT_DTYPE)
    finite = all(math.isfinite(v) for v in (t_s, rate, peak))
    if not (finite and rate > 0 and peak > 0 and cycle > 0 and np.isfinite(rec["x"]).all()
            and np.isfinite(rec["y"]).all() and np.isfinite(rec["p"]).all()):
        raise ProtocolError("PATTERN carries non-finite or non-positive numbers")
    if (rec["dwell"] == 0).any() or int(rec["dwell"].sum()) > cycle:
        raise ProtocolError(f"PATTERN dwell steps {rec['dwell'].tolist()} do not fit a cycle of {cycle}")
    bad = ~(np.isfinite(rec["a"]) & (rec["a"] > 0) & (rec["a"] <= 1))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ProtocolError(f"PATTERN spot {k} has amplitude {float(rec['a'][k])!r}; it must be "
                            f"finite and in (0, 1]")
    return t_s, cycle, rate, peak, rec


def pack_ack(acked_seq: int, status: int, laser_on: bool, n_spots: int, detail: str = "") -> bytes:
    return ACK.pack(acked_seq & 0xFFFFFFFF, status, int(laser_on), 0, n_spots) + detail.encode()[:200]


def unpack_ack(payload: bytes) -> tuple[int, int, bool, int, str]:
    """(acked_seq, status, laser_on, n_spots, detail) of an ACK payload."""
    if len(payload) < ACK.size:
        raise ProtocolError(f"ACK payload of {len(payload)} bytes is shorter than {ACK.size}")
    acked, status, laser_on, reserved, n_spots = ACK.unpack_from(payload)
    if reserved != 0 or laser_on not in (0, 1) or status not in Status.NAMES:
        raise ProtocolError(f"ACK fields out of range (status {status}, laser_on {laser_on}, "
                            f"reserved {reserved})")
    return acked, status, bool(laser_on), n_spots, payload[ACK.size:].decode(errors="replace")


def recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    """Read exactly n bytes before the monotonic ``deadline``; TimeoutError or ConnectionError."""
    chunks, got = [], 0
    while got < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"{got} of {n} bytes before the deadline")
        sock.settimeout(remaining)
        chunk = sock.recv(n - got)
        if not chunk:
            raise ConnectionError(f"connection closed after {got} of {n} bytes")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def check_host(host: str, allow_remote: bool) -> None:
    """ValueError unless ``host`` is a loopback address (or ``allow_remote``)."""
    if allow_remote:
        return
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise ValueError(f"host {host!r} is not a loopback address; pass allow_remote=True to "
                         f"reach another machine (the laser protocol has no authentication)")


# ---------------------------------------------------------------------------------- stream
class StreamDriver(_Driver):
    """Streams patterns to an external scanner controller over TCP (``docs/rig_protocol.md``).
    Connects to ``host:port`` (loopback unless ``allow_remote``), says HELLO with the keepalive,
    and then waits, for every message, for its acknowledgement within ``ack_timeout_s`` of real
    time (LateAcknowledgement otherwise). After any failure the connection is closed, which the
    scanner must treat as beam off; the driver then refuses to send."""

    def __init__(self, clock: Clock, port: int, host: str = "127.0.0.1", *,
                 ack_timeout_s: float = 0.1, connect_timeout_s: float = 2.0,
                 keepalive_s: float = 1.0, allow_remote: bool = False, name: str = "swarm_rl",
                 **kwargs) -> None:
        super().__init__(clock, **kwargs)
        check_host(host, allow_remote)
        for key, value in (("ack_timeout_s", ack_timeout_s), ("connect_timeout_s", connect_timeout_s),
                           ("keepalive_s", keepalive_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"StreamDriver.{key} must be a finite number > 0, got {value!r}")
        self.ack_timeout_s = float(ack_timeout_s)
        self.off_wait_s = 2.0 * self.ack_timeout_s + 0.5  # a send ends within its ack deadline
        self._seq = 0
        self._peer_seq = 0
        self._broken: str | None = None
        self._sock: socket.socket | None = socket.create_connection((host, port), connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self._transact(MsgType.HELLO, TIME.pack(float(keepalive_s)) + name.encode()[:64])
        except BaseException:
            self._disconnect()
            raise

    def _transact(self, msg_type: int, payload: bytes) -> tuple[bool, int]:
        """Send one message and wait for its ACK; (laser_on, n_spots) as the scanner reports."""
        if self._broken is not None or self._sock is None:
            raise DriverError(f"scanner connection is down ({self._broken or 'closed'})")
        seq, self._seq = self._seq, (self._seq + 1) & 0xFFFFFFFF
        try:
            self._sock.sendall(encode_frame(msg_type, seq, payload))
            laser_on, n_spots = self._await_ack(seq, time.monotonic() + self.ack_timeout_s)
        except BaseException as err:  # incl. KeyboardInterrupt mid-frame: the stream is unusable
            self._broken = f"{type(err).__name__}: {err}"
            self._disconnect()  # the scanner must switch off on a closed connection
            self._last = SpotPattern.empty()
            if isinstance(err, TimeoutError):
                raise LateAcknowledgement(f"no acknowledgement of message {seq} within "
                                          f"{self.ack_timeout_s} s") from None
            if isinstance(err, OSError):
                raise DriverError(f"scanner connection failed: {err}") from err
            raise
        return laser_on, n_spots

    def _await_ack(self, seq: int, deadline: float) -> tuple[bool, int]:
        head = recv_exact(self._sock, HEADER.size, deadline)
        _, msg_type, peer_seq, length = decode_header(head, MAX_ACK_PAYLOAD)
        payload = recv_exact(self._sock, length, deadline)
        check_crc(head, payload, recv_exact(self._sock, CRC.size, deadline))
        if msg_type != MsgType.ACK:
            raise ProtocolError(f"expected an ACK, got message type {msg_type:#04x}")
        if peer_seq != self._peer_seq:
            raise ProtocolError(f"scanner sequence {peer_seq}, expected {self._peer_seq}")
        self._peer_seq = (self._peer_seq + 1) & 0xFFFFFFFF
        acked, status, laser_on, n_spots, detail = unpack_ack(payload)
        if acked != seq:
            raise ProtocolError(f"ACK for message {acked}, expected {seq}")
        if status != Status.OK:
            raise ScannerRejected(f"scanner rejected message {seq}: {Status.NAMES[status]} {detail}")
        return laser_on, n_spots

    def _emit(self, pattern, schedule, spots_dev, t_s) -> None:
        laser_on, n_spots = self._transact(MsgType.PATTERN, pack_pattern(t_s, schedule, spots_dev, pattern))
        if n_spots != pattern.n_spots or laser_on != (pattern.n_spots > 0):
            self._broken = "scanner reports a different pattern in force"
            self._disconnect()
            raise ProtocolError(f"scanner has {n_spots} spots (laser_on={laser_on}) in force, "
                                f"sent {pattern.n_spots}")

    def _emit_off(self, t_s: float) -> None:
        if self._broken is None and self._sock is not None:
            try:
                self._transact(MsgType.OFF, TIME.pack(t_s))
            except DriverError as err:  # _transact has closed the connection: the beam off
                log.error("scanner did not acknowledge OFF (%s); connection closed, which the "
                          "scanner must treat as beam off", err)
        else:
            self._disconnect()  # a closed connection is the scanner's beam off

    def _abort(self) -> None:
        self._broken = "switched off from another thread during a send"
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes the blocked send; the scanner sees EOF
            except OSError:
                pass

    def _release(self) -> None:
        if self._broken is None and self._sock is not None:
            try:
                self._transact(MsgType.BYE, TIME.pack(self.clock.now_s()))
            except DriverError as err:
                log.warning("scanner BYE failed (connection closed anyway): %s", err)
        self._disconnect()

    def _disconnect(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass
