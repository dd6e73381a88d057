"""The plausibility gate between the sensor sub's frame parser and its samples.

CRC-16 lets about one frame in 2¹⁶ through that is not what the sub sent (a byte lost in a
UART overrun shifts the rest of the frame under the CRC), and a single such frame with a
sequence number far ahead used to make every later frame look old.  The gate decides, frame
by frame, whether a CRC-valid data frame can be the sub's, and only frames it accepts become
samples.  ``docs/sensor-sub-protocol.md`` ("The plausibility gate") is the contract; every
limit is in ``GateLimits`` and the page names the same values.

- **range**: every axis within the sensor's range (±8 g, ±1000 µT, one wire count of
  margin), the temperature within ``temp_limits_c``, no reserved status bit set, ``t_us``
  below ``max_device_time_us``.  A frame out of range is dropped at once.
- **baseline**: the last accepted frame (seq, t_us) and the output period.  A frame that
  follows it (seq + 1, t_us + one period, or a documented exception: the first frame of a
  stream after STARTED, the first at a new rate) is accepted at once: that is every frame of
  a healthy line.
- **held**: any other frame is held, never delivered on its own.  A frame after a gap
  (seq ahead by 2 … ``seq_window`` with its time where the gap puts it) is delivered when the
  next frame or a state reply confirms it.  A frame that disagrees with the baseline (seq
  outside the window or behind it, time off) is delivered only if ``resync_frames``
  mutually consistent frames follow the same new line: then the line is adopted (a device
  reset if seq or time went back, a stream jump otherwise) and recorded as a link event.
  Held frames that nothing confirms are dropped and counted by reason once the baseline has
  taken ``resync_frames`` frames after them, or at STOPPED (no frame follows it).
- **duplicates**: a frame equal in every field to one accepted recently is dropped and
  counted (a sub that reset can repeat an old (seq, t_us) with new readings: not a repeat).

The gate is single-threaded (the driver calls it under its lock) and costs one dict insert
and a few comparisons per healthy frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers import sensor_frames as sf

SEQ_MOD = 2**32
_HALF = 2**31
STANDARD_GRAVITY = 9.80665
_KNOWN_STATUS = int(sf.Status.WARMING_UP | sf.Status.MAG_OVERRANGE | sf.Status.ACCEL_OVERRANGE
                    | sf.Status.RATE_CHANGED | sf.Status.STREAM_START | sf.Status.CORRECTED)

# reasons a frame is rejected (the link counters are rejected_<reason>; crc is the parser's)
CRC, RANGE, TIME, SEQ = "crc", "range", "time", "seq"
REASONS = (CRC, RANGE, TIME, SEQ)
# link events
DEVICE_RESET, STREAM_JUMP, DEVICE_RESTART = "device_reset", "stream_jump", "device_restart"


@dataclass(frozen=True)
class GateLimits:
    """Every number the gate decides by (``docs/sensor-sub-protocol.md`` lists the same)."""

    seq_window: int = 1000  # frames: how far ahead a seq may jump and still continue the line
    time_tolerance_us: int = 1000  # |t_us − where seq puts it|; < half the shortest period
    resync_frames: int = 3  # consistent frames on a new line before it replaces the baseline
    accel_limit_ms2: float = 8 * STANDARD_GRAVITY  # the accelerometer's range, per axis
    mag_limit_uT: float = 1000.0  # the magnetometer's range, per axis
    temp_limits_c: tuple[float, float] = (-55.0, 200.0)
    max_device_time_us: int = 100 * 31_557_600 * 10**6  # 100 years of the sub's clock
    periods_us: tuple[int, ...] = tuple(10**6 // r for r in sf.ALLOWED_RATES_HZ)
    recent_frames: int = 256  # accepted frames remembered to recognise a duplicate
    max_held_lines: int = 4  # candidate lines held at once (the oldest goes first)


LIMITS = GateLimits()


@dataclass
class _Line:
    """Held frames that agree with one another (seq and t_us on one line)."""

    frames: list[sf.DataFrame]
    reason: str  # why the first was not accepted: what it counts as if dropped
    continues: bool  # the first continues the baseline after a gap: one confirmation will do
    period_us: int | None  # the period the next frame of this line must show
    touched: int  # the gate's taken count when the line last grew


@dataclass
class GateCounts:
    """What the gate did; ``FrameGate.counts`` gives it as flat ints for the link stats."""

    accepted: int = 0
    rejected_range: int = 0
    rejected_time: int = 0
    rejected_seq: int = 0
    duplicates: int = 0
    frames_lost: int = 0  # sum of the seq gaps between accepted frames (and before STOPPED)
    gaps: int = 0
    device_restarts: int = 0  # a state reply's next_seq lay behind: numbering restarted
    device_resets: int = 0  # the stream's own seq or time went back (no STARTED)
    stream_jumps: int = 0  # the stream moved to a new line ahead (seq or time)
    frames_held: int = 0  # held now, waiting for confirmation (not a counter)


@dataclass
class FrameGate:
    """Plausibility gate: ``accept(frame)`` and ``on_state(...)`` return the frames to deliver,
    in order; ``events`` collects link events (device resets, stream jumps, restarts)."""

    limits: GateLimits = LIMITS
    n: GateCounts = field(default_factory=GateCounts)
    events: deque[dict[str, Any]] = field(default_factory=deque)

    def __post_init__(self) -> None:
        lim = self.limits
        if not 2 * lim.time_tolerance_us < min(lim.periods_us):
            raise ValueError("time_tolerance_us must be below half the shortest period")
        self._g_lim = lim.accel_limit_ms2 + sf.G_LSB_MS2  # one wire count of margin
        self._m_lim = lim.mag_limit_uT + sf.B_LSB_UT
        self._t_lo, self._t_hi = lim.temp_limits_c
        self._seq: int | None = None  # the baseline: the last frame accepted
        self._t: int | None = None  # its t_us (None: a STARTED told only where seq goes on)
        self._period: int | None = None  # µs between frames at the current rate
        self._new_period: int | None = None  # announced by a state reply, not seen yet
        self._start_armed = False  # STARTED seen: a STREAM_START frame may jump in time
        self._lines: list[_Line] = []
        # the last recent_frames accepted frames, at seq mod recent_frames (seqs only grow
        # between resets, so a slot holds the latest frame of its residue)
        self._recent: list[sf.DataFrame | None] = [None] * lim.recent_frames
        self._tol = lim.time_tolerance_us

    # --- frames ------------------------------------------------------------------------

    def accept(self, f: sf.DataFrame) -> list[sf.DataFrame]:
        """The frames to deliver now (``f``, held frames it confirms, or none)."""
        g, m, temp = f.g_ms2, f.m_uT, f.temp_c
        gl, ml = self._g_lim, self._m_lim
        if not (-gl <= g[0] <= gl and -gl <= g[1] <= gl and -gl <= g[2] <= gl
                and -ml <= m[0] <= ml and -ml <= m[1] <= ml and -ml <= m[2] <= ml
                and self._t_lo <= temp <= self._t_hi and not f.status & ~_KNOWN_STATUS):
            self.n.rejected_range += 1
            return []
        if f.t_us > self.limits.max_device_time_us:
            self.n.rejected_time += 1
            return []
        seq, t, period = self._seq, self._t, self._period
        if (seq is not None and t is not None and period is not None
                and (f.seq - seq) % SEQ_MOD == 1 and abs(f.t_us - t - period) <= self._tol):
            # the next frame of a healthy line: _take inlined (10⁵ frames/s go through here)
            self._seq, self._t = f.seq, f.t_us
            self._start_armed = False
            self.n.accepted += 1
            recent = self._recent
            recent[f.seq % len(recent)] = f
            if self._lines:
                self._age_lines()
            return [f]
        return self._slow(f)

    def _slow(self, f: sf.DataFrame) -> list[sf.DataFrame]:
        # no baseline yet (d = 0): nothing to compare with, lock on to a consistent line
        d = 0 if self._seq is None else (f.seq - self._seq) % SEQ_MOD
        if d == 1:
            follows, period = self._follows(f)
            if follows:
                self._take(f, 1)
                self._period = period
                if period == self._new_period:
                    self._new_period = None
                if self._lines:
                    self._age_lines()
                return [f]
        if self._seq is not None and (d == 0 or d >= _HALF) and \
                self._recent[f.seq % len(self._recent)] == f:
            self.n.duplicates += 1  # a frame taken before, again
            return []
        if self._lines:
            self._age_lines()
        for line in self._lines:
            if f in line.frames:
                self.n.duplicates += 1
                return []
        # A frame on the baseline's line (after a gap) can only confirm a frame held after
        # a gap; one off it can only join a line that is off it too.
        continues, period = (self._continues(f, d) if 0 < d <= self.limits.seq_window
                             else (False, None))
        for line in self._lines:
            if line.continues == continues and self._extends(line, f):
                return self._grow(line, f)
        if continues:
            return self._hold(f, SEQ, continues=True, period=period)
        return self._hold(f, TIME if 0 < d <= self.limits.seq_window else SEQ,
                          continues=False, period=None)

    def _follows(self, f: sf.DataFrame) -> tuple[bool, int | None]:
        """Whether ``f`` (seq + 1) may be taken at once with a time other than one period
        (the protocol's exceptions), and the period from then on."""
        t, period = self._t, self._period
        if t is None:
            return True, period  # the first frame after a STARTED: only its seq is known
        dt = f.t_us - t
        if f.status & sf.STREAM_START and self._start_armed:
            return dt > 0, self._new_period or period  # a new stream: any step forward
        if f.status & sf.RATE_CHANGED or self._new_period is not None or period is None:
            new = self._a_period(dt)  # the first frame at a new rate: one new period
            return new is not None, new
        return False, period

    def _continues(self, f: sf.DataFrame, d: int) -> tuple[bool, int | None]:
        """Whether ``f`` continues the baseline after ``d − 1`` lost frames (its time where
        they put it), and the period after it."""
        tol, t, period = self.limits.time_tolerance_us, self._t, self._period
        if t is None:
            return True, period
        dt = f.t_us - t
        if period is not None and abs(dt - d * period) <= tol:
            return True, period
        if (f.status & sf.STREAM_START or self._start_armed) and dt > 0:
            # a new stream (after STARTED, which gave its seq) whose first frames, the one
            # with STREAM_START among them, were lost: its time is only known to go forward
            return True, self._new_period or period
        if period is None:
            one = self._a_period(dt / d)
            return one is not None and abs(dt - d * one) <= tol, one
        for new in self.limits.periods_us:  # a rate change among the lost frames:
            if new == period:  # dt = a·old + (d − a)·new for some 0 ≤ a < d
                continue
            a = round((dt - d * new) / (period - new))
            if 0 <= a < d and abs(dt - a * period - (d - a) * new) <= tol:
                return True, new
        return False, period

    def _a_period(self, dt: float) -> int | None:
        """The allowed period ``dt`` is (within the tolerance), if any."""
        tol = self.limits.time_tolerance_us
        for period in self.limits.periods_us:
            if abs(dt - period) <= tol:
                return period
        return None

    def _take(self, f: sf.DataFrame, d: int) -> None:
        """Make ``f`` the baseline, ``d`` frames after the last."""
        n = self.n
        if d > 1:
            n.frames_lost += d - 1
            n.gaps += 1
        self._seq, self._t = f.seq, f.t_us
        self._start_armed = False
        n.accepted += 1
        self._recent[f.seq % len(self._recent)] = f

    # --- held lines --------------------------------------------------------------------

    def _extends(self, line: _Line, f: sf.DataFrame) -> bool:
        last = line.frames[-1]
        d = (f.seq - last.seq) % SEQ_MOD
        if not 0 < d <= self.limits.seq_window:
            return False
        dt, tol = f.t_us - last.t_us, self.limits.time_tolerance_us
        if line.period_us is not None:
            return abs(dt - d * line.period_us) <= tol
        for period in self.limits.periods_us:
            if abs(dt - d * period) <= tol:
                line.period_us = period
                return True
        return False

    def _hold(self, f: sf.DataFrame, reason: str, *, continues: bool,
              period: int | None) -> list[sf.DataFrame]:
        if len(self._lines) >= self.limits.max_held_lines:
            self._drop(self._lines.pop(0))
        self._lines.append(_Line([f], reason, continues, period, self.n.accepted))
        self.n.frames_held += 1
        return []

    def _grow(self, line: _Line, f: sf.DataFrame) -> list[sf.DataFrame]:
        line.frames.append(f)
        line.touched = self.n.accepted
        self.n.frames_held += 1
        need = 2 if line.continues else self.limits.resync_frames
        return self._adopt(line) if len(line.frames) >= need else []

    def _adopt(self, line: _Line, event: bool = True) -> list[sf.DataFrame]:
        """Deliver a held line and make its last frame the baseline; every other held line
        is dropped (it disagrees with the one adopted)."""
        for other in self._lines:
            if other is not line:
                self._drop(other)
        self._lines.clear()
        self.n.frames_held = 0
        first = line.frames[0]
        if line.continues and self._seq is not None:
            self._take(first, (first.seq - self._seq) % SEQ_MOD)
        else:
            if event and self._seq is not None:
                self._record_resync(line)
            self._seq = self._t = self._new_period = None
            if line.period_us is not None:
                self._period = line.period_us
            self._forget_recent()
            self._take(first, 1)
        for prev, f in zip(line.frames, line.frames[1:], strict=False):
            self._take(f, (f.seq - prev.seq) % SEQ_MOD)
        if line.period_us is not None:
            self._period = line.period_us
            if line.period_us == self._new_period:
                self._new_period = None
        return list(line.frames)

    def _forget_recent(self) -> None:
        """A new numbering: frames of the old one are no repeats of the new one's."""
        self._recent = [None] * self.limits.recent_frames

    def _record_resync(self, line: _Line) -> None:
        first = line.frames[0]
        assert self._seq is not None
        back_seq = (first.seq - self._seq) % SEQ_MOD >= _HALF or first.seq == self._seq
        back_time = self._t is not None and first.t_us <= self._t
        kind = DEVICE_RESET if back_seq or back_time else STREAM_JUMP
        if kind == DEVICE_RESET:
            self.n.device_resets += 1
            what = "sensor sub reset (sequence restarted or time went back, no STARTED)"
        else:
            self.n.stream_jumps += 1
            what = "sensor stream jumped ahead"
        old_t = "?" if self._t is None else f"{self._t / 1e6:.6f} s"
        self.events.append({
            "event": kind,
            "message": f"{what}: seq {self._seq} → {first.seq}, device time {old_t} → "
                       f"{first.t_us / 1e6:.6f} s; followed after {len(line.frames)} "
                       "consistent frames",
            "from_seq": self._seq, "to_seq": first.seq,
            "from_device_time_s": None if self._t is None else self._t / 1e6,
            "to_device_time_s": first.t_us / 1e6, "frames": len(line.frames)})

    def _drop(self, line: _Line) -> None:
        k = len(line.frames)  # the later frames agree with the first: they share its fault
        self.n.frames_held -= k
        if line.reason == TIME:
            self.n.rejected_time += k
        else:
            self.n.rejected_seq += k

    def _age_lines(self) -> None:
        """Drop held lines the healthy baseline has outlived, and frames held after a gap
        that the baseline has passed (the real frame of that seq came: they were false)."""
        limit, taken = self.limits.resync_frames, self.n.accepted
        keep = []
        for line in self._lines:
            if taken - line.touched >= limit or (line.continues and not self._ahead(line)):
                self._drop(line)
            else:
                keep.append(line)
        self._lines = keep

    def _ahead(self, line: _Line) -> bool:
        """Whether the line's first frame still lies ahead of the baseline, in the window."""
        return self._seq is None or \
            0 < (line.frames[0].seq - self._seq) % SEQ_MOD <= self.limits.seq_window

    # --- state replies -----------------------------------------------------------------

    def on_state(self, reply_type: int, streaming: bool, rate_hz: int,
                 next_seq: int) -> list[sf.DataFrame]:
        """Use a state reply (PONG, STARTED, STOPPED, RATE_SET): every frame before it in the
        stream carries a seq below ``next_seq``.  Returns held frames it confirms."""
        before = (next_seq - 1) % SEQ_MOD
        period = 10**6 // rate_hz if rate_hz in sf.ALLOWED_RATES_HZ else None
        out: list[sf.DataFrame] = []
        if self._seq is not None and (before - self._seq) % SEQ_MOD >= _HALF:
            self.n.device_restarts += 1  # the device's numbering is behind ours: restarted
            self.events.append({
                "event": DEVICE_RESTART,
                "message": f"sensor sub restarted: its next seq is {next_seq}, the stream "
                           f"was at {self._seq}",
                "from_seq": self._seq, "to_seq": before})
            self._seq = self._t = None
            self._forget_recent()
        out += self._confirm(before)
        if self._seq is None and reply_type == sf.STARTED:
            self._seq, self._t = before, None
        if reply_type == sf.STOPPED:  # nothing follows STOPPED: held frames stay unconfirmed
            for line in self._lines:
                self._drop(line)
            self._lines.clear()
            d = 0 if self._seq is None else (before - self._seq) % SEQ_MOD
            if 0 < d < _HALF:  # and the frames after the last one taken were lost
                self.n.frames_lost += d
                self.n.gaps += 1
                if self._t is not None and self._period is not None:
                    self._t += d * self._period
                self._seq = before
        if reply_type == sf.STARTED:
            self._start_armed = True
        if period is not None and period != self._period:
            if streaming and self._seq is not None and self._t is not None:
                self._new_period = period  # the next frames show it (RATE_CHANGED)
            else:
                self._period, self._new_period = period, None
        return out

    def _confirm(self, before: int) -> list[sf.DataFrame]:
        """Held lines the device's numbering confirms (their last seq ≤ ``before``) are
        adopted; lines with seqs the device has not sampled yet are dropped."""
        out: list[sf.DataFrame] = []
        window = self.limits.seq_window
        for line in list(self._lines):
            if line not in self._lines:
                continue
            ahead = (line.frames[-1].seq - before) % SEQ_MOD
            if 0 < ahead < _HALF:  # not sampled yet: not the device's
                self._lines.remove(line)
                self._drop(line)
                continue
            if (before - line.frames[-1].seq) % SEQ_MOD > window:
                continue
            if self._seq is None:
                out += self._adopt(line, event=False)
            elif line.continues and self._ahead(line):
                out += self._adopt(line)
        return out

    # --- what the driver reports -------------------------------------------------------

    def counts(self) -> Mapping[str, int]:
        n = self.n
        return {"rejected_range": n.rejected_range, "rejected_time": n.rejected_time,
                "rejected_seq": n.rejected_seq, "duplicates": n.duplicates,
                "frames_lost": n.frames_lost, "gaps": n.gaps,
                "device_restarts": n.device_restarts, "device_resets": n.device_resets,
                "stream_jumps": n.stream_jumps, "frames_held": n.frames_held}

    @property
    def baseline(self) -> tuple[int | None, int | None]:
        """(seq, t_us) of the last frame accepted (t_us None right after a STARTED)."""
        return self._seq, self._t
