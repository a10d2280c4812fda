"""Laser drivers: the um -> device transform, the memory driver, the recorder and its replay, and
the network stream against the reference scanner and against a misbehaving one (loopback only,
every socket wait bounded)."""

from __future__ import annotations

import json
import logging
import re
import socket
import struct
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

from swarm_rl.rigs.clock import VirtualClock
from swarm_rl.rigs.drivers import (ACK, HEADER, MAGIC, VERSION, DeviceTransform, DriverError,
                                   LateAcknowledgement, LaserDriver, MemoryDriver, MsgType,
                                   ProtocolError, RecordingDriver, ScannerRejected, Status,
                                   StreamDriver, encode_frame, pack_ack, pack_pattern, recv_exact,
                                   replay, replay_onto, unpack_pattern)
from swarm_rl.rigs.scanner_stub import ScannerServer
from swarm_rl.rigs.spots import (PowerLimits, ScannerLimits, SpotConfig, SpotPattern,
                                 build_schedule, spot_pattern)

ACK_S = 0.5  # ack deadline in these tests: generous for a loaded 2-core machine, short to fail fast


def two_robots():
    poses = np.array([[10.0, -20.0, 0.4], [-35.0, 12.0, 2.5]])
    return spot_pattern(poses, np.array([1, 3]), np.ones(2, bool), SpotConfig())


# ---------------------------------------------------------------------------------- transform
MIRROR = DeviceTransform(matrix=((0.02, 0.001), (0.0015, -0.021)), offset_dev=(80.0, 75.0))


def test_device_transform_maps_an_off_axis_point_and_back():
    xy_um = np.array([[30.0, 70.0]])  # not on a symmetry axis: a swapped sign shows
    xy_dev = MIRROR.um_to_dev(xy_um)
    np.testing.assert_allclose(xy_dev, [[80.0 + 0.6 + 0.07, 75.0 + 0.045 - 1.47]], rtol=1e-12)
    np.testing.assert_allclose(MIRROR.dev_to_um(xy_dev), xy_um, rtol=1e-12)  # float rounding


def test_device_transform_fit_recovers_it_and_reports_the_residual():
    rng = np.random.default_rng(0)
    pts_um = rng.uniform(-300, 300, (12, 2))
    fitted = DeviceTransform.fit(pts_um, MIRROR.um_to_dev(pts_um))
    np.testing.assert_allclose(fitted.matrix, MIRROR.matrix, atol=1e-12)  # exact data
    assert fitted.fit_rms_dev < 1e-10
    noisy = DeviceTransform.fit(pts_um, MIRROR.um_to_dev(pts_um) + rng.normal(0, 0.01, (12, 2)))
    assert 0.001 < noisy.fit_rms_dev < 0.02  # residual of 0.01-sigma noise with 6 parameters fitted
    with pytest.raises(ValueError, match="non-collinear"):
        DeviceTransform.fit([[0, 0], [1, 1], [2, 2]], [[0, 0], [1, 1], [2, 2]])


def test_device_transform_bounds_refuse_unreachable_spots():
    t = DeviceTransform(bounds_dev=((-100, 100), (-100, 100)))
    t.um_to_dev([[99.0, -99.0]])
    with pytest.raises(ValueError, match="outside the scanner's range"):
        t.um_to_dev([[50.0, -101.0]])
    with pytest.raises(ValueError, match="invertible"):
        DeviceTransform(matrix=((1, 2), (2, 4)))


def test_device_transform_file_round_trip(tmp_path):
    path = tmp_path / "dev.json"
    fitted = DeviceTransform.fit([[0, 0], [1, 0], [0, 1]], [[5, 5], [6, 5], [5, 4]],
                                 bounds_dev=((0, 10), (0, 10)))
    fitted.save(path)
    assert DeviceTransform.load(path) == fitted
    path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not a swarm_rl device transform"):
        DeviceTransform.load(path)


# ---------------------------------------------------------------------------------- memory
def test_memory_driver_holds_the_realised_pattern_with_its_time():
    clock = VirtualClock(3.0)
    driver = MemoryDriver(clock, transform=MIRROR)
    assert isinstance(driver, LaserDriver) and driver.last_pattern.is_off  # starts off
    pattern = two_robots()
    driver.send(pattern)
    assert driver.sent_at_s == 3.0 and driver.n_sends == 1
    np.testing.assert_allclose(driver.last_pattern.power_uw, pattern.power_uw, rtol=1e-15)  # float64: an ulp
    np.testing.assert_allclose(driver.spots_dev, MIRROR.um_to_dev(pattern.pos_um))
    # 2.7, 1.7, 1.1 uW: whole steps at full amplitude (6, 4, 3), the 1987 spare ones shared
    np.testing.assert_array_equal(driver.schedule.dwell_steps, [6 + 975, 4 + 614, 3 + 397])
    np.testing.assert_allclose(driver.schedule.amplitude, 5.5 / 1000, rtol=1e-2)  # whole steps
    driver.off()
    assert driver.last_pattern.is_off and driver.schedule is None
    driver.close()
    with pytest.raises(DriverError, match="closed"):
        driver.send(pattern)


def test_memory_driver_clamps_with_a_warning(caplog):
    driver = MemoryDriver(VirtualClock(), limits=PowerLimits(max_spot_uw=2.0))
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.drivers"):
        driver.send(two_robots())
    assert driver.last_pattern.power_uw.max() == pytest.approx(2.0)
    assert "clamped" in caplog.text


def test_a_refused_pattern_leaves_the_pattern_in_force_unchanged():
    driver = MemoryDriver(VirtualClock(), device=ScannerLimits(max_spots_per_cycle=2))
    single = SpotPattern([[0.0, 0.0]], [2.7], [0])
    driver.send(single)
    with pytest.raises(ValueError, match="at most 2"):
        driver.send(two_robots())  # 3 spots
    assert driver.last_pattern.n_spots == 1  # what the laser shows now


# ---------------------------------------------------------------------------------- recorder
def test_recorder_replays_every_pattern_with_its_time_bit_for_bit(tmp_path):
    clock = VirtualClock(1.0)
    path = tmp_path / "laser.jsonl"
    with RecordingDriver(path, clock) as rec:
        first = rec.send(two_robots())
        schedules = [rec.schedule]
        clock.advance(0.3)
        second = rec.send(SpotPattern([[1.25, -7.5]], [0.3], [4]))
        schedules.append(rec.schedule)
        clock.advance(0.3)
        rec.off()
    entries = list(replay(path))
    assert [e.event for e in entries] == ["pattern", "pattern", "off", "close"]
    assert [e.t_s for e in entries[:3]] == [1.0, 1.3, 1.6]
    for entry, sent, schedule in zip(entries, (first, second), schedules):
        np.testing.assert_array_equal(entry.pattern.pos_um, sent.pos_um)
        np.testing.assert_array_equal(entry.pattern.power_uw, sent.power_uw)
        np.testing.assert_array_equal(entry.pattern.owner, sent.owner)
        np.testing.assert_array_equal(entry.schedule.dwell_steps, schedule.dwell_steps)
        np.testing.assert_array_equal(entry.schedule.amplitude, schedule.amplitude)
        assert entry.schedule.peak_power_uw == schedule.peak_power_uw == 1000.0
    assert all(e.pattern.is_off and e.schedule is None for e in entries[2:])


def test_recorder_wraps_another_driver_and_replays_onto_one(tmp_path):
    clock = VirtualClock()
    inner = MemoryDriver(clock)
    path = tmp_path / "laser.jsonl"
    rec = RecordingDriver(path, clock, inner=inner)
    rec.send(two_robots())
    assert inner.n_sends == 1 and rec.last_pattern is inner.last_pattern
    rec.close()
    assert inner.closed
    target = MemoryDriver(VirtualClock())
    seen = []
    target_send = target.send
    target.send = lambda p: seen.append((target_send(p), target.schedule))
    assert replay_onto(path, target, target.clock) == 2
    assert len(seen) == 1 and target.last_pattern.is_off
    # the replayed pattern is put in force with the recorded dwell and amplitude, bit for bit
    (recorded,) = [e for e in replay(path) if e.event == "pattern"]
    replayed, schedule = seen[0]
    np.testing.assert_array_equal(replayed.power_uw, recorded.pattern.power_uw)
    np.testing.assert_array_equal(schedule.dwell_steps, recorded.schedule.dwell_steps)
    np.testing.assert_array_equal(schedule.amplitude, recorded.schedule.amplitude)



def test_replay_onto_another_scanner_warns_that_the_schedule_differs(tmp_path, caplog):
    path = tmp_path / "laser.jsonl"
    with RecordingDriver(path, VirtualClock()) as rec:
        rec.send(two_robots())
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.drivers"):
        replay_onto(path, MemoryDriver(VirtualClock()), VirtualClock())
    assert "differs" not in caplog.text  # same ScannerLimits: the same schedule
    other = MemoryDriver(VirtualClock(), device=ScannerLimits(peak_power_uw=800.0))
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.drivers"):
        assert replay_onto(path, other, other.clock) == 2
    assert "replayed schedule differs" in caplog.text


def test_replay_skips_a_truncated_tail_and_rejects_garbage(tmp_path, caplog):
    path = tmp_path / "laser.jsonl"
    with RecordingDriver(path, VirtualClock()) as rec:
        rec.send(two_robots())
    text = path.read_text()
    path.write_text(text + '{"t_s": 5.0, "ev')  # crash mid-write
    with caplog.at_level(logging.WARNING):
        assert [e.event for e in replay(path)] == ["pattern", "close"]
    assert "truncated" in caplog.text
    lines = text.split("\n")
    path.write_text("\n".join([lines[0], '{"t_s": 1, "event": "fire"}', ""]))
    with pytest.raises(ValueError, match=":2: malformed"):
        list(replay(path))
    path.write_text('{"format": "x"}\n')
    with pytest.raises(ValueError, match="header"):
        list(replay(path))
    entry = json.loads(lines[1])
    entry["schedule"]["amplitude"] = [0.5, 1.5, 0.5]  # above full amplitude
    path.write_text("\n".join([lines[0], json.dumps(entry), ""]))
    with pytest.raises(ValueError, match=r":2: malformed.*\(0, 1\]"):
        list(replay(path))


def test_replay_reads_a_version_1_log_without_schedules(tmp_path):
    path = tmp_path / "v1.jsonl"
    path.write_text('{"format": "swarm_rl.laser_log", "version": 1}\n'
                    '{"t_s": 0.5, "event": "pattern", "pos_um": [[1.0, 2.0]], "power_uw": [2.7], '
                    '"owner": [0]}\n')
    (entry,) = replay(path)
    assert entry.pattern.power_uw.tolist() == [2.7] and entry.schedule is None


# ---------------------------------------------------------------------------------- stream
@pytest.fixture
def scanner():
    with ScannerServer(lifetime_s=20.0) as server:
        yield server


def connect(server, **kwargs):
    return StreamDriver(VirtualClock(2.0), server.address[1], ack_timeout_s=ACK_S, **kwargs)


def test_stream_round_trip_puts_the_pattern_on_the_scanner(scanner):
    driver = connect(scanner, transform=MIRROR)
    pattern = two_robots()
    realised = driver.send(pattern)
    assert scanner.laser_on and len(scanner.spots) == 3
    xy_dev = MIRROR.um_to_dev(realised.pos_um).astype(np.float32)
    np.testing.assert_array_equal(scanner.spots["x"], xy_dev[:, 0])
    np.testing.assert_array_equal(scanner.spots["y"], xy_dev[:, 1])
    np.testing.assert_array_equal(scanner.spots["dwell"], driver.schedule.dwell_steps)
    np.testing.assert_array_equal(scanner.spots["a"], driver.schedule.amplitude.astype(np.float32))
    assert 0 < scanner.spots["a"].min() and scanner.spots["a"].max() <= 1
    np.testing.assert_array_equal(scanner.spots["o"], pattern.owner)
    driver.off()
    assert not scanner.laser_on and driver.last_pattern.is_off
    driver.send(pattern)
    driver.close()
    assert scanner.wait_for(lambda s: s.connections_served == 1)
    names = [e[0] for e in scanner.events if e[2] == "OK"]
    assert names == ["HELLO", "PATTERN", "OFF", "PATTERN", "OFF", "BYE"]
    assert [e[1] for e in scanner.events if e[2] == "OK"] == [0, 1, 2, 3, 4, 5]
    assert not scanner.laser_on


def test_stream_carries_the_papers_200_robots_with_their_amplitudes(scanner):
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(0, 600, 200), rng.uniform(0, 700, 200),
                             rng.uniform(-3, 3, 200)])
    pattern = spot_pattern(poses, rng.integers(0, 4, 200), np.ones(200, bool), SpotConfig())
    driver = connect(scanner)
    realised = driver.send(pattern)
    np.testing.assert_allclose(realised.power_uw, pattern.power_uw, rtol=1e-15)  # float64: an ulp
    assert len(scanner.spots) == pattern.n_spots > 250
    shown = (1000.0 * scanner.spots["a"].astype(np.float64) * scanner.spots["dwell"] / 2000)
    np.testing.assert_allclose(shown, pattern.power_uw, rtol=2.0 ** -24 + 1e-15)  # f32 amplitude
    assert scanner.spots["dwell"].sum() <= 2000
    driver.close()


def test_unpack_pattern_names_a_bad_amplitude():
    good = pack_pattern(0.0, build_schedule(SpotPattern([[0.0, 0.0]], [2.7], [0]), ScannerLimits()),
                        np.zeros((1, 2)), SpotPattern([[0.0, 0.0]], [2.7], [0]))
    bad = bytearray(good)
    bad[32 + 12:32 + 16] = struct.pack("<f", 1.5)
    with pytest.raises(ProtocolError, match=r"spot 0 has amplitude 1\.5; it must be finite and in \(0, 1\]"):
        unpack_pattern(bytes(bad))
    assert unpack_pattern(good)[4]["a"][0] == np.float32(0.0027)


def test_driver_warns_when_the_total_clamp_is_above_the_peak_power(caplog):
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.drivers"):
        MemoryDriver(VirtualClock())  # defaults: 600 uW clamp, 1000 uW peak
    assert "exceeds the scanner's peak power" not in caplog.text
    with caplog.at_level(logging.WARNING, logger="swarm_rl.rigs.drivers"):
        MemoryDriver(VirtualClock(), device=ScannerLimits(peak_power_uw=200.0))
    assert "exceeds the scanner's peak power" in caplog.text


def test_stream_late_acknowledgement_raises_and_the_beam_goes_off(caplog):
    with ScannerServer(lifetime_s=20.0, withhold_acks_after=2) as server:  # HELLO, 1 pattern
        driver = connect(server)
        driver.send(two_robots())
        with pytest.raises(LateAcknowledgement, match="within"):
            driver.send(two_robots())
        assert driver.last_pattern.is_off  # the connection is closed: the scanner's beam off
        assert server.wait_for(lambda s: s.connections_served == 1 and not s.laser_on)
        with caplog.at_level(logging.ERROR):
            driver.off()  # nothing to send: already closed
        with pytest.raises(DriverError, match="down"):
            driver.send(two_robots())
        driver.close()


def test_stream_off_from_another_thread_aborts_a_hung_send():
    with ScannerServer(lifetime_s=20.0, withhold_acks_after=2) as server:
        driver = StreamDriver(VirtualClock(), server.address[1], ack_timeout_s=10.0)
        driver.send(two_robots())
        driver.off_wait_s = 0.05  # do not wait the 20 s a hung send may take
        errors = []

        def hung_send():
            try:
                driver.send(two_robots())  # never acknowledged
            except DriverError as err:
                errors.append(err)

        sender = threading.Thread(target=hung_send)
        sender.start()
        assert server.wait_for(lambda s: s.acks_sent == 2 and len(s.events) == 3)  # it arrived
        driver.off()  # e.g. the watchdog thread: the lock is held by the hung send
        sender.join(timeout=5.0)
        assert not sender.is_alive() and errors  # the send failed at once, it did not wait 10 s
        assert driver.last_pattern.is_off
        assert server.wait_for(lambda s: not s.laser_on and s.connections_served == 1)
        driver.close()


def test_stream_scanner_rejection_is_an_error(scanner):
    driver = StreamDriver(VirtualClock(), scanner.address[1], ack_timeout_s=ACK_S,
                          transform=DeviceTransform())
    scanner.bounds_dev = np.array([[-5.0, 5.0], [-5.0, 5.0]])  # this spot is out of its reach
    with pytest.raises(ScannerRejected, match="OUT_OF_RANGE"):
        driver.send(SpotPattern([[20.0, 0.0]], [2.7], [0]))
    assert driver.last_pattern.is_off and not scanner.laser_on


def test_scanner_refuses_a_pattern_computed_for_another_peak_power():
    with ScannerServer(lifetime_s=20.0, peak_power_uw=1005.0) as server:  # within 1 %: accepted
        driver = connect(server)
        driver.send(two_robots())
        assert server.laser_on
        driver.close()
    with ScannerServer(lifetime_s=20.0, peak_power_uw=2000.0) as server:  # twice the driver's
        driver = connect(server)
        with pytest.raises(ScannerRejected, match="OUT_OF_RANGE.*peak power of 1000.0 uW"):
            driver.send(two_robots())
        assert driver.last_pattern.is_off and not server.laser_on
        driver.close()
    with pytest.raises(ValueError, match="peak_power_uw"):
        ScannerServer(peak_power_uw=-1.0)


def test_stream_refuses_a_remote_host_unless_allowed():
    with pytest.raises(ValueError, match="loopback"):
        StreamDriver(VirtualClock(), 9, host="192.0.2.1")
    with pytest.raises(ValueError, match="loopback"):
        ScannerServer(host="0.0.0.0")


PROTOCOL_DOC = Path(__file__).resolve().parents[2] / "docs" / "rig_protocol.md"


def documented_frames() -> list[bytes]:
    """The byte dumps of docs/rig_protocol.md's "A session, byte by byte", in order: each code
    block's lines start with hex byte pairs, then a comment."""
    section = PROTOCOL_DOC.read_text(encoding="utf-8").split("## A session, byte by byte")[1]
    frames = []
    for block in section.split("```")[1::2]:
        data = bytearray()
        for line in block.strip().splitlines():
            for token in line.split():
                if not re.fullmatch(r"[0-9A-F]{2}", token):
                    break
                data.append(int(token, 16))
        frames.append(bytes(data))
    return frames


HELLO_DOC, PATTERN_DOC = documented_frames()


def test_hello_frame_matches_the_documented_bytes():
    assert VERSION == 2
    assert HELLO_DOC[4] == VERSION and len(HELLO_DOC) == 31
    assert encode_frame(MsgType.HELLO, 0, struct.pack("<d", 1.0) + b"lab") == HELLO_DOC
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the documented check value


def test_pattern_frame_matches_the_documented_bytes_and_round_trips():
    pattern = SpotPattern([[0.5, 0.25]], [2.7], [0])  # device transform: identity
    schedule = build_schedule(pattern, ScannerLimits())
    assert schedule.dwell_steps.tolist() == [2000]
    assert schedule.amplitude[0] == pytest.approx(0.0027, rel=1e-15)  # float64 rounding
    realised = pattern.with_powers(schedule.power_uw)
    payload = pack_pattern(1.0, schedule, realised.pos_um, realised)
    assert len(PATTERN_DOC) == 16 + 32 + 24 + 4
    assert encode_frame(MsgType.PATTERN, 1, payload) == PATTERN_DOC
    t_s, cycle, rate, peak, spots = unpack_pattern(payload)
    assert (t_s, cycle, rate, peak) == (1.0, 2000, 100e3, 1000.0)
    assert spots["dwell"].tolist() == [2000] and spots["a"][0] == np.float32(0.0027)
    assert spots["p"][0] == np.float32(2.7) and spots["o"].tolist() == [0]
    # what the scanner shows is what the driver reports as realised, to float32 precision
    assert peak * float(spots["a"][0]) * 2000 / cycle == pytest.approx(realised.power_uw[0],
                                                                       rel=2.0 ** -24)


# ---------------------------------------------------------------------------------- bad scanner
class FakeScanner:
    """Answers the HELLO correctly, then replies to the next message with ``reply(seq)`` bytes."""

    def __init__(self, reply):
        self.reply = reply
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(5.0)
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def read(self, conn):
        import time
        head = recv_exact(conn, HEADER.size, time.monotonic() + 5.0)
        length = struct.unpack_from("<I", head, 12)[0]
        recv_exact(conn, length + 4, time.monotonic() + 5.0)
        return struct.unpack_from("<I", head, 8)[0]

    def run(self):
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        with conn:
            seq = self.read(conn)
            conn.sendall(encode_frame(MsgType.ACK, 0, pack_ack(seq, Status.OK, False, 0)))
            seq = self.read(conn)
            conn.sendall(self.reply(seq))
            conn.settimeout(5.0)
            try:
                conn.recv(1)  # until the driver closes
            except OSError:
                pass

    def close(self):
        self.listener.close()
        self.thread.join(timeout=5.0)


def ack(seq, *, peer_seq=1, status=Status.OK, on=True, n=3, msg_type=MsgType.ACK):
    return encode_frame(msg_type, peer_seq, pack_ack(seq, status, on, n))


def corrupt(frame, offset, value):
    b = bytearray(frame)
    b[offset] = value
    return bytes(b)


BAD_REPLIES = {
    "bad magic": (lambda s: corrupt(ack(s), 0, ord("X")), ProtocolError, "magic"),
    "bad version": (lambda s: encode_frame(MsgType.ACK, 1, pack_ack(s, 0, True, 3), version=1),
                    ProtocolError, "version 1"),  # the previous version: no amplitudes
    "bad checksum": (lambda s: corrupt(ack(s), 20, 0xFF), ProtocolError, "checksum"),
    "oversized": (lambda s: HEADER.pack(MAGIC, VERSION, MsgType.ACK, 0, 1, 1 << 20), ProtocolError,
                  "exceeds the limit"),
    "wrong type": (lambda s: ack(s, msg_type=MsgType.PATTERN), ProtocolError, "expected an ACK"),
    "out of order scanner seq": (lambda s: ack(s, peer_seq=7), ProtocolError, "scanner sequence 7"),
    "ack for another message": (lambda s: ack(s + 5), ProtocolError, "expected 1"),
    "short ack": (lambda s: encode_frame(MsgType.ACK, 1, b"\x01\x00"), ProtocolError, "shorter"),
    "other pattern in force": (lambda s: ack(s, n=1), ProtocolError, "1 spots"),
    "error status": (lambda s: ack(s, status=Status.BAD_PAYLOAD, on=False), ScannerRejected,
                     "BAD_PAYLOAD"),
    "connection dropped": (lambda s: b"", LateAcknowledgement, "within"),
}


@pytest.mark.parametrize("case", sorted(BAD_REPLIES))
def test_stream_rejects_malformed_acknowledgements(case):
    reply, error, match = BAD_REPLIES[case]
    fake = FakeScanner(reply)
    try:
        driver = StreamDriver(VirtualClock(), fake.listener.getsockname()[1], ack_timeout_s=ACK_S)
        with pytest.raises(error, match=match):
            driver.send(two_robots())
        assert driver.last_pattern.is_off
        with pytest.raises(DriverError, match="down"):  # no second try on a broken stream
            driver.send(two_robots())
        driver.close()
    finally:
        fake.close()


# ---------------------------------------------------------------------------------- bad driver
class RawClient:
    """Speaks bytes to the reference scanner: a correct HELLO and PATTERN, then whatever comes."""

    def __init__(self, server):
        import time
        self.time = time
        self.sock = socket.create_connection(server.address, timeout=5.0)
        self.seq = 0
        assert self.request(MsgType.HELLO, struct.pack("<d", 1.0))[1] == Status.OK

    def raw(self, data):
        self.sock.sendall(data)
        head = recv_exact(self.sock, HEADER.size, self.time.monotonic() + 5.0)
        length = struct.unpack_from("<I", head, 12)[0]
        body = recv_exact(self.sock, length + 4, self.time.monotonic() + 5.0)
        assert zlib.crc32(head + body[:-4]) == struct.unpack("<I", body[-4:])[0]
        return ACK.unpack_from(body)  # acked_seq, status, laser_on, reserved, n_spots

    def request(self, msg_type, payload, seq=None):
        seq = self.seq if seq is None else seq
        self.seq += 1
        return self.raw(encode_frame(msg_type, seq, payload))

    def closed_by_peer(self):
        self.sock.settimeout(5.0)
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:  # closed with our unread bytes in its buffer
            return True


def pattern_payload(n=1, dwell=2000, x=0.5, amplitude=0.0027):
    head = struct.pack("<dIIdd", 1.0, 2000, n, 100e3, 1000.0)
    return head + b"".join(struct.pack("<ffIffi", x, 0.25, dwell, amplitude, 2.7, i)
                           for i in range(n))


def test_pattern_payload_here_is_the_documented_layout():
    assert pattern_payload() == PATTERN_DOC[16:-4]


BAD_MESSAGES = {
    "bad magic": (lambda c: c.raw(corrupt(encode_frame(MsgType.OFF, c.seq, b"\0" * 8), 1, 0)),
                  Status.BAD_FRAME),
    "bad version": (lambda c: c.raw(encode_frame(MsgType.OFF, c.seq, b"\0" * 8, version=9)),
                    Status.BAD_VERSION),
    "version 1 pattern": (lambda c: c.raw(encode_frame(MsgType.PATTERN, c.seq, pattern_payload(),
                                                       version=1)), Status.BAD_VERSION),
    "bad checksum": (lambda c: c.raw(corrupt(encode_frame(MsgType.OFF, c.seq, b"\0" * 8), 18, 1)),
                     Status.BAD_CHECKSUM),
    "oversized": (lambda c: c.raw(HEADER.pack(MAGIC, VERSION, MsgType.PATTERN, 0, c.seq, 1 << 24)),
                  Status.TOO_LARGE),
    "out of order": (lambda c: c.request(MsgType.OFF, b"\0" * 8, seq=c.seq + 1), Status.BAD_SEQUENCE),
    "replayed": (lambda c: c.request(MsgType.OFF, b"\0" * 8, seq=c.seq - 1), Status.BAD_SEQUENCE),
    "unknown type": (lambda c: c.request(0x42, b""), Status.BAD_TYPE),
    "ack from the driver": (lambda c: c.request(MsgType.ACK, pack_ack(0, 0, False, 0)), Status.BAD_TYPE),
    "size mismatch": (lambda c: c.request(MsgType.PATTERN, pattern_payload(2)[:-3]), Status.BAD_PAYLOAD),
    "dwell over the cycle": (lambda c: c.request(MsgType.PATTERN, pattern_payload(1, dwell=5000)),
                             Status.BAD_PAYLOAD),
    "nan position": (lambda c: c.request(MsgType.PATTERN, pattern_payload(x=float("nan"))),
                     Status.BAD_PAYLOAD),
    "nan amplitude": (lambda c: c.request(MsgType.PATTERN, pattern_payload(amplitude=float("nan"))),
                      Status.BAD_PAYLOAD),
    "inf amplitude": (lambda c: c.request(MsgType.PATTERN, pattern_payload(amplitude=float("inf"))),
                      Status.BAD_PAYLOAD),
    "zero amplitude": (lambda c: c.request(MsgType.PATTERN, pattern_payload(amplitude=0.0)),
                       Status.BAD_PAYLOAD),
    "negative amplitude": (lambda c: c.request(MsgType.PATTERN, pattern_payload(amplitude=-0.5)),
                           Status.BAD_PAYLOAD),
    "amplitude above 1": (lambda c: c.request(MsgType.PATTERN, pattern_payload(amplitude=1.0001)),
                          Status.BAD_PAYLOAD),
    "v1 spot records": (lambda c: c.request(MsgType.PATTERN, pattern_payload()[:-4]),
                        Status.BAD_PAYLOAD),  # 20-byte records of version 1: size mismatch
    "out of range": (lambda c: c.request(MsgType.PATTERN, pattern_payload(x=500.0)),
                     Status.OUT_OF_RANGE),
    "second hello": (lambda c: c.request(MsgType.HELLO, struct.pack("<d", 1.0)), Status.BAD_PAYLOAD),
}


@pytest.mark.parametrize("case", sorted(BAD_MESSAGES))
def test_scanner_rejects_malformed_messages_and_switches_off(case):
    send, status = BAD_MESSAGES[case]
    with ScannerServer(lifetime_s=20.0, bounds_dev=((-100, 100), (-100, 100))) as server:
        client = RawClient(server)
        assert client.request(MsgType.PATTERN, pattern_payload())[1:3] == (Status.OK, 1)
        assert server.laser_on
        reply = send(client)
        assert reply[1] == status and reply[2] == 0  # error status, beam off
        assert client.closed_by_peer()
        assert not server.laser_on
        client.sock.close()


def test_scanner_wants_hello_first_and_keeps_alive_on_its_clock():
    clock = VirtualClock()
    with ScannerServer(lifetime_s=20.0, clock=clock) as server:
        sock = socket.create_connection(server.address, timeout=5.0)
        client = RawClient.__new__(RawClient)
        import time
        client.time, client.sock, client.seq = time, sock, 0
        assert client.request(MsgType.PATTERN, pattern_payload())[1] == Status.NOT_READY
        sock.close()
        client = RawClient(server)  # HELLO with keepalive 1 s
        client.request(MsgType.PATTERN, pattern_payload())
        assert server.laser_on
        clock.advance(0.9)
        assert not server.check_keepalive(clock.now_s()) and server.laser_on
        clock.advance(0.2)
        server.check_keepalive(clock.now_s())  # (or the server's own poll got there first)
        assert not server.laser_on and ("keepalive expired", -1, "OFF") in server.events
        client.sock.close()


def test_scanner_switches_off_when_the_connection_drops():
    with ScannerServer(lifetime_s=20.0) as server:
        client = RawClient(server)
        client.request(MsgType.PATTERN, pattern_payload())
        assert server.laser_on
        client.sock.close()
        assert server.wait_for(lambda s: s.connections_served == 1)
        assert not server.laser_on
