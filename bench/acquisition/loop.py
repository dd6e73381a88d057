"""Acquisition: sensor samples, paired with the table's encoder angles, handed on as they
arrive (as ``SampleBatch`` records, which the store commits at least every half second).

A thread wakes every ``TICK_S`` of the run clock, takes what the sensor stream has queued,
gives each sample the table angles at its own sample time (``bench.acquisition.pairing``: both
device
clocks mapped to host time, angles interpolated between encoder polls) with the bound on
that pairing's time error, labels it with the segment that was being recorded when it was
sampled, and emits it.  A sample waits only until the encoder polls bracket it (tens of ms);
one they never bracket (the table link gone) goes on without angles after ``MAX_WAIT_S``.

Waking on the clock rather than on each arrival is what makes a lock-step simulation
repeatable: at a tick every frame due so far has arrived and every poll due has been made,
so the batches, and with them the clock fits, are the same whatever the machine's load.

At each tick the acquisition also takes the sensor link's events (a device reset, a stream
jump: ``SensorStream.take_link_events``) and hands them to ``on_event`` while the run goes
on.  A sub whose clock went back (it reset) starts a new clock epoch: the sub-clock fit
starts afresh from the new samples, and samples of the old epoch still waiting are paired
with the old epoch's fit, so one fit never mixes two clocks.
"""

from __future__ import annotations

import bisect
import contextlib
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from bench.acquisition.clock_map import ClockFit
from bench.acquisition.pairing import AngleRecorder, pair, sub_clock_fit
from bench.clock import CONSUMER, Clock, ClockThread
from bench.ports import DeviceError, Sample, SensorStream, StreamTimeout

CLOCK_HISTORY = 2000  # samples kept for the sub's clock fit
MAX_WAIT_S = 1.0  # seconds a sample may wait for its angles
TICK_S = 0.05  # how often the acquisition takes the sensor's samples
FLUSH_TIMEOUT_S = 10.0  # a flush that takes longer means the acquisition is stuck

Emit = Callable[[Sequence[Sample]], None]
EventSink = Callable[..., None]  # (device, message, **data): RunContext.device_event


class Acquisition:
    def __init__(self, sensor: SensorStream, recorder: AngleRecorder, rate_hz: int,
                 clock: Clock) -> None:
        self.sensor, self.recorder, self.rate_hz, self.clock = sensor, recorder, rate_hz, clock
        self._emit: Emit = lambda samples: None
        self._on_event: EventSink | None = None
        self.link_events: list[Mapping[str, Any]] = []  # every link event of the run
        self._switches: list[tuple[float, str | None]] = [(-np.inf, None)]  # (time, label)
        self._counts: Counter[str | None] = Counter()
        self._cond = clock.condition()
        self._pending: list[Sample] = []
        self._epochs: list[int] = []  # the clock epoch of each pending sample
        self._epoch = 0  # the sub's clock epoch: a reset (its time went back) starts one
        self._epoch_fits: dict[int, ClockFit | None] = {}  # the fits of earlier epochs
        self._drained_at = -np.inf  # clock time of the last drain
        self._history: deque[Sample] = deque(maxlen=CLOCK_HISTORY)
        self._stop = clock.event()
        self._thread: ClockThread | None = None
        self.error: BaseException | None = None
        self._paused = False

    # --- lifecycle ---------------------------------------------------------------------
    def start(self, emit: Emit, on_event: EventSink | None = None) -> None:
        """Start streaming; every paired sample is handed to ``emit`` (in order), every link
        event to ``on_event("sensor", message, **data)`` (without one they are only kept in
        ``link_events``)."""
        self._emit = emit
        self._on_event = on_event
        self.recorder.start()
        self.sensor.start_streaming()
        self._thread = self.clock.thread(self._loop, "acquisition", phase=CONSUMER)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming, hand on what is left (angles where the recording has them)."""
        try:
            if not self._paused:
                self.sensor.stop_streaming()
        finally:
            self._stop.set()
            try:
                if self._thread is not None:
                    self._thread.join(timeout=10)
                with contextlib.suppress(DeviceError):  # a dead link: keep what came
                    self._take()
                self._drain(final=True)
            finally:
                self.recorder.stop()

    # --- what procedures use -----------------------------------------------------------
    def set_segment(self, label: str | None) -> None:
        """Samples sampled from now on belong to ``label`` (None: between segments);
        a paused stream starts again for a segment."""
        if label is not None and self._paused:
            self.sensor.start_streaming()
            self._paused = False
        with self._cond:
            self._switches.append((self.clock.now(), label))

    def pause(self) -> None:
        """Stop the stream while nothing is measured (e.g. while solving); the next
        ``set_segment`` starts it again."""
        if not self._paused:
            self.sensor.stop_streaming()
            self._paused = True

    def wait_samples(self, segment: str, n: int, timeout_s: float) -> None:
        """Block until ``n`` samples of ``segment`` are handed on (or the link fails)."""
        deadline = self.clock.now() + timeout_s
        with self._cond:
            while self._counts[segment] < n:
                self._raise_if_failed()
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    raise StreamTimeout(f"{self._counts[segment]} of {n} samples of "
                                        f"{segment!r} within {timeout_s:.1f} s")
                self._cond.wait(remaining)

    def flush(self) -> None:
        """Wait until every sample that arrived before this call has been handed on."""
        self._raise_if_failed()
        now = self.clock.now()
        deadline = now + FLUSH_TIMEOUT_S
        with self._cond:
            while self._drained_at < now or any(s.host_time_s <= now for s in self._pending):
                self._raise_if_failed()
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    raise StreamTimeout(f"the acquisition did not hand on the samples within "
                                        f"{FLUSH_TIMEOUT_S:g} s ({len(self._pending)} waiting)")
                self._cond.wait(remaining)

    # --- the thread --------------------------------------------------------------------
    def _loop(self) -> None:
        """Take and hand on at every tick.  An error reaches the engine at its next call;
        a recoverable one (a timeout) does not end the thread, so a retried step goes on."""
        try:
            while not self._stop.wait(TICK_S):
                try:
                    self._take()
                except DeviceError as exc:
                    if not exc.recoverable:
                        raise
                    self._fail(exc)
                self._drain(final=False)
        except BaseException as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        with self._cond:
            self.error = exc
            self._cond.notify_all()

    def _take(self) -> None:
        new = self.sensor.get_samples(timeout_s=0.0)
        events = self.sensor.take_link_events()
        with self._cond:
            history = self._history
            for s in new:
                if history and s.device_time_s < history[-1].device_time_s:
                    self._new_epoch()  # the sub's clock went back: it reset
                history.append(s)
            self._pending.extend(new)
            self._epochs.extend([self._epoch] * len(new))
        for event in events:
            self.link_events.append(event)
            if self._on_event is not None:
                data = {k: v for k, v in event.items() if k != "message"}
                self._on_event("sensor", str(event.get("message", "sensor link event")),
                               **data)

    def _new_epoch(self) -> None:
        """Keep the ending epoch's clock fit for its samples still waiting (lock held)."""
        fit = None
        with contextlib.suppress(ValueError):  # too few samples to fit
            fit = sub_clock_fit(list(self._history))
        self._epoch_fits = {e: f for e, f in self._epoch_fits.items() if e in self._epochs}
        self._epoch_fits[self._epoch] = fit
        self._epoch += 1
        self._history.clear()

    def _drain(self, final: bool) -> None:
        now = self.clock.now()
        with self._cond:
            pending, epochs = list(self._pending), list(self._epochs)
            history, fits, current = list(self._history), dict(self._epoch_fits), self._epoch
        ready = np.array([final or now - s.host_time_s > MAX_WAIT_S for s in pending], bool)
        paired: list[tuple[Any, int]] = [(None, 0)] * len(pending)  # (pairing, index in it)
        # when each was sampled, in host time: its arrival until the sub's clock fit says
        # (a sample that waited in a buffer belongs to the segment of its sampling, not of
        # its arrival: after a move, the frames sampled while the table still moved)
        sampled = [s.host_time_s for s in pending]
        for epoch in sorted(set(epochs)):
            idx = [k for k, e in enumerate(epochs) if e == epoch]
            # ValueError: too few encoder polls or samples yet to pair with
            with contextlib.suppress(ValueError):
                fit = sub_clock_fit(history) if epoch == current else fits.get(epoch)
                if fit is None:
                    continue
                for k in idx:
                    sampled[k] = min(sampled[k], float(fit.to_host(pending[k].device_time_s)))
                p = pair([pending[k] for k in idx], self.recorder, sub_clock=fit)
                for j, k in enumerate(idx):
                    paired[k] = (p, j)
                    ready[k] |= bool(p.valid[j])
        out = [self._finish(s, *paired[k], sampled[k]) for k, s in enumerate(pending)
               if ready[k]]
        if out:
            self._emit(out)
        with self._cond:
            keep = [not r for r in ready]
            self._pending = [s for s, k in zip(pending, keep, strict=True) if k] + \
                self._pending[len(pending):]
            self._epochs = [e for e, k in zip(epochs, keep, strict=True) if k] + \
                self._epochs[len(epochs):]
            for s in out:
                self._counts[s.segment] += 1
            self._drained_at = now
            self._cond.notify_all()

    def _finish(self, s: Sample, paired: Any, k: int, sampled_at: float) -> Sample:
        label = self._label(sampled_at)
        if paired is None or not paired.valid[k]:
            return s._replace(segment=label)
        return s._replace(outer_deg=float(paired.outer_deg[k]),
                          inner_deg=float(paired.inner_deg[k]),
                          pair_bound_s=float(paired.time_uncertainty_s[k]), segment=label)

    def _label(self, sampled_at: float) -> str | None:
        times = [t for t, _ in self._switches]
        return self._switches[bisect.bisect_right(times, sampled_at) - 1][1]

    def _raise_if_failed(self) -> None:
        """Raise the acquisition's error; a recoverable one is raised once (the step that
        sees it may be retried), any other every time."""
        error = self.error
        if error is None:
            return
        if isinstance(error, DeviceError) and error.recoverable and \
                self._thread is not None and self._thread.is_alive():
            self.error = None
        raise error
