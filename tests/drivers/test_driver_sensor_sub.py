"""drivers.sensor_frames and drivers.sensor_sub against the documented protocol.

The parser is checked against the simulator's encoder and reference parser on streams with
garbage and corrupted frames cut at random.  The driver runs on a real pty: against the
simulated sub (whose counters give exact numbers for the fault tests, and whose physics is
deterministic from its seed, so a twin ``SensorPhysics`` predicts every frame's counts), and
against a scripted fake device where a test needs a line the simulator will not produce
(duplicated frames, wrong tokens, silence).  Waits have deadlines.  The driver, the
simulated sub and the scripted line share the lock-step clock (the test's thread one of its
actors): frames are sampled and read, and reply timeouts run out, at the same simulated
instants in every run.  The tests whose point is how promptly something happens in wall
time are marked ``realtime``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from helpers.sensor_subs import REF, ConstantRate

from bench.ports import Sample, SensorIdentity
from drivers import sensor_frames as sf
from drivers.sensor_gate import FrameGate
from drivers.sensor_sub import (
    SensorCommandError,
    SensorLinkLost,
    SensorPortError,
    SensorSub,
    SensorTimeout,
)
from sim_drivers import sensor_protocol as sp
from sim_drivers.sensor_physics import SensorPhysics

DEADLINE_S = 60.0  # simulated seconds (the scripted line: wall); only a hang reaches it


def data_frame(seq: int, t_us: int | None = None) -> bytes:
    return sp.encode_data(seq, 50_000 * seq if t_us is None else t_us, [0.01, -0.02, 9.81],
                          [12.34, -56.78, 45.0], 25.5, sp.Status.WARMING_UP)


def wait_until(done: Callable[[], bool], timeout: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, "condition not met before the deadline"
        time.sleep(0.005)


def twin_counts(samples: list[Sample], n_sampled: int, seed: int, rate_hz: int) -> dict:
    """Counts of every frame of one stream (seq 0 … n_sampled − 1), from a twin of the
    simulator's physics: it is deterministic from its seed and independent of batching."""
    first = samples[0]
    period_us = 10**6 // rate_hz
    t0_us = round(first.device_time_s * 1e6) - first.seq * period_us
    t_s = (t0_us + period_us * np.arange(n_sampled)) / 1e6
    table = ConstantRate()
    angles = np.array([table.angles_at(float(t)) for t in t_s])
    r = SensorPhysics(reference=REF, seed=seed).sample(t_s, angles[:, 0], angles[:, 1])
    g = np.rint(r.g_ms2 / 1e-6).astype(np.int64)
    m = np.rint(r.m_uT / 1e-3).astype(np.int64)
    temp = np.rint(r.temp_c / 0.01).astype(np.int64)
    return {k: (tuple(g[k]), tuple(m[k]), int(temp[k]), bool(r.warming_up[k]))
            for k in range(n_sampled)}


def counts_of(s: Sample) -> tuple:
    return (tuple(round(v / 1e-6) for v in s.g_ms2), tuple(round(v / 1e-3) for v in s.m_uT),
            round(s.temp_c / 0.01), bool(s.status & sf.WARMING_UP))


# --- the codec -------------------------------------------------------------------------

def test_crc_has_the_standard_check_value_and_matches_the_simulators():
    assert sf.crc16_modbus(b"123456789") == 0x4B37
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 3, 44, 45, 101):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert sf.crc16_modbus(data) == sp.crc16_modbus(data)


def test_commands_are_encoded_as_documented():
    assert sf.encode_command(sf.SET_RATE, 7, 50) == sp.encode_command(
        sp.FrameType.SET_RATE, token=7, rate_hz=50)
    assert sf.encode_command(sf.SET_RATE, 7, 50)[:7] == bytes.fromhex("a55a1403073200")
    assert sf.encode_command(sf.PING, 9) == sp.encode_command(sp.FrameType.PING, token=9)


def test_parser_decodes_data_and_every_reply_at_the_documented_offsets():
    stream = (sp.encode_data(0xDEADBEEF, 123_456_789_012, [0.0123, -9.80665, 1.5],
                             [45.06, -26.12, 49.42], 29.87, sp.Status.WARMING_UP)
              + sp.encode_state(sp.FrameType.STOPPED, 5, False, 50, 2**32 - 1)
              + sp.encode_identity(6, sp.Identity(serial="SIM-000042"))
              + sp.encode_error(7, sp.FrameType.SET_RATE, sp.ErrorCode.INVALID_RATE))
    parser = sf.FrameParser()
    data, stopped, ident, err = parser.feed(stream)
    assert isinstance(data, sf.DataFrame)
    assert (data.seq, data.t_us, data.status) == (0xDEADBEEF, 123_456_789_012, 1)
    np.testing.assert_allclose(data.g_ms2, [0.0123, -9.80665, 1.5], atol=1e-12)
    np.testing.assert_allclose(data.m_uT, [45.06, -26.12, 49.42], atol=1e-12)
    assert data.temp_c == pytest.approx(29.87, abs=1e-12)
    assert stopped == sf.StateReply(sf.STOPPED, 5, False, 50, 2**32 - 1)
    assert ident == sf.IdentityReply(6, "MAGSUB-3X", "SIM-000042", "2.0.0", 2)
    assert (err.token, err.command, err.code_name) == (7, sf.SET_RATE, "INVALID_RATE")
    assert parser.stats == sf.ParserStats(frames_good=4)


def garbage_stream(n_frames: int, seed: int) -> tuple[bytes, list[int]]:
    """Frames with garbage, false syncs, corrupted frames and bad lengths between them;
    returns the stream and the seqs of the frames left intact."""
    rng = np.random.default_rng(seed)
    parts, intact = [], []
    for k in range(n_frames):
        frame = bytearray(data_frame(k))
        kind = rng.integers(0, 6)
        if kind == 0:
            frame[rng.integers(0, 46)] ^= 1 << int(rng.integers(0, 8))  # one bit flipped
        elif kind == 1:
            frame[3] = int(rng.integers(41, 256))  # a length byte hit: must not swallow
        else:
            intact.append(k)
        junk = rng.integers(0, 256, rng.integers(0, 12), dtype=np.uint8).tobytes()
        if rng.random() < 0.3:
            junk += b"\xa5\x5a" + bytes((0x01, 40))  # a false sync and a plausible header
        if rng.random() < 0.2:
            junk += b"\xa5"
        parts += [junk, bytes(frame)]
    return b"".join(parts), intact


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_parser_resynchronises_after_garbage_whatever_the_chunking(seed):
    stream, intact = garbage_stream(300, seed)
    rng = np.random.default_rng(seed + 100)
    cuts = np.sort(rng.integers(0, len(stream), 400))
    chunked = sf.FrameParser()
    items = [i for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)], strict=True)
             for i in chunked.feed(stream[a:b])]
    whole = sf.FrameParser()
    assert items == whole.feed(stream)
    assert chunked.stats == whole.stats
    assert [i.seq for i in items] == intact  # every intact frame, nothing else
    reference = [sp.decode_data(f.payload).seq for f in sp.FrameParser().feed(stream)]
    assert reference == intact
    st = whole.stats
    assert st.frames_good == len(intact) and st.bad_checksum > 0 and st.bad_header > 0
    assert st.bytes_discarded == len(stream) - 46 * len(intact) - whole.pending_bytes


def test_a_corrupted_length_byte_does_not_swallow_the_next_frame():
    bad = bytearray(data_frame(1))
    bad[3] = 60  # claims a 66-byte frame: longer than the good frame after it
    bad[2] = 0x7F  # of a type unknown to the host, so only the CRC can reject it
    parser = sf.FrameParser()
    items = parser.feed(data_frame(0) + bytes(bad) + data_frame(2))
    assert [i.seq for i in items] == [0, 2]
    assert parser.stats.bad_checksum == 1


def with_crc_high(seq: int, high: int) -> bytes:
    """A data frame whose CRC's high byte is ``high`` (Bx nudged until it is)."""
    for nudge in range(10_000):
        raw = sp.encode_data(seq, 50_000 * seq, [0.01, -0.02, 9.81],
                             [12.34 + nudge * 1e-3, -56.78, 45.0], 25.5)
        if raw[-1] == high:
            return raw
    raise AssertionError("no nudge gave that CRC byte")


def test_a_frame_that_lost_its_crc_high_byte_a5_does_not_swallow_the_next():
    """The short frame's CRC holds with the next frame's A5: the next one starts inside it,
    and the parser, resuming at the good frame's second byte, still finds it."""
    short = with_crc_high(1, 0xA5)[:-1]
    stream = data_frame(0) + short + data_frame(2) + with_crc_high(3, 0xA5)[:-1] + \
        data_frame(4)
    for parser in (sf.FrameParser(), sp.FrameParser()):
        items = parser.feed(stream)
        seqs = [i.seq for i in items] if parser.__class__ is sf.FrameParser else \
            [sp.decode_data(f.payload).seq for f in items]
        assert seqs == [0, 1, 2, 3, 4]
    chunked = sf.FrameParser()
    parts = [chunked.feed(stream[k:k + 1]) for k in range(len(stream))]
    assert [i for part in parts for i in part] == sf.FrameParser().feed(stream)
    st = chunked.stats
    assert (st.frames_good, st.bad_checksum, st.bad_header, st.bytes_discarded) == (5, 0, 0, 0)
    assert chunked.pending_bytes == 0


def test_a_false_header_inside_a_good_frame_is_not_a_line_error():
    inner = bytes((0xA5, 0x5A, 0x7F, 8))  # an unknown type: only its CRC could reject it
    payload_frame = sp.encode_frame(0x42, inner + b"\x00" * 10)  # a later firmware's frame
    parser = sf.FrameParser()
    items = parser.feed(payload_frame + data_frame(0))
    assert [i.seq for i in items] == [0]
    st = parser.stats
    assert (st.frames_good, st.unknown_type, st.bad_checksum, st.bytes_discarded) == \
        (2, 1, 0, 0)


def test_unknown_frame_types_whose_crc_holds_are_skipped_and_counted():
    parser = sf.FrameParser()
    items = parser.feed(data_frame(0) + sp.encode_frame(0x42, b"later firmware")
                        + sp.encode_frame(sp.FrameType.PING, b"\x01") + data_frame(1))
    assert [i.seq for i in items] == [0, 1]
    assert (parser.stats.unknown_type, parser.stats.frames_good,
            parser.stats.bytes_discarded) == (2, 4, 0)


def decoded(seq: int, k: int, t0_us: int = 7_000_000, period_us: int = 50_000) -> sf.DataFrame:
    """Frame ``k`` of a 20 Hz stream, numbered ``seq``, as the parser hands it on."""
    (frame,) = sf.FrameParser().feed(data_frame(seq % 2**32, t0_us + k * period_us))
    return frame


def test_gate_counts_gaps_drops_repeats_and_wraps_at_32_bits():
    gate = FrameGate()
    first = 2**32 - 2
    gate.on_state(sf.STARTED, True, 20, first)  # the stream begins at seq 2³² − 2

    def feed(k: int) -> list[int]:
        return [f.seq for f in gate.accept(decoded(first + k, k))]

    taken = [feed(1), feed(1), feed(3), feed(2), feed(3), feed(6), feed(7)]
    # 2³² − 1 after a gap waits for the next frame; 1 confirms it, 2³² − 2 and 0 were lost;
    # 0 arriving late was never taken, so it is rejected (not a repeat); 4 waits for 5
    assert taken == [[], [], [2**32 - 1, 1], [], [], [], [4, 5]]
    n = gate.n
    assert (n.accepted, n.frames_lost, n.gaps, n.duplicates, n.rejected_seq) == (4, 4, 3, 2, 1)
    gate.on_state(sf.PONG, True, 20, 9)  # streaming: frames 6–8 may still be on the way
    assert n.frames_lost == 4
    gate.on_state(sf.STOPPED, False, 20, 9)  # nothing follows STOPPED: 6, 7, 8 were lost
    assert n.frames_lost == 7 and gate.baseline[0] == 8
    gate.on_state(sf.STARTED, True, 20, 0)  # powered up again: numbering restarts
    assert n.device_restarts == 1 and gate.events[-1]["event"] == "device_restart"
    assert [f.seq for f in gate.accept(decoded(0, 0, t0_us=10))] == [0]
    assert n.frames_lost == 7 and gate.counts()["frames_held"] == 0


# --- the driver on the simulated sub ---------------------------------------------------

def test_identify_ping_start_stop_and_rate(make_sub):
    sim, sub = make_sub(seed=7)
    assert sub.identify() == SensorIdentity("MAGSUB-3X", "SIM-000007", "2.0.0", 2)
    state = sub.ping()
    assert (state.streaming, state.rate_hz, state.next_seq) == (False, 20, 0)
    assert sub.set_rate(50).rate_hz == 50 and sim.rate_hz == 50
    assert sub.start_streaming().streaming and sim.streaming
    samples = sub.wait_samples(40, DEADLINE_S)
    stopped = sub.stop_streaming()
    samples += sub.get_samples()
    assert not stopped.streaming and stopped.next_seq == samples[-1].seq + 1
    assert [s.seq for s in samples] == list(range(len(samples)))
    assert set(np.round(np.diff([s.device_time_s for s in samples]) * 1e6)) == {20_000}
    assert samples[0].status & sf.STREAM_START
    assert sub.get_samples(timeout_s=0.2) == []  # nothing after STOPPED
    st = sub.stats()
    assert (st.frames_lost, st.duplicates, st.bad_checksum, st.retries) == (0, 0, 0, 0)


def test_samples_carry_exactly_the_values_the_simulated_physics_produced(make_sub):
    sim, sub = make_sub(seed=3)
    t_before = sim.clock.now()
    sub.start_streaming()
    samples = sub.wait_samples(150, DEADLINE_S)
    n = sub.stop_streaming().next_seq
    samples += sub.get_samples()
    assert len(samples) == n
    truth = twin_counts(samples, n, seed=3, rate_hz=20)
    assert [counts_of(s) for s in samples] == [truth[s.seq] for s in samples]
    host = np.array([s.host_time_s for s in samples])
    assert np.all(np.diff(host) >= 0) and t_before <= host[0] and host[-1] <= sim.clock.now()
    g = np.array([s.g_ms2 for s in samples])
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 9.81, atol=0.05)


def test_an_invalid_rate_raises_the_devices_error_and_changes_nothing(make_sub):
    sim, sub = make_sub()
    with pytest.raises(SensorCommandError, match=r"SET_RATE 7 Hz: INVALID_RATE") as info:
        sub.set_rate(7)
    assert (info.value.command, info.value.code) == (sf.SET_RATE, 0x03)
    assert sub.ping().rate_hz == 20 and sim.rate_hz == 20


def test_with_1_percent_of_bytes_corrupted_no_bad_sample_gets_through_and_no_good_one_is_lost(
        make_sub):
    seed = 11
    sim, sub = make_sub(seed=seed, corrupt_probability=0.01, driver={"retries": 8})
    sub.start_streaming()  # replies are corrupted too: the retries get them through
    samples = sub.wait_samples(250, 2 * DEADLINE_S)
    n = sub.stop_streaming().next_seq
    samples += sub.get_samples()
    c, st = sim.counters(), sub.stats()
    assert c.frames_corrupted > 50 and c.bytes_corrupted > c.frames_corrupted
    assert len(samples) == st.samples == c.frames_sent - c.frames_corrupted
    assert st.frames_lost == c.frames_corrupted and n == c.frames_sampled
    assert st.bad_checksum > 0 and st.duplicates == 0  # (a hit sync byte fails no CRC)
    truth = twin_counts(samples, n, seed=seed, rate_hz=20)
    assert [counts_of(s) for s in samples] == [truth[s.seq] for s in samples]
    assert len({s.seq for s in samples}) == len(samples)


def test_dropped_frames_are_counted_exactly(make_sub):
    sim, sub = make_sub(rate_hz=50, drop_probability=0.1)
    sub.start_streaming()
    samples = sub.wait_samples(300, DEADLINE_S)
    stopped = sub.stop_streaming()  # counts the frames dropped after the last one seen
    samples += sub.get_samples()
    c, st = sim.counters(), sub.stats()
    assert c.frames_dropped > 10
    assert st.frames_lost == c.frames_dropped
    assert len(samples) == c.frames_sent and stopped.next_seq == c.frames_sampled


@pytest.mark.realtime
def test_unplugging_raises_link_lost_promptly_for_waiters_and_commands(make_sub):
    """Promptly in wall time: the reader sees the closed line within its read timeout."""
    sim, sub = make_sub(autostart=True)
    sub.wait_samples(10, DEADLINE_S)
    t0 = time.monotonic()
    sim.unplug()
    with pytest.raises(SensorLinkLost, match=sub.port):
        while True:  # the queued samples come out first, then the error
            sub.get_samples(timeout_s=DEADLINE_S)
    assert time.monotonic() - t0 < 1.0
    assert sub.link_lost
    t1 = time.monotonic()
    with pytest.raises(SensorLinkLost):
        sub.ping()
    with pytest.raises(SensorLinkLost):
        sub.wait_samples(1, DEADLINE_S)
    assert time.monotonic() - t1 < 0.1
    sub.close()


def test_reconnect_after_a_replug_resumes_and_counts_the_frames_missed(make_sub):
    sim, sub = make_sub(autostart=True)
    before = sub.wait_samples(10, DEADLINE_S)
    sim.unplug()
    with pytest.raises(SensorLinkLost):
        while True:  # what was queued comes out first
            before += sub.get_samples(timeout_s=DEADLINE_S)
    sim.clock.sleep(1.0)  # the sub samples on with the cable out
    sub.reconnect(sim.replug())  # a new path, as a re-enumerated adapter gets
    after = sub.wait_samples(10, DEADLINE_S)
    n = sub.stop_streaming().next_seq
    seqs = [s.seq for s in before + after + sub.get_samples()]
    c, st = sim.counters(), sub.stats()
    assert seqs == sorted(set(seqs)) and after[0].seq - before[-1].seq > 19
    assert st.frames_lost == n - seqs[0] - len(seqs) >= c.frames_unplugged >= 19


def test_a_missing_port_gives_an_error_naming_it():
    with pytest.raises(SensorPortError, match="/dev/no-such-sensor-sub"):
        SensorSub("/dev/no-such-sensor-sub")


# --- the driver on a scripted line -----------------------------------------------------

def test_duplicated_and_late_frames_are_dropped_and_counted(fake):
    got: list[Sample] = []
    with SensorSub(fake.path, on_sample=got.append, clock=fake.clock) as sub:
        for seq in (0, 1, 1, 2, 0, 5, 5, 6):  # 5 after a gap is delivered once 6 confirms it
            fake.write(data_frame(seq))
        samples = sub.wait_samples(5, DEADLINE_S)
        assert [s.seq for s in samples] == [0, 1, 2, 5, 6]
        wait_until(lambda: sub.stats().frames_good == 8 and len(got) == 5)  # all handled
        st = sub.stats()
        assert (st.samples, st.duplicates, st.frames_lost, st.gaps) == (5, 3, 2, 1)
        assert got == samples  # the callback saw the same samples
        s = samples[0]
        assert (s.device_time_s, s.temp_c, s.status) == (0.0, 25.5, sf.WARMING_UP)


def test_a_command_matches_its_reply_by_token_and_ignores_stale_ones(fake):
    with SensorSub(fake.path, clock=fake.clock) as sub:
        result: list[object] = []
        th = fake.clock.thread(lambda: result.append(sub.ping()), "ping")
        th.start()
        (cmd,) = fake.read_frames(1)
        assert cmd[2] == sf.PING
        token = cmd[4]
        fake.write(sp.encode_state(sp.FrameType.PONG, token ^ 0xFF, False, 20, 1)  # stale
                   + sp.encode_state(sp.FrameType.STARTED, token, True, 20, 2)  # wrong type
                   + data_frame(0)
                   + sp.encode_state(sp.FrameType.PONG, token, True, 50, 3))
        th.join(DEADLINE_S)
        assert result and result[0].rate_hz == 50 and result[0].next_seq == 3
        assert sub.stats().stale_replies == 2


def test_no_reply_times_out_after_the_documented_retries(fake):
    with SensorSub(fake.path, reply_timeout_s=0.1, retries=2, clock=fake.clock) as sub:
        t0 = fake.clock.now()
        with pytest.raises(SensorTimeout, match="IDENTIFY.*3 attempts"):
            sub.identify()
        # three attempts of 0.1 s, each ending on the clock's 1 ms grid
        assert 0.3 - 1e-9 <= fake.clock.now() - t0 <= 0.3 + 3 * 0.001 + 1e-9
        frames = fake.read_frames(3)
        assert len(set(frames)) == 1 and frames[0][2] == sf.IDENTIFY  # the same token
        assert sub.stats().retries == 2


@pytest.mark.realtime
def test_close_stops_the_reader_promptly_and_wait_does_not_hang(fake):
    """Promptly in wall time: the reader's own read timeout."""
    sub = SensorSub(fake.path, clock=fake.clock)
    t0 = time.monotonic()
    sub.close()
    assert time.monotonic() - t0 < 0.5 and not sub._reader.is_alive()
    with pytest.raises(Exception, match="closed"):
        sub.wait_samples(1, DEADLINE_S)


def test_a_late_reply_to_an_earlier_command_is_not_taken_for_the_next(fake):
    with SensorSub(fake.path, reply_timeout_s=0.1, retries=0, clock=fake.clock) as sub:
        with pytest.raises(SensorTimeout):
            sub.ping()
        (first,) = fake.read_frames(1)
        result: list[object] = []
        th = fake.clock.thread(lambda: result.append(sub.ping()), "ping")
        th.start()
        (second,) = fake.read_frames(1)
        assert first[4] != second[4]  # a new token per command
        fake.write(sp.encode_state(sp.FrameType.PONG, first[4], False, 20, 111)
                   + sp.encode_state(sp.FrameType.PONG, second[4], False, 20, 222))
        th.join(DEADLINE_S)
        assert result and result[0].next_seq == 222
