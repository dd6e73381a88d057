"""Acquisition: sensor samples, paired with the table's encoder angles, into the store as
they arrive.

A thread takes the sensor driver's samples, gives each the table angles at its own sample
time (``drivers.pairing``: both device clocks mapped to host time, angles interpolated
between encoder polls), labels it with the segment that was being recorded when it was
sampled, and hands it to the store's ``SampleWriter``, which commits at least every half
second.  A sample waits here only until the next encoder poll brackets it (tens of ms);
one the poll never brackets (the table link gone) is stored without angles after a second.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np

from bench.store import RunRef, SampleWriter, Store
from bench.store_schema import SampleRow
from drivers.pairing import AngleRecorder, pair, sub_clock_fit
from drivers.sensor_sub import Sample, SensorSub

CLOCK_HISTORY = 2000  # samples kept for the sub's clock fit
MAX_WAIT_S = 1.0  # host seconds a sample may wait for its angles


class Acquisition:
    def __init__(self, store: Store, sensor: SensorSub, recorder: AngleRecorder,
                 rate_hz: int) -> None:
        self.store, self.sensor, self.recorder = store, sensor, recorder
        self.rate_hz = rate_hz
        self._writer: SampleWriter | None = None
        self._switches: list[tuple[float, str | None]] = [(0.0, None)]  # (host time, label)
        self._counts: Counter[str | None] = Counter()
        self._cond = threading.Condition()
        self._pending: list[Sample] = []
        self._last_poll = 0.0  # host time before the last read of the driver's queue
        self._history: deque[Sample] = deque(maxlen=CLOCK_HISTORY)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._paused = False

    # --- lifecycle ---------------------------------------------------------------------
    def start(self, run: RunRef) -> None:
        self._writer = self.store.sample_writer(run)
        self.recorder.start()
        self.sensor.start_streaming()
        self._thread = threading.Thread(target=self._loop, name="acquisition", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming, store what is left (angles where the recording has them)."""
        try:
            if not self._paused:
                self.sensor.stop_streaming()
        finally:
            self._stop.set()
            if self._thread is not None:
                self._thread.join(timeout=10)
            self._drain(final=True)
            self.recorder.stop()
            if self._writer is not None:
                self._writer.close()

    # --- what procedures use -----------------------------------------------------------
    def set_segment(self, label: str | None) -> None:
        """Samples sampled from now on belong to ``label`` (None: between segments);
        a paused stream starts again for a segment."""
        if label is not None and self._paused:
            self.sensor.start_streaming()
            self._paused = False
        with self._cond:
            self._switches.append((time.monotonic(), label))

    def pause(self) -> None:
        """Stop the stream while nothing is measured (e.g. while solving); the next
        ``set_segment`` starts it again."""
        if not self._paused:
            self.sensor.stop_streaming()
            self._paused = True

    def wait_samples(self, segment: str, n: int, timeout_s: float) -> None:
        """Block until ``n`` samples of ``segment`` are stored (or the link fails)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._counts[segment] < n:
                self._raise_if_failed()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{self._counts[segment]} of {n} samples of "
                                       f"{segment!r} within {timeout_s:.1f} s")
                self._cond.wait(min(remaining, 0.1))

    def flush(self) -> None:
        """Everything that arrived before this call paired and committed."""
        self._raise_if_failed()
        now = time.monotonic()
        deadline = now + 5.0
        with self._cond:
            while (self._last_poll < now or any(s.host_time_s <= now for s in self._pending)):
                self._raise_if_failed()
                if time.monotonic() > deadline:
                    break
                self._cond.wait(0.02)
        if self._writer is not None:
            self._writer.flush()

    # --- the thread --------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                polled = time.monotonic()
                new = self.sensor.get_samples(timeout_s=0.02)
                with self._cond:
                    self._pending.extend(new)
                    self._history.extend(new)
                self._drain(final=False)
                with self._cond:
                    self._last_poll = polled
                    self._cond.notify_all()
        except BaseException as exc:  # the engine learns of it at its next call
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    def _drain(self, final: bool) -> None:
        with self._cond:
            pending, history = list(self._pending), list(self._history)
        if not pending or self._writer is None:
            return
        outer = inner = np.full(len(pending), np.nan)
        late = np.array([time.monotonic() - s.host_time_s > MAX_WAIT_S for s in pending])
        ready = late | final
        try:
            paired = pair(pending, self.recorder, sub_clock=sub_clock_fit(history))
        except ValueError:  # too few encoder polls or samples yet to pair with
            pass
        else:
            outer, inner = paired.outer_deg, paired.inner_deg
            ready |= paired.valid
        rows = [SampleRow(s.seq, s.host_time_s, s.device_time_s, *s.g_ms2, *s.m_uT, s.temp_c,
                          None if np.isnan(outer[k]) else float(outer[k]),
                          None if np.isnan(inner[k]) else float(inner[k]), self._label(s),
                          s.status)
                for k, s in enumerate(pending) if ready[k]]
        if rows:
            self._writer.add(rows)
        with self._cond:
            self._pending = [s for s, r in zip(pending, ready, strict=True) if not r] + \
                self._pending[len(pending):]
            for row in rows:
                self._counts[row.segment] += 1
            self._cond.notify_all()

    def _label(self, s: Sample) -> str | None:
        times = [t for t, _ in self._switches]
        return self._switches[bisect.bisect_right(times, s.host_time_s) - 1][1]

    def _raise_if_failed(self) -> None:
        if self.error is not None:
            raise self.error


def describe(sensor: SensorSub, turntable: Any) -> dict[str, Any]:
    """Device identities for the run record."""
    ident = sensor.identify()
    return {"sensor": {"model": ident.model, "serial": ident.serial,
                       "firmware": ident.firmware, "protocol": ident.protocol},
            "turntable": {"endpoint": str(turntable.link.endpoint),
                          "register_map": turntable.map.path.name,
                          "map_version": turntable.map.version}}
