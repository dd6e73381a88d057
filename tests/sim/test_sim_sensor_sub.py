"""The simulated sensor sub: its wire protocol on a real pty, its faults, and its physics.

The serial tests read the pty with pyserial and parse frames with code written here from
``docs/sensor-sub-protocol.md`` (offsets, scales, a bitwise CRC), not with the simulator's
own encoder, so they check the documented layout.  They wait on data with deadlines in
simulated time: the simulator and the test's reader share the lock-step clock (the reader
tells it which bytes it has taken), so every run sees the same frames at the same instants.
Two tests are about wall time and marked ``realtime`` (at speed 50 on a ``SimClock``).
The physics tests call ``SensorPhysics`` directly.
"""

from __future__ import annotations

import datetime as dt
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import serial
from helpers.oracle import crc16, sensor_frame

from bench.clock import Clock, LockstepClock
from bench.geomag import LAB_LAT_DEG, LAB_LON_DEG, ReferenceField, model_field
from bench.reference import survey
from sim_drivers import sensor_protocol as sp
from sim_drivers.clock import SimClock
from sim_drivers.physics import STANDARD_GRAVITY, SensorErrors, body_to_earth, rot_x, rot_z
from sim_drivers.sensor_physics import (
    AccelErrors,
    Magnet,
    Mounting,
    Quantisation,
    SensorPhysics,
    Thermal,
)
from sim_drivers.sensor_sub import SensorSubSimulator

REF = ReferenceField(total_uT=52.84, dip_deg=53.83, declination_deg=-5.44, source="test")
SPEED = 50.0  # the real-time tests' SimClock
DEADLINE_S = 60.0  # simulated seconds (wall for the real-time tests); only a hang reaches it

# --- the protocol as documented, written independently of sim_drivers ------------------

SYNC = b"\xa5\x5a"
DATA, PING, IDENTIFY, START, STOP, SET_RATE = 0x01, 0x10, 0x11, 0x12, 0x13, 0x14
PONG, IDENTITY, STARTED, STOPPED, RATE_SET, ERROR = 0x90, 0x91, 0x92, 0x93, 0x94, 0xE0
LENGTHS = {DATA: 40, PING: 1, IDENTIFY: 1, START: 1, STOP: 1, SET_RATE: 3, PONG: 8,
           IDENTITY: 38, STARTED: 8, STOPPED: 8, RATE_SET: 8, ERROR: 3}
DATA_FMT = struct.Struct("<IQ3i3ihH")  # seq, t_us, G (1e-6 m/s²), B (nT), temp (0.01 °C), status
STATE_FMT = struct.Struct("<BBHI")  # token, streaming, rate, next_seq
STREAM_START, RATE_CHANGED, WARMING_UP = 0x0010, 0x0008, 0x0001


frame = sensor_frame  # the document's frame, from the independent oracle


def data_fields(payload: bytes) -> dict:
    seq, t_us, gx, gy, gz, bx, by, bz, temp, status = DATA_FMT.unpack(payload)
    return {"seq": seq, "t_us": t_us, "g": np.array([gx, gy, gz]) * 1e-6,
            "b": np.array([bx, by, bz]) * 1e-3, "temp_c": temp * 0.01, "status": status}


class RawReader:
    """A pyserial port plus a resynchronising parser, as the doc tells a host to write one.

    A thread reads the port; on the lock-step ``clock`` it tells the line's channels what
    it sent and took (after parsing it), so simulated time waits for the bytes in flight,
    and ``until`` waits on that clock."""

    def __init__(self, path: str, clock: Clock) -> None:
        self.ser = serial.Serial(path, 115200, timeout=0.02)
        self.clock = clock
        self.buf = bytearray()
        self.pending: list[tuple[int, bytes]] = []  # parsed, not yet handed out
        self.crc_failures = 0
        self.bad_headers = 0
        self.error: BaseException | None = None
        self._to_host = clock.channel(f"{path}:to-host")
        self._to_device = clock.channel(f"{path}:to-device")
        self._to_host.reset()  # what was on the line before the port opened is not owed
        self._cond = clock.condition()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, daemon=True)
        self._thread.start()

    def send(self, ftype: int, payload: bytes) -> None:
        self.write(frame(ftype, payload))

    def write(self, data: bytes) -> None:
        self._to_device.sent(len(data))
        self.ser.write(data)

    def close(self) -> None:
        self._closing.set()
        self._thread.join(2.0)
        self.ser.close()

    def until(self, done: Callable[[list[tuple[int, bytes]]], bool],
              timeout: float = DEADLINE_S) -> list[tuple[int, bytes]]:
        """Frames taken one by one until ``done(frames)``; fails at the deadline."""
        got: list[tuple[int, bytes]] = []
        deadline = self.clock.now() + timeout
        with self._cond:
            while not done(got):
                while not self.pending:
                    if self.error is not None:
                        raise self.error
                    remaining = deadline - self.clock.now()
                    assert remaining > 0, f"timed out after {len(got)} frames"
                    self._cond.wait(remaining)
                got.append(self.pending.pop(0))
        return got

    def data_until(self, n: int) -> list[dict]:
        frames = self.until(lambda f: sum(t == DATA for t, _ in f) >= n)
        return [data_fields(p) for t, p in frames if t == DATA]

    def reply(self, ftype: int) -> tuple[list[tuple[int, bytes]], bytes]:
        """(frames before it, payload of the first frame of type ``ftype``)."""
        frames = self.until(lambda f: bool(f) and f[-1][0] == ftype)
        return frames[:-1], frames[-1][1]

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:  # what has arrived, as soon as a byte has (a read of n waits for n)
                data = self.ser.read(1)
                data += self.ser.read(self.ser.in_waiting) if data else b""
            except (serial.SerialException, OSError, TypeError) as exc:
                with self._cond:
                    self.error = exc
                    self._cond.notify_all()
                return
            if not data:
                continue
            with self._cond:
                self.buf += data
                self.pending += self._parse()
                self._cond.notify_all()
            self._to_host.received(len(data))  # handled: a lock-step clock may move on

    def _parse(self) -> list[tuple[int, bytes]]:
        out, buf = [], self.buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                del buf[:len(buf) - (buf[-1:] == b"\xa5")]
                return out
            del buf[:i]
            if len(buf) < 4:
                return out
            ftype, n = buf[2], buf[3]
            if n > 64 or LENGTHS.get(ftype, n) != n:
                self.bad_headers += 1
                del buf[:1]
                continue
            if len(buf) < n + 6:
                return out
            if crc16(bytes(buf[:n + 4])) != buf[n + 4] | buf[n + 5] << 8:
                self.crc_failures += 1
                del buf[:1]
                continue
            out.append((ftype, bytes(buf[4:n + 4])))
            del buf[:n + 6]


class ConstantRate:
    """A fake turntable: constant rate about the outer axis, fixed inner angle."""

    def __init__(self, rate_deg_s: float = 6.0, inner_deg: float = 0.0) -> None:
        self.rate_deg_s, self.inner_deg = rate_deg_s, inner_deg

    def angles_at(self, sim_t: float) -> tuple[float, float]:
        return (self.rate_deg_s * sim_t) % 360.0, self.inner_deg


@pytest.fixture
def make_sub() -> Iterator[Callable[..., tuple[SensorSubSimulator, RawReader]]]:
    """Simulated subs and raw readers on one lock-step clock (``real_time=True``: on a
    ``SimClock`` at speed 50 instead)."""
    lockstep = LockstepClock()
    made: list[tuple[SensorSubSimulator, RawReader]] = []

    def make(rate_hz: int = 20, seed: int = 0, table: ConstantRate | None = None,
             real_time: bool = False, **kwargs: object) -> tuple[SensorSubSimulator, RawReader]:
        clock: Clock = SimClock(SPEED) if real_time else lockstep
        sim = SensorSubSimulator(clock, table or ConstantRate(),
                                 SensorPhysics(reference=REF, seed=seed), rate_hz=rate_hz,
                                 seed=seed, **kwargs)
        reader = RawReader(sim.start(), clock)
        made.append((sim, reader))
        return sim, reader

    with lockstep.actor():
        yield make
        for sim, reader in made:
            reader.close()
            sim.stop()


def seq_gaps(seqs: list[int]) -> int:
    return sum((b - a - 1) % 2**32 for a, b in zip(seqs, seqs[1:], strict=False))


# --- protocol module -----------------------------------------------------------------

def test_crc_matches_the_standard_check_value_and_a_bitwise_crc():
    assert sp.crc16_modbus(b"123456789") == 0x4B37 == crc16(b"123456789")
    data = np.random.default_rng(3).integers(0, 256, 500, dtype=np.uint8).tobytes()
    assert sp.crc16_modbus(data) == crc16(data)


def test_data_frame_bytes_sit_at_the_documented_offsets():
    raw = sp.encode_data(0xDEADBEEF, 123_456_789_012, [0.0123, -9.80665, 1.5],
                         [45.06, -26.12, 49.42], 29.87, sp.Status.WARMING_UP)
    assert len(raw) == 46 and raw[:4] == bytes((0xA5, 0x5A, 0x01, 40))
    assert struct.unpack_from("<H", raw, 44)[0] == crc16(raw[:44])
    f = data_fields(raw[4:44])
    assert (f["seq"], f["t_us"], f["status"]) == (0xDEADBEEF, 123_456_789_012, WARMING_UP)
    assert struct.unpack_from("<3i3ih", raw, 16) == (12300, -9806650, 1500000, 45060, -26120,
                                                      49420, 2987)
    back = sp.decode_data(raw[4:44])
    np.testing.assert_allclose(back.b_uT, [45.06, -26.12, 49.42], atol=1e-12)


def test_set_rate_command_matches_the_documented_example():
    raw = sp.encode_command(sp.FrameType.SET_RATE, token=7, rate_hz=50)
    assert raw[:7] == bytes.fromhex("a55a1403073200") and raw == frame(SET_RATE, b"\x07\x32\x00")


def test_parser_resynchronises_after_garbage_and_corrupted_frames():
    good = [sp.encode_data(k, 1000 * k, [0, 0, 9.8], [1, 2, 3], 25.0) for k in range(4)]
    bad_crc = bytearray(good[1])
    bad_crc[20] ^= 0x10
    bad_len = bytearray(good[2])
    bad_len[3] = 200  # a length byte hit by noise must not swallow the next frame
    stream = b"\x00\xa5\xff" + good[0] + bytes(bad_crc) + b"\xa5\x5a" + bytes(bad_len) + good[3]
    parser = sp.FrameParser()
    frames = [f for i in range(0, len(stream), 7) for f in parser.feed(stream[i:i + 7])]
    assert [sp.decode_data(f.payload).seq for f in frames] == [0, 3]
    assert parser.crc_errors == 1 and parser.bad_headers >= 2


# --- the device on a pty -------------------------------------------------------------

def test_streamed_frames_pass_crc_with_consecutive_seq_and_exact_timestamps(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x05")
    before, payload = rd.reply(STARTED)
    assert before == []
    assert STATE_FMT.unpack(payload) == (5, 1, 20, 0)
    frames = rd.data_until(200)
    assert rd.crc_failures == rd.bad_headers == 0
    seqs = [f["seq"] for f in frames]
    assert seqs == list(range(len(frames)))
    assert set(np.diff([f["t_us"] for f in frames])) == {50_000}
    assert [bool(f["status"] & STREAM_START) for f in frames[:3]] == [True, False, False]
    g = np.array([f["g"] for f in frames])
    np.testing.assert_allclose(g.mean(axis=0), [0, 0, STANDARD_GRAVITY], atol=0.01)
    b_raw = np.array([f["b"] for f in frames])
    b_total = np.linalg.norm(b_raw, axis=1)
    assert np.all((b_total > 20) & (b_total < 120))
    assert all(20.0 < f["temp_c"] < 31.0 for f in frames)


def test_identify_and_ping_replies_and_no_data_before_start(make_sub):
    sim, rd = make_sub(seed=7)
    sim.clock.sleep(1.0)  # 20 periods in which nothing may be sent
    rd.send(IDENTIFY, b"\x2a")
    before, payload = rd.reply(IDENTITY)
    assert before == []
    token, model, serial_no, firmware, version = struct.unpack("<B16s12s8sB", payload)
    assert (token, version) == (0x2A, 2)
    assert [s.rstrip(b"\0") for s in (model, serial_no, firmware)] == [
        b"MAGSUB-3X", b"SIM-000007", b"2.0.0"]
    rd.send(PING, b"\x09")
    before, payload = rd.reply(PONG)
    assert before == [] and STATE_FMT.unpack(payload) == (9, 0, 20, 0)


def test_every_command_is_answered_while_streaming_fast(make_sub):
    """Each PING gets its own PONG between the data frames at 100 Hz (the 20 ms the page
    promises is a wall-clock figure: benchmarks/sensor_reply_latency.py measures it)."""
    sim, rd = make_sub(rate_hz=100)
    rd.send(START, b"\x00")
    rd.reply(STARTED)
    for token in range(1, 31):
        rd.send(PING, bytes((token,)))
        _, payload = rd.reply(PONG)
        assert payload[0] == token


def test_stop_ends_the_stream_and_start_resumes_the_sequence(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x01")
    first = rd.data_until(30)
    rd.send(STOP, b"\x02")
    before, payload = rd.reply(STOPPED)
    seqs = [f["seq"] for f in first] + [data_fields(p)["seq"] for t, p in before if t == DATA]
    next_seq = STATE_FMT.unpack(payload)[3]
    assert STATE_FMT.unpack(payload) == (2, 0, 20, seqs[-1] + 1)
    sim.clock.sleep(1.0)
    rd.send(PING, b"\x03")
    before, _ = rd.reply(PONG)
    assert before == []  # nothing after STOPPED
    rd.send(START, b"\x04")
    rd.reply(STARTED)
    resumed = rd.data_until(3)
    assert resumed[0]["seq"] == next_seq and resumed[0]["status"] & STREAM_START
    assert resumed[0]["t_us"] - first[-1]["t_us"] >= 1_000_000  # the second slept after STOP


def test_set_rate_changes_the_timestamp_step_and_rejects_invalid_rates(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x01")
    old = rd.data_until(10)
    rd.send(SET_RATE, b"\x02" + struct.pack("<H", 50))
    before, payload = rd.reply(RATE_SET)
    assert STATE_FMT.unpack(payload)[:3] == (2, 1, 50)
    old += [data_fields(p) for t, p in before if t == DATA]
    new = rd.data_until(20)
    assert new[0]["status"] & RATE_CHANGED and not new[1]["status"] & RATE_CHANGED
    assert new[0]["seq"] == old[-1]["seq"] + 1
    assert set(np.diff([f["t_us"] for f in [old[-1], *new]])) == {20_000}
    assert sim.rate_hz == 50

    rd.send(SET_RATE, b"\x03" + struct.pack("<H", 7))
    _, payload = rd.reply(ERROR)
    assert tuple(payload) == (3, SET_RATE, 0x03)  # token, command, INVALID_RATE
    later = rd.data_until(10)
    assert set(np.diff([f["t_us"] for f in later])) == {20_000}
    rd.send(PING, b"\x04")
    _, payload = rd.reply(PONG)
    assert STATE_FMT.unpack(payload)[2] == 50


def test_unknown_commands_and_bad_lengths_get_error_replies(make_sub):
    sim, rd = make_sub()
    rd.send(0x1F, b"\x11")
    _, payload = rd.reply(ERROR)
    assert tuple(payload) == (0x11, 0x1F, 0x01)  # UNKNOWN_COMMAND
    rd.send(SET_RATE, b"\x12")
    _, payload = rd.reply(ERROR)
    assert tuple(payload) == (0x12, SET_RATE, 0x02)  # BAD_LENGTH
    bad = bytearray(frame(PING, b"\x13"))
    bad[-1] ^= 0xFF
    rd.write(bytes(bad))  # bad CRC: ignored, no reply
    rd.send(PING, b"\x14")
    before, payload = rd.reply(PONG)
    assert before == [] and payload[0] == 0x14
    c = sim.counters()
    assert (c.commands, c.command_errors, c.command_crc_errors) == (2, 2, 1)


def test_a_host_frame_of_the_data_type_is_an_unknown_command_and_reply_types_are_ignored(
        make_sub):
    sim, rd = make_sub()
    rd.send(DATA, bytes((0x21,)) + bytes(39))  # 0x01 is below 0x80 and no command
    before, payload = rd.reply(ERROR)
    assert before == [] and tuple(payload) == (0x21, DATA, 0x01)  # UNKNOWN_COMMAND
    rd.send(PONG, STATE_FMT.pack(0x22, 0, 20, 0))  # a reply type echoed back: no reply
    rd.send(PING, b"\x23")
    before, payload = rd.reply(PONG)
    assert before == [] and payload[0] == 0x23
    c = sim.counters()
    assert (c.commands, c.command_errors) == (1, 1)


@pytest.mark.parametrize("false_header", [bytes((0xA5, 0x5A, 0x20, 64)),  # unknown, 70 bytes
                                          bytes((0xA5, 0x5A, START, 64))])  # START, bad length
def test_a_false_header_does_not_hold_back_the_next_command(make_sub, false_header):
    """The device would otherwise wait for the bytes the false length claims, and the PING
    after it would stay unanswered until the host sent that many more."""
    sim, rd = make_sub()
    rd.write(false_header + frame(PING, b"\x31"))
    before, payload = rd.reply(PONG)
    assert before == [] and STATE_FMT.unpack(payload) == (0x31, 0, 20, 0)
    rd.send(PING, b"\x32")  # and the false header is gone for good: no reply for it later
    before, payload = rd.reply(PONG)
    assert before == [] and payload[0] == 0x32 and not sim.streaming
    c = sim.counters()
    assert (c.commands, c.command_errors, c.command_crc_errors) == (2, 0, 0)


def test_a_reset_restarts_sequence_and_clock_and_streams_on_without_started(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x01")
    rd.reply(STARTED)
    old = rd.data_until(20)
    sim.reset()
    frames = rd.until(lambda f: any(t == DATA and data_fields(p)["seq"] == 3 and
                                    data_fields(p)["t_us"] < old[-1]["t_us"] for t, p in f))
    assert all(t == DATA for t, _ in frames)  # no STARTED, no other reply
    data = old + [data_fields(p) for _, p in frames]
    k = next(i for i in range(1, len(data)) if data[i]["seq"] < data[i - 1]["seq"])
    new = data[k:]
    assert [f["seq"] for f in data[:k]] == list(range(k))
    assert [f["seq"] for f in new] == [0, 1, 2, 3]
    assert new[0]["t_us"] == 1 and new[0]["status"] & STREAM_START  # 1 µs after the reset
    assert set(np.diff([f["t_us"] for f in new])) == {50_000}
    assert sim.counters().resets == 1 and sim.streaming


def test_dropped_bytes_shorten_frames_and_are_counted(make_sub):
    sim, rd = make_sub(byte_drop_probability=2e-3)
    rd.send(START, b"\x01")  # replies lose bytes too: send again until STARTED comes
    while True:
        try:
            rd.until(lambda f: bool(f) and f[-1][0] == STARTED, timeout=0.5)
            break
        except AssertionError:
            rd.send(START, b"\x01")
    frames = rd.data_until(400)
    c = sim.counters()
    assert c.bytes_dropped > 10 and rd.crc_failures > 0
    assert len(frames) < c.frames_sent  # a frame one byte short fails its CRC (or worse)


def test_forged_and_injected_frames_go_on_the_line_between_frames(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x01")
    first = rd.data_until(5)
    seq, t_us = sim.forge_data(seq_offset=2**30, m_uT=(1.46e6, 0.0, 0.0), temp_c=-300.0)
    sim.inject(b"\x00\xa5\x5a")  # line noise and a false sync
    later = rd.data_until(20)
    forged = [f for f in later if f["seq"] == seq]
    assert len(forged) == 1 and forged[0]["t_us"] == t_us
    np.testing.assert_allclose(forged[0]["b"], [1.46e6, 0.0, 0.0])
    assert forged[0]["temp_c"] == pytest.approx(-300.0)
    real = [f["seq"] for f in first + later if f["seq"] != seq]
    assert real == list(range(len(real)))  # the real stream goes on around them
    [after] = [f for f in first + later if f["seq"] == seq - 2**30]
    assert after["t_us"] == t_us  # its time is the next real frame's (t_offset_us=0)


def test_dropped_frames_counted_by_the_host_equal_the_simulator_counter(make_sub):
    sim, rd = make_sub(drop_probability=0.1)
    rd.send(START, b"\x01")
    frames = rd.until(lambda f: sum(t == DATA for t, _ in f) >= 300)
    rd.send(STOP, b"\x02")
    frames += rd.until(lambda f: bool(f) and f[-1][0] == STOPPED)
    seqs = [data_fields(p)["seq"] for t, p in frames if t == DATA]
    next_seq = STATE_FMT.unpack(frames[-1][1])[3]
    host_lost = seqs[0] + seq_gaps(seqs) + (next_seq - seqs[-1] - 1)
    c = sim.counters()
    assert c.frames_dropped > 10
    assert host_lost == c.frames_dropped
    assert len(seqs) == c.frames_sent and next_seq == c.frames_sampled


def test_corrupted_bytes_are_caught_by_the_crc_and_no_good_frame_is_lost(make_sub):
    sim, rd = make_sub()
    rd.send(START, b"\x01")
    frames = rd.until(lambda f: bool(f) and f[-1][0] == STARTED)
    sim.set_corruption(2e-3)
    frames += rd.until(lambda f: sum(t == DATA for t, _ in f) >= 400)
    sim.set_corruption(0.0)
    rd.send(STOP, b"\x01")
    frames += rd.until(lambda f: bool(f) and f[-1][0] == STOPPED)
    good = [data_fields(p)["seq"] for t, p in frames if t == DATA]
    c = sim.counters()
    assert c.bytes_corrupted >= c.frames_corrupted > 5
    assert rd.crc_failures > 0
    assert len(good) == c.frames_sent - c.frames_corrupted
    assert seq_gaps(good) + good[0] + (STATE_FMT.unpack(frames[-1][1])[3] - good[-1] - 1) \
        == c.frames_corrupted


@pytest.mark.realtime
def test_unplug_makes_the_host_read_fail_and_replug_resumes_the_stream(make_sub):
    """How promptly the host's read fails is wall time: on a SimClock at speed 50."""
    sim, rd = make_sub(autostart=True, real_time=True)
    before = rd.data_until(20)
    old_path = sim.port
    t0 = time.monotonic()
    sim.unplug()
    with pytest.raises(serial.SerialException):
        rd.until(lambda frames: False)  # what came before, then the failed read
    assert time.monotonic() - t0 < 1.0
    assert sim.port is None
    sim.clock.sleep_until(sim.clock.now() + 1.0)  # the sub samples on with the cable out
    new_path = sim.replug()
    assert new_path != old_path
    rd2 = RawReader(new_path, sim.clock)
    try:
        after = rd2.data_until(5)
    finally:
        rd2.close()
    c = sim.counters()
    assert c.frames_unplugged >= 19
    assert after[0]["seq"] - before[-1]["seq"] - 1 >= c.frames_unplugged
    assert seq_gaps([f["seq"] for f in after]) == 0
    assert c.frames_sampled == c.frames_sent + c.frames_dropped + c.frames_unplugged


def test_sequence_number_wraps_at_32_bits(make_sub):
    sim, rd = make_sub(first_seq=2**32 - 3)
    rd.send(START, b"\x01")
    seqs = [f["seq"] for f in rd.data_until(6)]
    assert seqs[:6] == [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 2]


def test_streams_at_100_hz_without_losing_a_frame(make_sub):
    """Every frame, on its 10 ms step, nothing overrun (how fast the simulator can go in
    wall time is benchmarks/sim_revolution.py's figure)."""
    sim, rd = make_sub(rate_hz=100)
    rd.send(START, b"\x01")
    frames = rd.data_until(500)
    assert [f["seq"] for f in frames] == list(range(len(frames)))
    assert set(np.diff([f["t_us"] for f in frames])) == {10_000}
    assert sim.counters().bytes_overrun == 0


def test_stuck_axis_freezes_one_magnetometer_axis(make_sub):
    sim, rd = make_sub(autostart=True, table=ConstantRate(rate_deg_s=60.0))
    rd.data_until(5)
    sim.stick_axis(0)
    rd.send(PING, b"\x01")
    rd.reply(PONG)  # frames after the reply were sampled after the fault
    frames = rd.data_until(100)
    b = np.array([f["b"] for f in frames])
    assert np.ptp(b[:, 0]) == 0.0 and np.ptp(b[:, 1]) > 5.0
    assert rd.crc_failures == 0


# --- physics -------------------------------------------------------------------------

def random_angles(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return np.sort(rng.uniform(0, 100, n)), rng.uniform(0, 360, n), rng.uniform(-90, 90, n)


def test_default_reference_is_the_model_at_the_lab_today():
    assert SensorPhysics().reference == model_field(LAB_LAT_DEG, LAB_LON_DEG, 0.0,
                                                   dt.date.today())


def test_true_K_and_b_recover_the_reference_magnitude_and_dip_on_every_sample():
    phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(roll_deg=37.0))
    t, outer, inner = random_angles(500)
    r = phys.sample(t, outer, inner)
    B = phys.errors.field_from_raw(r.m_uT)
    np.testing.assert_allclose(np.linalg.norm(B, axis=1), REF.total_uT, rtol=1e-9)
    np.testing.assert_allclose(survey.dip_deg(r.g_ms2, B), REF.dip_deg, rtol=1e-9)
    assert np.max(np.abs(r.m_uT - B)) > 5.0  # the raw reading really is distorted


def test_default_mounting_is_body_to_earth_and_stands_the_sub_vertical():
    phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(roll_deg=25.0))
    _, outer, inner = random_angles(50)
    np.testing.assert_allclose(phys.attitude(outer, inner), body_to_earth(inner, outer, 25.0),
                               atol=1e-13)  # two compositions of rotations: a few ulp of 1
    outer = np.linspace(0, 360, 13)
    r = phys.sample(np.linspace(0, 1, 13), outer, 0.0)
    np.testing.assert_allclose(r.G_true_ms2, np.tile([0, 0, STANDARD_GRAVITY], (13, 1)),
                               atol=1e-12)
    # turning the outer axis turns the sub about its own z: Bz fixed, Bxy rotates
    np.testing.assert_allclose(r.B_true_uT[:, 2], r.B_true_uT[0, 2], atol=1e-12)
    heading = survey.paper_heading_deg(r.B_true_uT)
    np.testing.assert_allclose(survey.angle_diff_deg(heading - heading[0], outer), 0.0,
                               atol=1e-9)


def test_survey_recovers_inclination_and_magnetic_azimuth_from_table_angles():
    outer = np.tile(np.arange(0, 360, 30.0), 5)
    inner = np.repeat([20.0, 45.0, 90.0, 120.0, 160.0], 12)
    t = np.arange(outer.size) * 0.1
    for bearing, expected_az in ((0.0, outer - REF.declination_deg), (REF.declination_deg, outer)):
        phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(roll_deg=70.0),
                                   outer_zero_true_bearing_deg=bearing)
        r = phys.sample(t, outer, inner)
        B = phys.errors.field_from_raw(r.m_uT)
        np.testing.assert_allclose(survey.inclination_deg(r.g_ms2), inner, atol=1e-9)
        np.testing.assert_allclose(survey.angle_diff_deg(survey.azimuth_deg(r.g_ms2, B),
                                                         expected_az), 0.0, atol=1e-9)
        np.testing.assert_allclose(survey.gravity_toolface_deg(r.g_ms2), 70.0, atol=1e-9)


def test_other_mountings_put_the_named_axis_down_and_reject_non_rotations():
    for axis, down in (("+x", [1, 0, 0]), ("-y", [0, -1, 0]), ("-z", [0, 0, -1])):
        phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(along_outer=axis))
        r = phys.sample([0.0], [33.0], [0.0])
        np.testing.assert_allclose(r.G_true_ms2[0], STANDARD_GRAVITY * np.array(down),
                                   atol=1e-12)
    C = rot_z(0.3) @ rot_x(1.1)
    phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(matrix=tuple(map(tuple, C))))
    np.testing.assert_allclose(phys.attitude(10.0, 20.0)[0],
                               body_to_earth(20.0, 10.0, 0.0) @ C, atol=1e-13)  # ulps of 1
    with pytest.raises(ValueError, match="proper rotation"):
        Mounting(matrix=((1, 0, 0), (0, 1, 0), (0, 0, -1))).C_mount()


@pytest.mark.parametrize("roll_deg, expected", [(0.0, [100.0, 0, 0]), (90.0, [0, -100.0, 0])])
def test_platform_magnet_is_a_constant_offset_in_body_axes(roll_deg, expected):
    # on the axis of a 0.5 A·m² dipole 10 cm away: 2·1e-7·0.5/0.1³ T = 100 µT
    magnet = Magnet([0.1, 0, 0], [0.5, 0, 0], frame="platform")
    phys = SensorPhysics.ideal(reference=REF, mounting=Mounting(roll_deg=roll_deg),
                               magnets=[magnet])
    clean = SensorPhysics.ideal(reference=REF, mounting=Mounting(roll_deg=roll_deg))
    t, outer, inner = random_angles(100)
    r, r0 = phys.sample(t, outer, inner), clean.sample(t, outer, inner)
    np.testing.assert_allclose(r.B_magnets_uT, np.tile(expected, (100, 1)), atol=1e-9)
    offset = r.m_uT - r0.m_uT
    np.testing.assert_allclose(offset, offset[[0]].repeat(100, 0), atol=1e-9)


def test_room_magnet_disturbance_falls_off_as_the_cube_of_distance():
    direction = np.array([0.3, -0.5, 0.2]) / np.linalg.norm([0.3, -0.5, 0.2])
    phys = SensorPhysics.ideal(reference=REF, magnets=[Magnet(0.2 * direction, [0, 0.4, 0.3])])
    sizes = []
    for k, r_m in enumerate((0.2, 0.4, 0.8)):
        phys.move_magnet(0, r_m * direction)
        sizes.append(np.linalg.norm(phys.sample([float(k)], [40.0], [60.0]).B_magnets_uT))
    np.testing.assert_allclose([sizes[0] / sizes[1], sizes[1] / sizes[2]], [8.0, 8.0],
                               rtol=1e-12)
    turning = phys.sample([5.0, 6.0], [0.0, 90.0], [0.0, 0.0]).B_magnets_uT
    assert np.linalg.norm(turning[0] - turning[1]) > 0.1 * np.linalg.norm(turning[0])


def test_schedule_moves_a_magnet_at_the_stated_time_however_samples_are_split():
    near = [0.15, 0.0, 0.0]

    def make() -> SensorPhysics:
        return SensorPhysics.ideal(reference=REF, magnets=[Magnet([5.0, 0, 0], [0, 0, 1.0])],
                                   schedule=[(10.0, 0, near)])

    t = np.array([9.9, 9.95, 10.0, 10.05])
    whole = make().sample(t, 0.0, 0.0).B_magnets_uT
    split = make()
    parts = np.vstack([split.sample(t[:2], 0.0, 0.0).B_magnets_uT,
                       split.sample(t[2:], 0.0, 0.0).B_magnets_uT])
    np.testing.assert_array_equal(whole, parts)
    assert np.linalg.norm(whole[1]) < 0.01 < 20.0 < np.linalg.norm(whole[2])
    np.testing.assert_array_equal(whole[2], whole[3])
    assert np.allclose(split.magnets[0].position_m, near)


def test_noise_is_deterministic_from_the_seed_and_independent_of_batching():
    t, outer, inner = random_angles(60, seed=4)
    a = SensorPhysics(reference=REF, seed=11)
    whole = a.sample(t, outer, inner)
    b = SensorPhysics(reference=REF, seed=11)
    parts = [b.sample(t[i:i + 7], outer[i:i + 7], inner[i:i + 7]) for i in range(0, 60, 7)]
    for name in ("m_uT", "g_ms2", "temp_c"):
        np.testing.assert_array_equal(getattr(whole, name),
                                      np.concatenate([getattr(p, name) for p in parts]))
    other = SensorPhysics(reference=REF, seed=12).sample(t, outer, inner)
    assert not np.array_equal(other.m_uT, whole.m_uT)


def test_outputs_are_quantised_to_the_stated_lsb_and_noise_has_the_stated_size():
    phys = SensorPhysics(reference=REF, seed=2)
    n = 4000
    r = phys.sample(np.linspace(5000, 5100, n), np.zeros(n), np.zeros(n))
    for values, lsb in ((r.m_uT, 0.01), (r.g_ms2, 0.0005), (r.temp_c, 0.01)):
        counts = values / lsb
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.std(r.m_uT, axis=0) == pytest.approx([0.05] * 3, rel=0.1)
    assert np.std(r.g_ms2, axis=0) == pytest.approx([0.002] * 3, rel=0.1)


def test_temperature_warms_up_and_drifts_the_offset_and_scale():
    thermal = Thermal(noise_c=0.0, offset_tc_uT_per_c=(0.02, -0.01, 0.005),
                      scale_tc_per_c=1e-4)
    errors = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
    phys = SensorPhysics(reference=REF, errors=errors, thermal=thermal,
                         accel=AccelErrors((0, 0, 0), (0, 0, 0)),
                         quant=Quantisation(0.0, 0.0, 0.0, np.inf, np.inf))
    t = np.array([0.0, 300.0, 600.0, 6000.0])
    r = phys.sample(t, [10.0, 80.0, 150.0, 220.0], [30.0, 60.0, 90.0, 120.0])
    assert np.all(np.diff(r.temp_c) > 0)
    assert r.temp_c[0] == pytest.approx(22.0) and r.temp_c[-1] == pytest.approx(30.0, abs=1e-3)
    assert r.temp_c[2] == pytest.approx(30.0 - 8.0 / np.e)
    assert r.warming_up.tolist() == [True, True, True, False]
    dT = (r.temp_true_c - thermal.ref_c)[:, None]
    m_ref = (r.m_uT - errors.b - np.array(thermal.offset_tc_uT_per_c) * dT) / (1 + 1e-4 * dT)
    np.testing.assert_allclose(errors.field_from_raw(m_ref + errors.b), r.B_true_uT, atol=1e-9)
    drifted = errors.field_from_raw(r.m_uT[0]) - r.B_true_uT[0]
    assert np.linalg.norm(drifted) > 0.1  # 8 °C below the reference temperature


def test_stuck_axis_holds_its_value_until_released():
    phys = SensorPhysics(reference=REF, seed=5)
    phys.stick_axis(2)
    r = phys.sample(np.arange(50.0), np.arange(50.0) * 7, np.full(50, 45.0))
    assert np.ptp(r.m_uT[:, 2]) == 0.0 and np.ptp(r.m_uT[:, 0]) > 1.0
    more = phys.sample(np.arange(50.0, 60.0), np.zeros(10), np.zeros(10))
    assert np.all(more.m_uT[:, 2] == r.m_uT[0, 2])
    phys.unstick()
    assert np.ptp(phys.sample(np.arange(60.0, 70.0), np.arange(10.0) * 30, 45.0).m_uT[:, 2]) > 1


def test_a_magnet_on_the_sensor_saturates_and_flags_overrange():
    phys = SensorPhysics(reference=REF, magnets=[Magnet([0.02, 0, 0], [1.0, 0, 0], "platform")])
    r = phys.sample([0.0], [0.0], [0.0])
    assert r.mag_overrange[0] and np.max(np.abs(r.m_uT)) == 1000.0
