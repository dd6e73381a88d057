"""The console's bench session: one thread opens the bench, keeps it open and runs the
procedures on it, so the status panel and every run share the same device connections.

The thread is the session's only user of the bench's clock for waiting (in lock-step it is
an actor; it waits on a clock event between runs, so simulated time goes on).  STOP ALL does
not go through it: ``stop_all`` sends the turntable's stop-all from the caller's thread
(the console's own), at once, through the same driver (its link lock serialises it with a
request in flight).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import Any

from bench.app.bench_factory import SIM_SPEED, BenchHandles, open_bench
from bench.app.console.telemetry import Telemetry, TelemetryPoller
from bench.config import BenchConfig
from bench.errors import DeviceUnavailable, UserInputError
from bench.store import Store

Job = Callable[[BenchHandles, Store], None]


class BenchSession:
    """Opens the bench on ``start`` (in its own thread) and runs one job at a time."""

    def __init__(self, config: BenchConfig, sim: bool = True, speed: float = SIM_SPEED,
                 lockstep: bool = False, telemetry: Telemetry | None = None) -> None:
        self.config, self.sim, self.speed, self.lockstep = config, sim, speed, lockstep
        self.telemetry = telemetry or Telemetry()
        self.bench: BenchHandles | None = None
        self.error: str | None = None  # why the bench could not be opened, whole
        self.ready = threading.Event()  # set once opened, or once it failed
        self.closed = threading.Event()
        self.busy = False
        self.notes: list[str] = []  # e.g. runs found interrupted at the start
        self._job: Job | None = None
        self._closing = False
        self._wake: Any = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.ready.clear()
        self.error = None
        self._thread = threading.Thread(target=self._main, name="console session",
                                        daemon=True)
        self._thread.start()

    @property
    def open(self) -> bool:
        return self.bench is not None and not self.closed.is_set()

    def submit(self, job: Job) -> bool:
        """Run ``job`` on the open bench; False if none is open or a job is running."""
        if not self.open or self.busy:
            return False
        self.busy = True
        self._job = job
        self._wake.set()
        return True

    def stop_all(self) -> str | None:
        """The turntable's stop-all, now, from the calling thread; the error text if it
        could not be sent (the device watchdog then stops the table within its timeout)."""
        bench = self.bench
        if bench is None:
            return "no turntable connection"
        try:
            bench.turntable.stop_all()
        except Exception as exc:
            return " ".join(str(exc).split())
        return None

    def now(self) -> float | None:
        bench = self.bench
        return None if bench is None else bench.clock.now()

    def close(self, timeout_s: float = 30.0) -> None:
        """End the session: the running job ends first (its caller aborts it), the bench
        closes (the turntable driver stops all motion as it closes)."""
        self._closing = True
        if self._wake is not None:
            self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    # --- the session thread --------------------------------------------------------------
    def _main(self) -> None:
        try:
            with open_bench(self.config, sim=self.sim, speed=self.speed,
                            lockstep=self.lockstep) as bench:
                self._serve(bench)
        except (UserInputError, DeviceUnavailable) as exc:
            self.error = str(exc)
        except Exception as exc:  # shown whole in the console, never a traceback
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.bench = None
            self.closed.set()
            self.ready.set()

    def _serve(self, bench: BenchHandles) -> None:
        with contextlib.suppress(Exception), Store.open(self.config.store.path) as store:
            self.notes = [f"run {run.uid} was left running by a process that ended; "
                          "marked interrupted" for run in store.mark_interrupted()]
        with contextlib.suppress(Exception):  # a silent sub shows as such on the panel
            self.telemetry.update(sensor_serial=bench.sensor.identify().serial)
        self._wake = bench.clock.event()
        poller = TelemetryPoller(bench.turntable, bench.sensor, bench.clock, self.telemetry)
        poller.start()
        self.bench = bench
        self.ready.set()
        try:
            while not self._closing:
                self._wake.wait()
                self._wake.clear()
                job, self._job = self._job, None
                if job is None or self._closing:
                    continue
                try:
                    with Store.open(self.config.store.path) as store:
                        job(bench, store)
                finally:
                    self.busy = False
        finally:
            self.bench = None
            poller.stop()
