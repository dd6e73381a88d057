"""The sensor link under real line faults (issue 10): nothing impossible becomes a sample.

The real serial driver reads the simulated sub over a real pty while the simulator puts
forged frames on the line (CRC-valid, as a shifted frame is once in 2¹⁶): a sequence number
far ahead or just ahead on the stream's own line, impossible values, impossible or
inconsistent times, and a firmware reset without STARTED.  A scripted device sends frames
whose CRC high byte is ``A5`` and drops that byte.  Every sample the driver delivers is
checked against a twin of the simulator's physics (deterministic from its seed), so "good"
means the exact counts the sub sampled.  A seeded fuzz feeds 10⁶ frames with CRC-valid
shifted frames and dropped bytes through ``LinkIntake`` (the driver's own parser + gate) in
memory.  The clock fit is checked against a 10¹⁹ µs stamp.  The lock-step bench runs a
drilling recording through a forged frame and a reset.  Driver and simulated sub share the
lock-step clock (the test's thread one of its actors), so every test sees the same frames
at the same instants in every run; the million-frame fuzz is marked ``slow``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import run, when_recorded
from helpers.sensor_subs import REF, ConstantRate

from bench.acquisition.loop import Acquisition
from bench.acquisition.pairing import sub_clock_fit
from bench.app.bench_factory import open_bench
from bench.config import BenchConfig, StoreConfig
from bench.ports import Axis, Sample
from bench.reference.angles import wrap180
from bench.store import Store
from drivers import sensor_frames as sf
from drivers.sensor_gate import LIMITS, FrameGate
from drivers.sensor_sub import LinkIntake, LinkStats, SensorSub
from sim_drivers.sensor_physics import SensorPhysics

DEADLINE_S = 120.0  # simulated seconds: only a hang reaches it
PERIOD_US = 50_000  # 20 Hz


@pytest.fixture
def sub_driver() -> dict[str, Any]:
    """Every sub of these tests retries as a line with forged frames needs."""
    return {"retries": 8}


def twin(seed: int, true_us: np.ndarray) -> list[tuple]:
    """The counts the sub sampled at these simulated times, every frame it sampled in order:
    a twin of its physics (deterministic from its seed, whatever the batching)."""
    angles = np.array([ConstantRate().angles_at(t / 1e6) for t in true_us])
    r = SensorPhysics(reference=REF, seed=seed).sample(true_us / 1e6, angles[:, 0],
                                                       angles[:, 1])
    g = np.rint(r.g_ms2 / 1e-6).astype(np.int64)
    m = np.rint(r.m_uT / 1e-3).astype(np.int64)
    return [(tuple(g[i]), tuple(m[i])) for i in range(len(true_us))]


def truth(seed: int, samples: list[Sample]) -> list[tuple]:
    """The counts of each sample's frame in a stream that began at seq 0 (lost frames
    included in the replay, as they used their noise draws too)."""
    t0 = round(samples[0].device_time_s * 1e6) - PERIOD_US * samples[0].seq
    frames = twin(seed, t0 + PERIOD_US * np.arange(samples[-1].seq + 1))
    return [frames[s.seq] for s in samples]


def counts(samples: list[Sample]) -> list[tuple]:
    return [(tuple(round(v / 1e-6) for v in s.g_ms2), tuple(round(v / 1e-3) for v in s.m_uT))
            for s in samples]


def stream(sub: SensorSub, n: int) -> list[Sample]:
    return sub.wait_samples(n, DEADLINE_S)


def finish(sub: SensorSub, samples: list[Sample]) -> tuple[list[Sample], int]:
    """STOP, and every sample of the stream (the STOPPED reply confirms held frames)."""
    next_seq = sub.stop_streaming().next_seq
    return samples + sub.get_samples(), next_seq


def rejected(st: LinkStats) -> tuple[int, int, int]:
    return st.rejected_range, st.rejected_time, st.rejected_seq


def assert_accounted(st: LinkStats, replies: int) -> None:
    """Every data frame whose CRC held was delivered or counted once, by reason."""
    data_frames = st.samples + sum(rejected(st)) + st.duplicates + st.frames_held
    assert st.frames_held == 0 and data_frames + replies == st.frames_good

# --- forged frames on the simulated sub's line ----------------------------------------------

def test_a_crc_valid_frame_far_ahead_is_rejected_and_the_stream_goes_on(make_sub):
    """Issue 10.1: one frame 2³⁰ ahead used to make all later frames duplicates."""
    sim, sub = make_sub(seed=5)
    sub.start_streaming()
    samples = stream(sub, 40)
    sim.forge_data(seq_offset=2**30, t_offset_us=2**30 * PERIOD_US)  # on a line of its own
    samples += stream(sub, 300)
    samples, next_seq = finish(sub, samples)
    c, st = sim.counters(), sub.stats()
    assert [s.seq for s in samples] == list(range(next_seq))  # every frame, nothing else
    assert counts(samples) == truth(5, samples)
    after = [s for s in samples if s.seq >= 40]
    print(f"far-ahead forged frame: {len(after)} of {next_seq - 40} good frames after it "
          f"delivered")
    assert rejected(st) == (0, 0, 1) and st.frames_lost == 0 and st.stream_jumps == 0
    assert st.samples == c.frames_sent == next_seq and sub.take_link_events() == []


def test_a_frame_just_ahead_on_the_streams_own_line_waits_and_is_dropped(make_sub):
    """A frame 200 ahead whose time fits the gap looks like 199 lost frames; it is held
    until the next frame confirms it, and the next real frame says otherwise."""
    sim, sub = make_sub(seed=6)
    sub.start_streaming()
    samples = stream(sub, 30)
    forged_seq, _ = sim.forge_data(seq_offset=200, t_offset_us=200 * PERIOD_US)
    samples += stream(sub, 400)  # past the forged seq: the real frame of that seq comes
    samples, next_seq = finish(sub, samples)
    st = sub.stats()
    assert [s.seq for s in samples] == list(range(next_seq)) and next_seq > forged_seq + 50
    assert counts(samples) == truth(6, samples)  # the real frame, not the forged one
    assert rejected(st) == (0, 0, 1) and st.frames_lost == 0 and st.gaps == 0


def test_frames_with_impossible_values_or_times_are_rejected_by_reason(make_sub):
    """Issue 10.2: m = 1.46 × 10⁶ µT, t_us = 10¹⁹ and the like never become samples."""
    sim, sub = make_sub(seed=7)
    sub.start_streaming()
    samples = stream(sub, 20)
    forged = [  # (forge_data arguments, the counter it must land in)
        ({"m_uT": (1.46e6, 0.0, 0.0)}, "range"),
        ({"g_ms2": (0.0, 0.0, 80.0)}, "range"),  # beyond ±8 g
        ({"temp_c": 300.0}, "range"),
        ({"status": 0x0100}, "range"),  # a reserved status bit
        ({"t_offset_us": 10**19}, "time"),  # 3 × 10⁵ years of the sub's clock
        ({"t_offset_us": 1_000_000}, "time"),  # the next seq, 1 s off the stream's line
        ({"seq_offset": 2**32 - 10}, "seq"),  # behind, a time that was never taken
    ]
    for kwargs, _ in forged:
        sim.forge_data(**kwargs)
        samples += stream(sub, 10)
    samples, next_seq = finish(sub, samples)
    st = sub.stats()
    assert [s.seq for s in samples] == list(range(next_seq))
    assert counts(samples) == truth(7, samples)
    expected = [sum(reason == r for _, reason in forged) for r in ("range", "time", "seq")]
    assert list(rejected(st)) == expected == [4, 2, 1]
    assert st.rejected_crc == st.bad_checksum == 0 and st.duplicates == 0
    assert_accounted(st, replies=2)  # STARTED and STOPPED


def test_a_frame_with_a_taken_seq_and_time_but_other_values_is_no_repeat(make_sub):
    """A repeat is the same frame again; one that only shares (seq, t_us) with a frame
    taken (as the frames of a sub that reset may) is rejected, not counted a duplicate."""
    sim, sub = make_sub(seed=8)
    sub.start_streaming()
    samples = stream(sub, 20)
    sim.forge_data(seq_offset=2**32 - 3, t_offset_us=-3 * PERIOD_US)  # seq and time taken
    samples, next_seq = finish(sub, samples + stream(sub, 20))
    st = sub.stats()
    assert [s.seq for s in samples] == list(range(next_seq))
    assert counts(samples) == truth(8, samples)
    assert st.duplicates == 0 and rejected(st) == (0, 0, 1)


def test_a_reset_without_started_is_detected_recorded_and_followed(make_sub):
    """Issue 10.1: the sub restarts its numbering and clock and streams on; the old driver
    dropped every frame after it as old."""
    sim, sub = make_sub(seed=9)
    sub.start_streaming()
    samples = stream(sub, 50)
    sim.reset()
    samples += stream(sub, 200)
    samples, next_seq = finish(sub, samples)  # next_seq counts from the reset
    c, st = sim.counters(), sub.stats()
    old = c.frames_sampled - next_seq
    assert [s.seq for s in samples] == list(range(old)) + list(range(next_seq))
    after = samples[old:]
    origin_us = round(sim.clock_origin_s * 1e6)  # the sub's clock reads 0 here
    t0 = round(samples[0].device_time_s * 1e6)
    true_us = np.r_[t0 + PERIOD_US * np.arange(old), origin_us + 1 + PERIOD_US * np.arange(
        next_seq)]
    assert counts(samples) == twin(9, true_us)
    assert round(after[0].device_time_s * 1e6) == 1  # the sub's clock restarted
    print(f"reset without STARTED: {len(after)} of {next_seq} good frames after it delivered")
    [event] = sub.take_link_events()
    assert event["event"] == "device_reset" and (event["from_seq"], event["to_seq"]) == (
        old - 1, 0)
    assert event["to_device_time_s"] < event["from_device_time_s"]
    assert st.device_resets == 1 and rejected(st) == (0, 0, 0) and st.frames_lost == 0
    assert sub.take_link_events() == []  # taken once


def test_with_dropped_bytes_no_impossible_sample_and_the_intact_frames_all_come(make_sub):
    """A UART overrun (2 × 10⁻³ of the bytes lost) on the real line: every sample is a frame
    the sub sampled, with its exact values."""
    seed = 10
    sim, sub = make_sub(seed=seed, byte_drop_probability=2e-3)
    sub.start_streaming()  # replies lose bytes too: the retries get them through
    samples = stream(sub, 1500)
    samples, next_seq = finish(sub, samples)
    c, st = sim.counters(), sub.stats()
    assert c.bytes_dropped > 100
    seqs = [s.seq for s in samples]
    assert seqs == sorted(set(seqs)) and seqs[-1] < next_seq
    assert counts(samples) == truth(seed, samples)
    hit = c.bytes_dropped  # each dropped byte spoils at most one frame
    assert len(samples) >= c.frames_sent - hit
    assert st.frames_lost == next_seq - len(samples)


# --- a scripted line: the CRC's high byte A5 dropped -----------------------------------------


def frame_with_crc_high(seq: int, high: int | None) -> bytes:
    """A data frame of a 20 Hz stream; with ``high``, Bx is nudged until the CRC's high byte
    is it."""
    for nudge in range(10_000):
        raw = sf.encode_data(seq, 1_000_000 + PERIOD_US * seq, (0.1, -0.2, 9.8),
                             (21.5 + nudge * 1e-3, -1.0, 44.0), 25.0)
        if high is None or raw[-1] == high:
            return raw
    raise AssertionError("no nudge gave that CRC byte")


def test_a_dropped_crc_high_byte_equal_to_a5_does_not_swallow_the_next_frame(fake):
    """Issue 10.3: the frame short of its last byte borrows the next frame's A5 and its CRC
    holds; the next frame starts inside it and must still be found."""
    n = 600
    frames = [frame_with_crc_high(k, 0xA5 if k % 7 == 3 else None) for k in range(n)]
    wire = b"".join(f[:-1] if k % 7 == 3 else f for k, f in enumerate(frames))
    with SensorSub(fake.path, clock=fake.clock) as sub:
        fake.write(wire)
        samples = sub.wait_samples(n, DEADLINE_S)
        st = sub.stats()
    faulted = n // 7
    print(f"CRC high byte A5 dropped in {faulted} frames: {len(samples)} of {n} delivered")
    assert [s.seq for s in samples] == list(range(n))
    expected = [sf.FrameParser().feed(f)[0] for f in frames]
    assert [(s.seq, round(s.device_time_s * 1e6), s.m_uT) for s in samples] == [
        (f.seq, f.t_us, f.m_uT) for f in expected]
    assert (st.bad_checksum, st.bytes_discarded, st.frames_lost) == (0, 0, 0)


# --- the fuzz: 10⁶ frames through the driver's parser and gate -------------------------------

_T8 = np.array(sf._T8, np.uint16)
_FRAME = np.dtype([("sync", "<u2"), ("type", "u1"), ("len", "u1"), ("seq", "<u4"),
                   ("t_us", "<u8"), ("g", "<i4", 3), ("m", "<i4", 3), ("temp", "<i2"),
                   ("status", "<u2"), ("crc", "<u2")])


def crc_rows(body: np.ndarray) -> np.ndarray:
    """CRC-16/MODBUS of every row (vectorised over the frames)."""
    crc = np.full(body.shape[0], 0xFFFF, np.uint16)
    for k in range(body.shape[1]):
        crc = (crc >> 8) ^ _T8[(crc ^ body[:, k]) & 0xFF]
    return crc


def crc_fixer(at: int) -> list[int]:
    """CRC-16 is affine in the message: the change of two bytes at ``at`` of a 44-byte body
    that moves its CRC by ``x`` is ``sum of fix[i] over the bits i of x`` (GF(2))."""
    zero = sf.crc16_modbus(bytes(44))
    cols = []
    for bit in range(16):
        body = bytearray(44)
        body[at + bit // 8] = 1 << (bit % 8)
        cols.append(sf.crc16_modbus(bytes(body)) ^ zero)
    rows = [(cols[i], 1 << i) for i in range(16)]  # (effect on the CRC, bits of the change)
    fix = [0] * 16
    for target in range(16):  # Gauss–Jordan over GF(2): which change gives CRC bit target
        pivot = next(k for k in range(target, 16) if rows[k][0] >> target & 1)
        rows[target], rows[pivot] = rows[pivot], rows[target]
        for k in range(16):
            if k != target and rows[k][0] >> target & 1:
                rows[k] = (rows[k][0] ^ rows[target][0], rows[k][1] ^ rows[target][1])
    for target in range(16):
        fix[target] = rows[target][1]
    return fix


def force_crc(window: bytearray, at: int, fix: list[int]) -> None:
    """Change ``window[at:at + 2]`` so that the CRC over its first 44 bytes is its last two."""
    want = window[44] | window[45] << 8
    delta = sf.crc16_modbus(bytes(window[:44])) ^ want
    change = 0
    for bit in range(16):
        if delta >> bit & 1:
            change ^= fix[bit]
    window[at] ^= change & 0xFF
    window[at + 1] ^= change >> 8


def fuzz_stream(n: int, seed: int, shifted_rate: float, drop_rate: float,
                garbled_rate: float = 0.0) -> tuple[bytes, np.ndarray, np.ndarray, int]:
    """The wire, the frames as sent (a shifted one: as the sub sent it before the byte was
    lost), which frames reached the wire untouched, and the number of CRC-valid false frames.

    A shifted frame lost byte j (4 ≤ j ≤ 43, or its CRC high byte) and took the next frame's
    first byte; two of its later bytes are set so that its CRC holds, as it does once in 2¹⁶
    on a real line.  A garbled frame has random bytes in its seq, its t_us or both, values
    intact, and a CRC that holds.  Then every byte of the wire is dropped with
    ``drop_rate``."""
    rng = np.random.default_rng(seed)
    a = np.zeros(n, _FRAME)
    a["sync"], a["type"], a["len"] = 0x5AA5, sf.DATA, sf.DATA_PAYLOAD_LEN
    a["seq"] = np.arange(n, dtype=np.uint64) % 2**32
    a["t_us"] = 3_000_000 + PERIOD_US * np.arange(n, dtype=np.uint64)
    a["g"] = rng.normal(0.0, 8e6, (n, 3)).astype(np.int32)  # counts of 1e-6 m/s²
    a["m"] = rng.normal(0.0, 5e4, (n, 3)).astype(np.int32)  # nT
    a["temp"] = rng.integers(2000, 4000, n)
    a["status"] = rng.integers(0, 2, n)
    raw = a.view(np.uint8).reshape(n, 46)
    a["crc"] = crc_rows(raw[:, :44])
    wire_frames = raw.copy()  # what goes on the wire (the garbled differ from what was sent)
    garbled = np.flatnonzero(rng.random(n) < garbled_rate)
    fields = rng.integers(0, 3, garbled.size)  # seq, t_us, both
    for k, which in zip(garbled.tolist(), fields.tolist(), strict=True):
        lo, hi = ((4, 8), (8, 16), (4, 16))[which]
        wire_frames[k, lo:hi] = rng.integers(0, 256, hi - lo)
    wire_frames[garbled, 44:46] = crc_rows(wire_frames[garbled, :44]).view(np.uint8).reshape(
        -1, 2)
    fixers = {at: crc_fixer(at) for at in range(4, 43)}
    shifted = np.flatnonzero(rng.random(n - 1) < shifted_rate)
    shifted = shifted[np.diff(shifted, prepend=-2) > 1]  # never two in a row
    shifted = np.setdiff1d(shifted, garbled)
    parts: list[bytes] = []
    last = 0
    for k in shifted.tolist():
        j = int(rng.integers(4, 45))  # 44 stands for the CRC's high byte (45)
        if j == 44:  # the sub's frame had CRC high byte A5 (Gx nudged until it had)
            fix = fixers[16]
            body = bytearray(raw[k].tobytes())
            body[45] = 0xA5
            force_crc(body, 16, fix)
            raw[k] = np.frombuffer(bytes(body), np.uint8)
            window = bytes(body[:45])
        else:
            window = bytearray(raw[k, :j].tobytes() + raw[k, j + 1:].tobytes() + b"\xa5")
            at = j if j <= 41 else 40
            force_crc(window, at, fixers[at])
            window = bytes(window[:45])  # the last byte is the next frame's A5
        parts += [wire_frames[last:k].tobytes(), window]
        last = k + 1
    parts.append(wire_frames[last:].tobytes())
    wire = np.frombuffer(b"".join(parts), np.uint8)
    kept = rng.random(wire.size) >= drop_rate
    # which frames reached the wire untouched: no dropped byte among their bytes
    sizes = np.full(n, 46)
    sizes[shifted] = 45
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    dropped_at = np.flatnonzero(~kept)
    frame_of_drop = np.searchsorted(starts, dropped_at, side="right") - 1
    intact = np.ones(n, bool)
    intact[frame_of_drop] = False
    intact[shifted] = False
    intact[garbled] = False
    return wire[kept].tobytes(), a, intact, len(shifted) + len(garbled)


def check(samples: list[Sample], sent: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample: impossible (not a (seq, t_us) the sub sent, or a value the sensor cannot
    read), exact (the values the sub sent for that seq), and its seq."""
    n, lim = len(samples), LIMITS
    seq = np.fromiter((s.seq for s in samples), np.int64, n)
    t_s = np.fromiter((s.device_time_s for s in samples), float, n)
    g = np.array([s.g_ms2 for s in samples], float).reshape(n, 3)
    m = np.array([s.m_uT for s in samples], float).reshape(n, 3)
    temp = np.fromiter((s.temp_c for s in samples), float, n)
    known = (seq >= 0) & (seq < len(sent))
    row = sent[np.where(known, seq, 0)]
    bad = ~known | (t_s != row["t_us"] * 1e-6)  # the parser's own arithmetic: exact
    bad |= np.abs(g).max(axis=1) > lim.accel_limit_ms2 + 1e-6
    bad |= np.abs(m).max(axis=1) > lim.mag_limit_uT + 1e-3
    bad |= (temp < lim.temp_limits_c[0]) | (temp > lim.temp_limits_c[1])
    exact = np.all(g == row["g"] * sf.G_LSB_MS2, axis=1) & np.all(m == row["m"] * sf.B_LSB_UT,
                                                                   axis=1)
    return bad, exact & ~bad, seq


@pytest.mark.slow
def test_a_seeded_fuzz_of_a_million_frames_stores_no_impossible_sample():
    """Issue 10.2: 1 % CRC-valid shifted frames and a 10⁻³ byte-drop rate, fed in serial
    read sized chunks through ``LinkIntake``, the code path of the driver's reader."""
    n = 1_000_000
    wire, sent, intact, n_false = fuzz_stream(n, seed=10, shifted_rate=0.01, drop_rate=1e-3,
                                              garbled_rate=0.002)
    intake = LinkIntake()
    impossible = wrong = stored = 0
    seen = np.zeros(n, bool)
    for k in range(0, len(wire), 65_536):  # 64 KiB reads: a backlog read in one go
        samples, _ = intake.feed(wire[k:k + 65_536], 0.0)
        if not samples:
            continue
        bad, exact, seq = check(samples, sent)
        good_seq = seq[~bad]
        repeated = seen[good_seq] | (np.bincount(good_seq - good_seq.min()) > 1)[
            good_seq - good_seq.min()]
        impossible += int(bad.sum() + repeated.sum())
        seen[good_seq] = True
        wrong += int((~exact & ~bad).sum())
        stored += len(samples)
    p, g = intake.parser.stats, intake.gate.counts()
    delivered_intact = int((seen & intact).sum())
    print(f"fuzz: {n} frames, {n_false} CRC-valid false (shifted or garbled), "
          f"{len(sent) * 46 - len(wire)} "
          f"bytes dropped; {stored} samples stored, {impossible} impossible, {wrong} possible "
          f"but not what the sub sent; rejected crc {p.bad_checksum} range "
          f"{g['rejected_range']} time {g['rejected_time']} seq {g['rejected_seq']}, "
          f"duplicates {g['duplicates']}, held {g['frames_held']}; {delivered_intact} of "
          f"{intact.sum()} intact frames delivered")
    assert impossible == 0
    assert delivered_intact >= 0.99 * intact.sum()
    assert g["rejected_range"] + g["rejected_time"] + g["rejected_seq"] > 0.9 * n_false
    assert min(g["rejected_range"], g["rejected_time"], g["rejected_seq"]) > 300
    assert p.bad_checksum > 10_000 and g["frames_held"] <= LIMITS.resync_frames


def test_without_the_gate_the_fuzz_stream_would_store_impossible_samples():
    """The fuzz can fail: the same kind of stream through the parser alone gives impossible
    samples, through ``LinkIntake`` none."""
    wire, sent, _, n_false = fuzz_stream(30_000, seed=11, shifted_rate=0.01, drop_rate=1e-3,
                                         garbled_rate=0.002)
    frames = [f for f in sf.FrameParser().feed(wire) if isinstance(f, sf.DataFrame)]
    ungated = [Sample(0.0, f.t_us * 1e-6, f.seq, f.g_ms2, f.m_uT, f.temp_c, f.status)
               for f in frames]
    gated, _ = LinkIntake().feed(wire, 0.0)
    assert n_false > 300
    assert check(ungated, sent)[0].sum() > 100
    assert check(gated, sent)[0].sum() == 0


# --- the clock fit and a 10¹⁹ µs stamp ---------------------------------------------------------

def test_one_stamp_of_10_to_the_19_us_leaves_the_fitted_clock_rate_within_1_ppm(make_sub):
    """Issue 10.2: the rate went to 9.9 × 10⁻¹⁴ with such a stamp.  The gate rejects the
    frame; and were one to reach the fit, the fit would not move."""
    sim, sub = make_sub(seed=12)
    sub.start_streaming()
    samples = stream(sub, 100)
    sim.forge_data(t_offset_us=10**19)
    samples += stream(sub, 300)
    samples, _ = finish(sub, samples)
    assert sub.stats().rejected_time == 1
    assert max(s.device_time_s for s in samples) < 1e3  # it never became a sample
    clean = sub_clock_fit(samples)
    wild = samples[:200] + [samples[200]._replace(device_time_s=1e13)] + samples[201:]
    fit = sub_clock_fit(wild)
    shift = abs(fit.rate / clean.rate - 1)
    print(f"clock rate {clean.rate:.9g} clean, {fit.rate:.9g} with a 1e19 µs stamp: "
          f"shift {shift:.2g}")
    assert clean.rate == pytest.approx(1.0, rel=1e-6)  # one clock for sub and host
    assert shift <= 1e-6
    assert abs(fit.to_host(samples[300].device_time_s) -
               clean.to_host(samples[300].device_time_s)) < 1e-6


# --- the acquisition: link events during the run, one clock fit per sub epoch ------------------

def test_the_acquisition_hands_on_a_reset_while_running_and_pairs_across_it(bench):
    """On the lock-step bench (the real drivers, the table spinning at 30°/s): the reset's
    link event reaches ``on_event`` while the stream goes on, and the samples after it are
    paired with the new clock, those before it with the old one."""
    tt, clock, sim = bench.turntable, bench.clock, bench.sim
    tt.enable(None)
    tt.home(None)
    tt.rotate(Axis.OUTER, 30.0, 300.0)
    tt.wait_at_rate(Axis.OUTER, 10.0)
    devices = bench.devices
    acq = Acquisition(devices.sensor, devices.recorder, devices.rate_hz, clock)
    out: list[Sample] = []
    events: list[tuple] = []
    acq.start(out.extend, on_event=lambda device, message, **data: events.append(
        (device, message, data)))
    try:
        acq.set_segment("a")
        acq.wait_samples("a", 40, 30.0)
        sim.sensor.reset()
        deadline = clock.now() + 5.0
        while not events:  # handed on while the stream goes on, not at the end
            assert clock.now() < deadline, "no link event"
            clock.sleep(0.05)
        acq.wait_samples("a", 160, 30.0)
    finally:
        acq.stop()
        tt.stop_all()
    [(device, message, data)] = events
    assert device == "sensor" and "reset" in message and data["event"] == "device_reset"
    assert acq.link_events == [{"message": message, **data}]
    origin = sim.sensor.clock_origin_s  # lock-step: a frame arrives when it is sampled
    old = [s for s in out if abs(s.host_time_s - s.device_time_s) < 0.01]
    new = [s for s in out if abs(s.host_time_s - s.device_time_s - origin) < 0.01]
    assert sorted(s.seq for s in old) == list(range(len(old))) and len(old) >= 40
    assert sorted(s.seq for s in new) == list(range(len(new))) and len(new) >= 110
    assert len(old) + len(new) == len(out)
    for part, offset in ((old, 0.0), (new, origin)):
        paired = [s for s in part if s.outer_deg is not None]
        assert len(paired) >= len(part) - 3  # the last few may not be bracketed by polls
        truth = np.array([sim.motion.angles_at(s.device_time_s + offset)[0] for s in paired])
        error = wrap180(np.array([s.outer_deg for s in paired]) - truth)
        bound = np.array([s.pair_bound_s for s in paired]) * 30.0
        assert np.all(np.abs(error) <= bound + 1e-6)


# --- the lock-step bench: a drilling recording over a faulty line ------------------------------

def link_counters(store, summary) -> dict:  # noqa: ANN001
    [event] = [e for e in store.events(summary.run, kind="device")
               if "link counters at the end of the run" in e.message]
    return dict(event.data)


@pytest.fixture(scope="module")
def faulty_drilling(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One short drilling run (6 s at 2 rad/s) over a line that carries a CRC-valid frame
    2³⁰ ahead after 40 samples and a reset without STARTED after 100: the tests below read
    its records (one lock-step run of the procedure for the module)."""
    folder: Path = tmp_path_factory.mktemp("faulty-drilling")
    config = BenchConfig(store=StoreConfig(path=str(folder / "store.sqlite")))
    with Store.open(folder / "store.sqlite") as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        forge = when_recorded("spin", 40,
                              lambda: bench.sim.sensor.forge_data(seq_offset=2**30))
        reset = when_recorded("spin", 100, bench.sim.sensor.reset)
        summary = run(bench, store, "drilling-sim", "duration_s=6", "methods=lm",
                      "spin_rad_s=2", subscribers=[forge, reset])
        yield {"bench": bench, "store": store, "summary": summary,
               "rows": store.sample_rows(summary.run, ["spin"])}


def test_a_drilling_run_goes_through_a_forged_frame_far_ahead(faulty_drilling):
    """Issue 10.1: such a line stopped the run at 112 of 400 samples."""
    store, summary = faulty_drilling["store"], faulty_drilling["summary"]
    assert summary.status == "finished", summary.outcome
    assert len(faulty_drilling["rows"]) >= 6 * 20  # every sample the plan asked for
    stats = link_counters(store, summary)
    assert (stats["rejected_seq"], stats["frames_lost"], stats["samples_overflowed"]) == \
        (1, 0, 0)
    assert stats["stream_jumps"] == 0 and stats["device_resets"] == 1  # the reset below


def test_a_drilling_run_follows_a_reset_and_pairs_the_samples_after_it(faulty_drilling):
    bench, store, summary = (faulty_drilling[k] for k in ("bench", "store", "summary"))
    rows = faulty_drilling["rows"]
    assert summary.status == "finished", summary.outcome
    k = next(i for i in range(1, len(rows)) if rows[i].seq < rows[i - 1].seq)
    after = [r for r in rows[k:] if r.outer_deg is not None]
    assert k >= 100 and len(after) >= len(rows) - k - 5 >= 10
    origin = bench.sim.sensor.clock_origin_s
    truth = np.array([bench.sim.motion.angles_at(r.device_time_s + origin)[0] for r in after])
    error = wrap180(np.array([r.outer_deg for r in after]) - truth)
    bound = np.array([r.pair_bound_s for r in after]) * np.degrees(2.0)
    assert np.all(np.abs(error) <= bound + 1e-6)  # the new clock, not the old one
    stats = link_counters(store, summary)
    assert stats["device_resets"] == 1 and stats["frames_lost"] == 0
    # recorded while the run went on: a device event among the spin's records
    [event] = [e for e in store.events(summary.run, kind="device")
               if (e.data or {}).get("event") == "device_reset"]
    assert event.message.startswith("sensor: sensor sub reset") and event.data["to_seq"] == 0
    end = [e for e in store.events(summary.run, kind="device") if "end of the run" in e.message]
    assert event.id < end[0].id


def test_link_stats_keep_every_old_key_and_add_the_rejections():
    old = {"frames_good", "bad_checksum", "bad_header", "bytes_discarded", "unknown_type",
           "samples", "frames_lost", "gaps", "duplicates", "device_restarts",
           "stale_replies", "retries", "samples_overflowed", "callback_errors"}
    keys = set(LinkStats.__dataclass_fields__)
    assert old <= keys
    assert {"rejected_crc", "rejected_range", "rejected_time", "rejected_seq",
            "device_resets", "stream_jumps", "frames_held"} == keys - old
    gate = set(FrameGate().counts())
    assert gate <= keys and {f"rejected_{r}" for r in ("range", "time", "seq")} <= gate


# --- what the gate must let through: the protocol's own time steps --------------------------

@pytest.mark.parametrize("seed", [15, 14])
def test_rate_changes_stops_starts_and_lost_frames_pass_the_gate_untouched(make_sub, seed):
    """Every documented exception to "one period later" (a new rate, a new stream, frames
    lost around them, the 32-bit wrap) is accepted: no frame the sub sent is rejected.
    (Seed 14 loses the first frame of the stream restarted at 1 Hz.)"""
    sim, sub = make_sub(seed=seed, drop_probability=0.1, first_seq=2**32 - 150)
    samples: list[Sample] = []
    sub.start_streaming()
    for rate in (50, 5, 100, 1, 20, 10, 100):
        samples += stream(sub, 40 if rate > 1 else 3)
        sub.set_rate(rate)
        if rate == 1:  # a new stream after a stop, at the new rate
            sub.stop_streaming()
            sub.start_streaming()
    samples, next_seq = finish(sub, samples + stream(sub, 30))
    c, st = sim.counters(), sub.stats()
    assert c.frames_dropped > 10 and st.frames_lost == c.frames_dropped
    assert len(samples) == st.samples == c.frames_sent
    assert rejected(st) == (0, 0, 0) and st.duplicates == 0
    assert (st.device_resets, st.stream_jumps, st.device_restarts) == (0, 0, 0)
    assert sub.take_link_events() == []
    seqs = [(s.seq - (2**32 - 150)) % 2**32 for s in samples]
    assert seqs == sorted(seqs) and next_seq == (2**32 - 150 + c.frames_sampled) % 2**32


def test_a_held_frame_the_stream_catches_up_with_is_dropped_not_delivered():
    """A false frame two ahead on the stream's own line waits for confirmation; the real
    frames of those seqs come first, and a later gap must not confirm the false one."""
    def frame(seq: int, bx: float = 1.0) -> sf.DataFrame:
        return sf.DataFrame(seq, 1_000_000 + PERIOD_US * seq, (0.0, 0.0, 9.8), (bx, 0.0, 40.0),
                            25.0, 0)

    gate = FrameGate()
    gate.on_state(sf.STARTED, True, 20, 0)
    out = [f for k in range(498) for f in gate.accept(frame(k))]
    for f in (frame(500, bx=7.0), frame(498), frame(499), frame(500), frame(502), frame(503)):
        out += gate.accept(f)  # the false 500, then the real stream (501 lost)
    assert [f.seq for f in out] == [*range(501), 502, 503]
    assert [f.m_uT[0] for f in out if f.seq == 500] == [1.0]
    n = gate.n
    assert (n.rejected_seq, n.frames_lost, n.gaps, n.frames_held) == (1, 1, 1, 0)


def test_stopped_settles_every_held_frame():
    """No data frame follows STOPPED: a frame held after a gap is confirmed by its next_seq,
    one off the stream's line can no longer be, and is counted, not left held."""
    def frame(seq: int, t_offset_us: int = 0) -> sf.DataFrame:
        return sf.DataFrame(seq, 1_000_000 + PERIOD_US * seq + t_offset_us, (0.0, 0.0, 9.8),
                            (1.0, 0.0, 40.0), 25.0, 0)

    gate = FrameGate()
    gate.on_state(sf.STARTED, True, 20, 0)
    out = [f for k in range(10) for f in gate.accept(frame(k))]
    out += gate.accept(frame(10, t_offset_us=400_000))  # time off the line: held
    out += gate.accept(frame(12))  # after a gap: held until confirmed
    assert [f.seq for f in out] == list(range(10)) and gate.n.frames_held == 2
    out += gate.on_state(sf.STOPPED, False, 20, 14)
    assert [f.seq for f in out] == [*range(10), 12]
    n = gate.n
    assert (n.frames_held, n.rejected_time, n.frames_lost, n.gaps) == (0, 1, 3, 2)
