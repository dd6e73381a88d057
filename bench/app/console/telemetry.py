"""Live bench state for the status panel, from the connections the run itself uses.

The console owns the bench session, so there is one turntable driver and one sensor driver.
``TelemetryPoller`` is a thread on the bench's clock that asks that same turntable driver
for its status (the driver's link lock serialises it with the run's own requests) and reads
the sensor driver's local counters; ``SampleTap`` is a run-record subscriber that keeps the
latest sample and the frame rate.  Nothing here opens a second connection.  The panel reads
``Telemetry.snapshot()`` from the UI thread: an immutable value, no locking across threads
beyond the swap.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from bench.clock import HOST, Clock, ClockThread
from bench.ports import Sample, TurntableStatus
from bench.run import records as rec

POLL_S = 0.2  # 5 Hz: the minimum refresh
RATE_WINDOW_S = 2.0  # the frame rate is counted over this much clock time


@dataclass(frozen=True)
class BenchState:
    """What the status panel shows, each part with the clock time it was last updated."""

    now: float = 0.0  # the bench clock when this snapshot was taken
    table: TurntableStatus | None = None
    table_t: float | None = None
    table_error: str | None = None  # the last status request's failure, one line
    table_link_lost: bool = False
    sensor_serial: str | None = None
    sensor_link_lost: bool = False
    sensor_lost_since: float | None = None  # the first poll that found the link lost
    sensor_error: str | None = None
    link: Mapping[str, int] = field(default_factory=dict)  # the driver's counters
    link_t: float | None = None
    sample: Sample | None = None
    sample_t: float | None = None
    frame_rate_hz: float | None = None
    polls: int = 0  # how many status polls so far (the panel's refresh figure)


class Telemetry:
    """The latest ``BenchState``; writers replace it, readers take it whole."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = BenchState()
        self._arrivals: deque[float] = deque()

    def snapshot(self) -> BenchState:
        with self._lock:
            return self._state

    def update(self, **fields: Any) -> None:
        with self._lock:
            self._state = replace(self._state, **fields)

    def on_samples(self, samples: tuple[Sample, ...], t: float) -> None:
        """The latest sample and the frame rate over the last ``RATE_WINDOW_S`` of the
        sub's own clock (its output rate, whatever the simulation's speed)."""
        if not samples:
            return
        with self._lock:
            arrivals = self._arrivals
            if arrivals and samples[0].device_time_s < arrivals[-1]:
                arrivals.clear()  # the sub's clock went back: it reset
            arrivals.extend(s.device_time_s for s in samples)
            while arrivals and arrivals[0] < arrivals[-1] - RATE_WINDOW_S:
                arrivals.popleft()
            span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else 0.0
            rate = (len(arrivals) - 1) / span if span > 0 else None
            self._state = replace(self._state, sample=samples[-1], sample_t=t,
                                  frame_rate_hz=rate)


def sample_tap(telemetry: Telemetry) -> rec.Subscriber:
    """A run-record subscriber feeding the sensor part of the status panel."""
    def on_record(record: rec.Record) -> None:
        if isinstance(record, rec.SampleBatch):
            telemetry.on_samples(record.samples, record.t_s)
        elif isinstance(record, rec.RunStarted):
            telemetry.update(sensor_serial=str(record.sensor.get("serial")))
    return on_record


class TelemetryPoller:
    """Polls the run's own turntable driver and the sensor driver's counters every
    ``POLL_S`` of the bench clock (an actor in lock-step, so it never races the run)."""

    def __init__(self, turntable: Any, sensor: Any, clock: Clock, telemetry: Telemetry,
                 period_s: float = POLL_S) -> None:
        self.turntable, self.sensor, self.clock = turntable, sensor, clock
        self.telemetry, self.period_s = telemetry, period_s
        self._stop = clock.event()
        self._thread: ClockThread | None = None

    def start(self) -> None:
        self._thread = self.clock.thread(self._loop, "console telemetry", phase=HOST,
                                         background=True)  # an idle console must not race
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _loop(self) -> None:
        polls = 0
        while True:
            polls += 1
            self.poll_once(polls)
            if self._stop.wait(self.period_s):
                return

    def poll_once(self, polls: int = 0) -> None:
        fields: dict[str, Any] = {"polls": polls}
        try:
            fields.update(table=self.turntable.status(), table_error=None)
            fields["table_t"] = self.clock.now()
        except Exception as exc:  # a lost link, a timeout: shown, never raised
            fields["table_error"] = " ".join(str(exc).split())
        link = getattr(self.turntable, "link", None)
        fields["table_link_lost"] = bool(getattr(link, "lost", False))
        try:
            fields.update(link=dict(self.sensor.link_stats()), link_t=self.clock.now())
        except Exception as exc:
            fields["sensor_error"] = " ".join(str(exc).split())
        lost = bool(getattr(self.sensor, "link_lost", False))
        fields["sensor_link_lost"] = lost
        fields["now"] = self.clock.now()
        since = self.telemetry.snapshot().sensor_lost_since
        fields["sensor_lost_since"] = (since if since is not None else fields["now"]) \
            if lost else None
        self.telemetry.update(**fields)
