"""Give every sensor sample the table angles at the moment it was sampled.

The sub stamps samples with its clock; the turntable reports its encoder angles with its own
(``UPTIME_MS``, read in the same register snapshot).  ``AngleRecorder`` polls the table in a
thread and keeps (table time, outer unwrapped, inner) plus the host times around each read;
``pair`` maps each sample's time sub clock → host → table clock with two lower-envelope
clock fits (``bench/acquisition/clock_map.py``) and interpolates the recorded angles there.  The
error
budget behind ``PairedAngles.time_uncertainty_s`` is derived in ``docs/timing.md``.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from bench.acquisition.clock_map import ClockFit, ClockMap, fit_clock
from bench.clock import HOST, WALL_CLOCK, Clock, ClockThread, next_multiple
from bench.ports import Sample

POLL_PERIOD_S = 0.02  # 50 Hz: the top of the turntable's documented 10–50 Hz
LATENCY_ALLOWANCE_S = 1e-3  # the sub link's unobservable minimum latency (docs/timing.md)
UPTIME_MS_WRAP_S = 2**32 / 1000.0  # the turntable's UPTIME_MS is a u32 of ms
SEGMENT_S = 60.0  # host seconds per pair of local clock fits: drift over it is negligible
MIN_SEGMENT_SAMPLES = 20  # fewer in a span: it borrows the fit over all samples
NEIGHBOURS = 10  # polls each side whose brackets bound the table clock's error locally

AngleRead = Callable[[], tuple[float, float, float | None]]


@dataclass(frozen=True)
class AngleTrack:
    """What the recorder has: per poll the table time, angles, and the host bracket."""

    table_time_s: np.ndarray
    outer_unwrapped_deg: np.ndarray
    inner_deg: np.ndarray
    host_before_s: np.ndarray
    host_after_s: np.ndarray
    clock: ClockFit  # table time → host time, over the whole track
    time_resolution_s: float  # the table clock's tick (its readings are centred in it)

    def __len__(self) -> int:
        return len(self.table_time_s)

    def clock_fit(self, host_from_s: float = -math.inf,
                  host_to_s: float = math.inf) -> ClockFit:
        """The bracketed table-clock fit over the polls in a host-time span (all if fewer
        than two fall in it): local fits follow a drifting crystal."""
        inside = (self.host_after_s >= host_from_s) & (self.host_after_s <= host_to_s)
        if inside.sum() < 2:
            return self.clock
        return fit_clock(np.c_[self.table_time_s, self.host_before_s,
                               self.host_after_s][inside])


class AngleRecorder:
    """Polls ``read() -> (outer_deg, inner_deg, table_time_s | None)`` every ``period_s``.

    ``time_resolution_s`` is the tick of the table's clock (1 ms for ``UPTIME_MS``): readings
    are truncated, so the recorder adds half a tick.  ``read_delays_s`` are known minimum
    delays (request transmission before the device's snapshot, reply transmission after it)
    that tighten the host bracket of each read — zero for Modbus TCP; for RTU compute them
    from the frame sizes and the baud rate.  Without a table clock (``None``) the middle of
    the host bracket stands in for it.  A failed read is counted and polling goes on.
    """

    def __init__(self, read: AngleRead, period_s: float = POLL_PERIOD_S, *,
                 time_resolution_s: float = 0.0, time_wrap_s: float | None = UPTIME_MS_WRAP_S,
                 read_delays_s: tuple[float, float] = (0.0, 0.0),
                 window_s: float = 120.0, clock: Clock = WALL_CLOCK) -> None:
        self.read, self.period_s, self.clock = read, period_s, clock
        self.time_resolution_s, self.time_wrap_s = time_resolution_s, time_wrap_s
        self.read_delays_s = read_delays_s
        self.errors = 0
        self.last_error: BaseException | None = None
        self._rows: list[tuple[float, float, float, float, float]] = []
        self._clock = ClockMap(window_s=window_s)
        self._wraps = 0
        self._lock = threading.Lock()
        self._stop = clock.event()
        self._thread: ClockThread | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def start(self) -> AngleRecorder:
        """Start a new recording (the polls of an earlier one are dropped)."""
        if self._thread is None:
            with self._lock:
                self._rows.clear()
                self._clock = ClockMap(window_s=self._clock.window_s)
                self._wraps = 0
            self._stop.clear()
            self._thread = self.clock.thread(self._loop, "angle-recorder", phase=HOST)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> AngleRecorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll_once()
            except Exception as exc:  # a timed-out read must not end the recording
                self.errors += 1
                self.last_error = exc
            # the next slot on the period's grid (a slow read skips the missed ones): in
            # lock-step the driver's wait polls fall on the same instants
            self._stop.wait(next_multiple(self.clock, self.period_s) - self.clock.now())

    def poll_once(self) -> None:
        """Read the table once and record it (the thread calls this; so may a test)."""
        before = self.clock.now()
        outer, inner, table_t = self.read()
        after = self.clock.now()
        lo, hi = before + self.read_delays_s[0], after - self.read_delays_s[1]
        # no table clock: the host bracket's middle; a truncated clock: the tick's middle
        table_t = 0.5 * (lo + hi) if table_t is None else table_t + 0.5 * self.time_resolution_s
        with self._lock:
            rows = self._rows
            if rows and self.time_wrap_s and table_t + self._wraps * self.time_wrap_s < \
                    rows[-1][0] - 0.5 * self.time_wrap_s:
                self._wraps += 1
            table_t += self._wraps * self.time_wrap_s
            rows.append((table_t, self._unwrap(table_t, float(outer)), float(inner), lo, hi))
            self._clock.add_bracket(table_t, lo, hi)

    def _unwrap(self, t: float, outer: float) -> float:
        """Continue the outer angle from the last two polls' rate (not just the nearest
        turn), so a spin of more than 180° per poll still unwraps while the rate is steady."""
        rows = self._rows
        if not rows:
            return outer
        t1, u1 = rows[-1][0], rows[-1][1]
        rate = 0.0
        if len(rows) > 1 and t1 > rows[-2][0]:
            rate = (u1 - rows[-2][1]) / (t1 - rows[-2][0])
        predicted = u1 + rate * (t - t1)
        return outer + 360.0 * round((predicted - outer) / 360.0)

    def track(self) -> AngleTrack:
        """A snapshot of the recording and its clock fit (table → host)."""
        with self._lock:
            rows = np.array(self._rows, float).reshape(-1, 5)
            rows = rows[np.r_[True, np.diff(rows[:, 0]) > 0]]  # one poll per clock tick
        clock = fit_clock(rows[:, [0, 3, 4]]) if len(rows) > 1 else ClockFit.identity()
        return AngleTrack(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4], clock,
                          self.time_resolution_s)

    def clock_fit(self) -> ClockFit:
        """The live table-clock fit over the last ``window_s`` (table → host)."""
        with self._lock:
            return self._clock.fit()


@dataclass(frozen=True)
class PairedAngles:
    """Table angles per sample.  NaN (and ``valid`` False) unless the sample lies between the
    recording's second and second-to-last polls."""

    outer_deg: np.ndarray  # [0, 360)
    outer_unwrapped_deg: np.ndarray
    inner_deg: np.ndarray
    table_time_s: np.ndarray  # each sample's time on the table's clock
    time_uncertainty_s: np.ndarray  # bound on the error of table_time_s (table seconds)
    angle_uncertainty_deg: np.ndarray  # bound on the outer angle's error
    valid: np.ndarray


def sub_clock_fit(samples: Sequence[Sample]) -> ClockFit:
    """The sub's clock against host time, from the samples' own stamps (one-sided)."""
    obs = np.array([(s.device_time_s, np.nan, s.host_time_s) for s in samples], float)
    return fit_clock(obs.reshape(-1, 3))


def pair(samples: Sequence[Sample], recorder: AngleRecorder | AngleTrack, *,
         sub_clock: ClockFit | None = None, segment_s: float = SEGMENT_S,
         latency_allowance_s: float = LATENCY_ALLOWANCE_S,
         known_latency_s: float = 0.0) -> PairedAngles:
    """Table angles at each sample's time, with a per-sample error bound.

    Both clock fits are local: the samples are cut into spans of about ``segment_s`` of host
    time, and each span gets its own sub-clock fit (unless ``sub_clock`` is given: pass a fit
    over a longer stream when pairing a few samples) and table-clock fit.
    ``known_latency_s`` is the known part of the sub link's latency (46 × 10 / baud = 4.0 ms
    of frame transmission at 115200 on hardware, 0 on a pty); ``latency_allowance_s`` bounds
    the rest, which no one-sided measurement can see.
    """
    track = recorder.track() if isinstance(recorder, AngleRecorder) else recorder
    if len(track) < 4:
        raise ValueError("the angle recording needs four polls or more")
    n = len(samples)
    dev = np.fromiter((s.device_time_s for s in samples), float, n)
    host = np.fromiter((s.host_time_s for s in samples), float, n)
    cols = np.full((5, n), np.nan)  # outer_u, inner, table time, u_t, u_angle
    if n:
        whole = sub_clock
        k = max(1, math.ceil((host.max() - host.min()) / segment_s))
        seg = np.minimum(((host - host.min()) / segment_s).astype(int), k - 1)
        for j in range(k):
            idx = np.flatnonzero(seg == j)
            if idx.size == 0:
                continue
            fit = sub_clock
            if fit is None and idx.size >= MIN_SEGMENT_SAMPLES:
                fit = fit_clock(np.c_[dev[idx], np.full(idx.size, np.nan), host[idx]])
            if fit is None:  # too few samples in this span for a fit of its own
                whole = whole or sub_clock_fit(samples)
                fit = whole
            table = track.clock_fit(host[idx].min() - 0.1 * segment_s,
                                    host[idx].max() + 0.1 * segment_s)
            cols[:, idx] = _pair_span(dev[idx], fit, table, track, latency_allowance_s,
                                      known_latency_s)
    outer_u, inner, t, u_t, u_angle = cols
    return PairedAngles(np.mod(outer_u, 360.0), outer_u, inner, t, u_t, u_angle,
                        ~np.isnan(outer_u))


def _local_min(x: np.ndarray, k: int) -> np.ndarray:
    """Minimum over the ``k`` neighbours on each side."""
    padded = np.pad(x, k, constant_values=np.inf)
    return sliding_window_view(padded, 2 * k + 1).min(axis=1)


def _pair_span(dev: np.ndarray, sub: ClockFit, table: ClockFit, track: AngleTrack,
               allowance_s: float, known_latency_s: float) -> np.ndarray:
    """Rows outer_u, inner, table time, u_t, u_angle for one span (NaN outside the track).

    The table clock's error is bounded locally: the snapshot of each poll lies inside its
    host bracket, so the fit is off by at most its distance to the bracket's far end, and
    the tightest of the nearby polls bounds it at a sample; a table clock that is not linear
    over the span widens the bound where it bends.  The sub's clock is one-sided: its fit
    is trusted to be linear over the span (a crystal's drift over a minute is µs) and its
    unobservable latency floor is ``allowance_s``.
    """
    t = np.asarray(table.to_device(np.asarray(sub.to_host(dev)) - known_latency_s), float)
    tt, outer_u = track.table_time_s, track.outer_unwrapped_deg
    # The chord between two polls is off by at most (v_max − v_min) × T / 4 whatever the
    # velocity does inside the interval (a kink mid-interval is the worst case).  v_min and
    # v_max come from the interval's own slope and its neighbours'; the spread that the
    # clock tick alone puts into those slopes (≤ 2 |v| q / T) is not motion, so it goes.
    dt = np.diff(tt)
    slope = np.diff(outer_u) / dt
    i = np.clip(np.searchsorted(tt, t) - 1, 0, len(dt) - 1)
    around = np.stack([np.maximum(i - 1, 0), i, np.minimum(i + 1, len(dt) - 1)])
    neigh = slope[around]
    rate = np.max(np.abs(neigh), axis=0)
    tick_spread = 2.0 * rate * track.time_resolution_s / np.min(dt[around], axis=0)
    spread = np.maximum(np.ptp(neigh, axis=0) - tick_spread, 0.0)

    on_table = np.asarray(table.to_host(tt))
    reach = np.maximum(on_table - track.host_before_s, track.host_after_s - on_table)
    reach = _local_min(reach, NEIGHBOURS)
    u_host = sub.resolution_s + allowance_s + np.minimum(reach[i], reach[i + 1])
    u_t = u_host / table.rate + track.time_resolution_s
    u_angle = rate * u_t + spread * dt[i] / 4.0
    rows = np.stack([np.interp(t, tt, outer_u), np.interp(t, tt, track.inner_deg), t, u_t,
                     u_angle])
    # a sample needs a poll interval on each side of its own: the neighbours' slopes are
    # what bound the interpolation, and a track's end has none
    rows[:, (t < tt[1]) | (t > tt[-2])] = np.nan
    return rows
