"""The driver's background thread: keep-alives while the table moves, recovery after a loss.

The device's command watchdog stops the table if keep-alives stop arriving, which is what
we want when the host dies or the cable is pulled, and what we must prevent while a
procedure is merely busy.  So a thread, not the caller, sends them, and only while
something moves: an idle table needs none, and a closed driver sends none.  While the
link is lost the same thread probes it; the link itself makes the first request that gets
through an ALL_STOP, so motion is stopped as soon as the link returns even if the caller
is gone.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from bench.clock import HOST, WALL_CLOCK, Clock, ClockThread, next_multiple
from drivers.turntable_errors import LinkLost, TurntableError

log = logging.getLogger(__name__)


class KeepAlive:
    """``tick()`` sends a keep-alive and returns True while anything moves."""

    def __init__(self, tick: Callable[[], bool], probe: Callable[[], None],
                 link_lost: Callable[[], bool], period_s: float, name: str,
                 clock: Clock = WALL_CLOCK) -> None:
        self.clock = clock
        self._tick, self._probe, self._link_lost = tick, probe, link_lost
        self.period_s = period_s
        self._name = name
        self._lock = threading.Lock()
        self._active = False
        self._generation = 0
        self._stop = clock.event()
        self._thread: ClockThread | None = None

    @property
    def active(self) -> bool:
        return self._active

    def start(self) -> None:
        self._stop.clear()
        # background: a bench nobody waits on must not race through its keep-alives
        self._thread = self.clock.thread(self._run, self._name, phase=HOST, background=True)
        self._thread.start()

    def stop(self, timeout_s: float) -> None:
        """Stop the thread; ``timeout_s`` should cover one request's worst case."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None
        self._active = False

    def activate(self) -> None:
        """A motion command was accepted: keep the watchdog fed until the table is at rest."""
        with self._lock:
            self._generation += 1
            self._active = True

    def _wait_a_period(self) -> bool:
        """Until the next multiple of the period (sharing the polls' instants in lock-step);
        True once stopped."""
        return self._stop.wait(next_multiple(self.clock, self.period_s) - self.clock.now())

    def _run(self) -> None:
        while not self._wait_a_period():
            try:
                if self._link_lost():
                    self._probe()
                elif self._active:
                    with self._lock:
                        generation = self._generation
                    moving = self._tick()
                    with self._lock:  # a command accepted meanwhile keeps us active
                        if not moving and generation == self._generation:
                            self._active = False
            except LinkLost:
                continue  # logged by the link; the next round probes it
            except TurntableError as exc:
                log.warning("keep-alive: %s", exc)
            except Exception:  # never let the thread die silently
                log.exception("keep-alive thread error")
