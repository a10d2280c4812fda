"""Reference implementation of the scanner controller's end of the laser stream protocol
(``docs/rig_protocol.md``): what a lab's controller must do, runnable over loopback. The tests of
``rigs.drivers.StreamDriver`` talk to it; a lab can start from it for its own controller.
It holds a virtual beam (``laser_on``, ``spots``: position, dwell and amplitude per spot) instead
of driving hardware.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
import zlib

import numpy as np

from swarm_rl.rigs.clock import Clock, RealClock
from swarm_rl.rigs.drivers import (CRC, HEADER, MAGIC, SPOT_DTYPE, TIME, VERSION, MsgType,
                                   ProtocolError, Status, check_host, encode_frame, pack_ack,
                                   recv_exact, unpack_pattern)

__all__ = ["ScannerServer"]

log = logging.getLogger(__name__)


class _Reject(Exception):
    def __init__(self, status: int, seq: int, detail: str) -> None:
        super().__init__(detail)
        self.status, self.seq, self.detail = status, seq, detail


class ScannerServer:
    """Serves one driver connection at a time on ``host:port`` (port 0: a free one, see
    ``address``). Validates every frame; on any error it switches the beam off, answers with an
    error status and closes the connection; a closed connection and a missed keepalive also
    switch the beam off. Stops by itself after ``lifetime_s`` of real time or on ``close()``.
    ``withhold_acks_after`` (tests): stop acknowledging after that many acks, like a hung
    controller. ``peak_power_uw`` (None: not checked) is the scanner's own measured peak power;
    a PATTERN computed for another (beyond ``peak_power_rtol``) is refused with OUT_OF_RANGE."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, bounds_dev=None,
                 max_spots: int = 1024, max_payload: int = 65536, lifetime_s: float = 30.0,
                 poll_s: float = 0.01, frame_timeout_s: float = 1.0,
                 withhold_acks_after: int | None = None, allow_remote: bool = False,
                 clock: Clock | None = None, peak_power_uw: float | None = None,
                 peak_power_rtol: float = 0.01) -> None:
        check_host(host, allow_remote)
        for key, value in (("peak_power_uw", peak_power_uw), ("peak_power_rtol", peak_power_rtol)):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)
                                          and value > 0):
                raise ValueError(f"ScannerServer.{key} must be a finite number > 0, got {value!r}")
        self.peak_power_uw, self.peak_power_rtol = peak_power_uw, float(peak_power_rtol)
        self.bounds_dev = None if bounds_dev is None else np.asarray(bounds_dev, dtype=np.float64)
        self.max_spots, self.max_payload = int(max_spots), int(max_payload)
        self.lifetime_s, self.poll_s, self.frame_timeout_s = lifetime_s, poll_s, frame_timeout_s
        self.withhold_acks_after = withhold_acks_after
        self.clock = clock if clock is not None else RealClock()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(1)
        self._listener.settimeout(poll_s)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._thread = threading.Thread(target=self._run, name="ScannerServer", daemon=True)
        self.laser_on = False
        """Whether the virtual beam is on."""
        self.spots = np.zeros(0, dtype=SPOT_DTYPE)
        """The spots in force (structured array ``drivers.SPOT_DTYPE``: x, y in device units,
        dwell steps, amplitude, power, owner)."""
        self.keepalive_s: float | None = None
        self.events: list[tuple[str, int, str]] = []
        """(message or event name, sequence number, status name) in order, for tests and logs."""
        self.acks_sent = 0
        self.connections_served = 0
        self._last_valid_s = self.clock.now_s()

    @property
    def address(self) -> tuple[str, int]:
        return self._listener.getsockname()[:2]

    def start(self) -> "ScannerServer":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._listener.close()
        self._beam_off("server closed")

    def __enter__(self) -> "ScannerServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ beam state
    def _beam_off(self, why: str) -> None:
        with self._lock:
            if self.laser_on:
                self.events.append((why, -1, "OFF"))
            self.laser_on = False
            self.spots = self.spots[:0]
            self._changed.notify_all()

    def wait_for(self, predicate, timeout_s: float = 2.0) -> bool:
        """Block until ``predicate(self)`` holds after a state change, at most ``timeout_s``."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self), timeout=timeout_s)

    def check_keepalive(self, now_s: float) -> bool:
        """Switch the beam off if no valid message came within the keepalive; True if it did."""
        with self._lock:
            expired = (self.keepalive_s is not None and self.laser_on
                       and now_s - self._last_valid_s > self.keepalive_s)
        if expired:
            self._beam_off("keepalive expired")
        return expired

    # ------------------------------------------------------------------ serving
    def _run(self) -> None:
        deadline = time.monotonic() + self.lifetime_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            try:
                conn, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                self._serve(conn, deadline)
            self._beam_off("connection closed")
            with self._lock:
                self.keepalive_s = None
                self.connections_served += 1
                self._changed.notify_all()

    def _serve(self, conn: socket.socket, deadline: float) -> None:
        expect = {"seq": 0, "ack_seq": 0, "hello": False}
        while not self._stop.is_set() and time.monotonic() < deadline:
            self.check_keepalive(self.clock.now_s())
            readable, _, _ = select.select([conn], [], [], self.poll_s)
            if not readable:
                continue
            try:
                if not self._handle(conn, expect):
                    return
            except _Reject as err:
                self._beam_off(f"rejected: {err.detail}")
                self._ack(conn, expect, err.seq, err.status, err.detail)
                return
            except (ConnectionError, OSError):
                return

    def _handle(self, conn: socket.socket, expect: dict) -> bool:
        """Read, check and apply one frame; False once the connection is to end."""
        try:
            head = conn.recv(HEADER.size, socket.MSG_PEEK)
            if not head:
                return False  # the driver closed the connection
            head = recv_exact(conn, HEADER.size, time.monotonic() + self.frame_timeout_s)
        except TimeoutError:
            raise _Reject(Status.BAD_FRAME, 0xFFFFFFFF, "incomplete header") from None
        magic, version, msg_type, flags, seq, length = HEADER.unpack(head)
        if magic != MAGIC or flags != 0:
            raise _Reject(Status.BAD_FRAME, 0xFFFFFFFF, "bad magic or flags")
        if version != VERSION:
            raise _Reject(Status.BAD_VERSION, seq, f"version {version}, this scanner speaks {VERSION}")
        if length > self.max_payload:
            raise _Reject(Status.TOO_LARGE, seq, f"payload {length} > {self.max_payload} bytes")
        try:
            rest = recv_exact(conn, length + CRC.size, time.monotonic() + self.frame_timeout_s)
        except TimeoutError:
            raise _Reject(Status.BAD_FRAME, seq, "incomplete frame") from None
        payload, crc = rest[:length], rest[length:]
        if CRC.unpack(crc)[0] != zlib.crc32(head + payload):
            raise _Reject(Status.BAD_CHECKSUM, seq, "checksum mismatch")
        if seq != expect["seq"]:
            raise _Reject(Status.BAD_SEQUENCE, seq, f"sequence {seq}, expected {expect['seq']}")
        expect["seq"] = (seq + 1) & 0xFFFFFFFF
        keep_open = self._apply(msg_type, seq, payload, expect)
        with self._lock:
            self._last_valid_s = self.clock.now_s()
            self.events.append((_type_name(msg_type), seq, "OK"))
            self._changed.notify_all()
        self._ack(conn, expect, seq, Status.OK, "")
        return keep_open

    def _apply(self, msg_type: int, seq: int, payload: bytes, expect: dict) -> bool:
        if msg_type == MsgType.HELLO:
            if expect["hello"] or len(payload) < TIME.size:
                raise _Reject(Status.BAD_PAYLOAD, seq, "HELLO repeated or too short")
            keepalive = TIME.unpack_from(payload)[0]
            if not (math.isfinite(keepalive) and keepalive > 0):
                raise _Reject(Status.BAD_PAYLOAD, seq, f"keepalive {keepalive} s")
            expect["hello"] = True
            with self._lock:
                self.keepalive_s = keepalive
            return True
        if not expect["hello"]:
            raise _Reject(Status.NOT_READY, seq, "HELLO must come first")
        if msg_type == MsgType.PATTERN:
            try:
                _, _, _, peak, spots = unpack_pattern(payload)
            except ProtocolError as err:
                raise _Reject(Status.BAD_PAYLOAD, seq, str(err)) from None
            if (self.peak_power_uw is not None
                    and abs(peak - self.peak_power_uw) > self.peak_power_rtol * self.peak_power_uw):
                raise _Reject(Status.OUT_OF_RANGE, seq, f"pattern computed for a peak power of "
                              f"{peak} uW; this laser gives {self.peak_power_uw} uW")
            self._check_range(spots, seq)
            with self._lock:
                self.spots, self.laser_on = spots.copy(), len(spots) > 0
            return True
        if msg_type in (MsgType.OFF, MsgType.BYE):
            if len(payload) != TIME.size:
                raise _Reject(Status.BAD_PAYLOAD, seq, "OFF/BYE carry one f64 time")
            self._beam_off("OFF" if msg_type == MsgType.OFF else "BYE")
            return msg_type == MsgType.OFF
        raise _Reject(Status.BAD_TYPE, seq, f"message type {msg_type:#04x}")

    def _check_range(self, spots: np.ndarray, seq: int) -> None:
        if len(spots) > self.max_spots:
            raise _Reject(Status.OUT_OF_RANGE, seq, f"{len(spots)} spots > {self.max_spots}")
        if self.bounds_dev is not None and len(spots):
            xy = np.stack([spots["x"], spots["y"]], -1).astype(np.float64)
            b = self.bounds_dev
            if ((xy < b[:, 0]) | (xy > b[:, 1])).any():
                raise _Reject(Status.OUT_OF_RANGE, seq, "spot outside the deflector's range")

    def _ack(self, conn: socket.socket, expect: dict, seq: int, status: int, detail: str) -> None:
        if self.withhold_acks_after is not None and self.acks_sent >= self.withhold_acks_after:
            return
        with self._lock:
            laser_on, n = self.laser_on, len(self.spots)
        frame = encode_frame(MsgType.ACK, expect["ack_seq"], pack_ack(seq, status, laser_on, n, detail))
        expect["ack_seq"] = (expect["ack_seq"] + 1) & 0xFFFFFFFF
        try:
            conn.sendall(frame)
            self.acks_sent += 1
        except OSError:
            pass


def _type_name(msg_type: int) -> str:
    return {MsgType.HELLO: "HELLO", MsgType.PATTERN: "PATTERN", MsgType.OFF: "OFF",
            MsgType.BYE: "BYE"}.get(msg_type, f"{msg_type:#04x}")

