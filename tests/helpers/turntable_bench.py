"""Harness for the turntable tests (no tests here): the simulator in its own thread.

The simulator serves real sockets and a real pty from a background asyncio loop, as a
device would, and the client under test (the driver, or a plain pymodbus client) talks to
it from the test's thread.  By default host and simulator share one ``LockstepClock`` and
the test's thread is one of its actors (``with SimBench() as bench``): simulated time moves
only while the test waits on the clock, so a test sees the same instants however loaded
the machine is, and a minute of table motion costs what its polls cost.  Outcomes are read
from the simulator's motion model (the truth, independent of the driver) or through the
client, polling on the clock until a deadline in simulated time.

``SimBench(speed=40)`` runs the simulator 40× faster than the wall clock instead (a
``SimClock``; the driver keeps the host's own time), for the few tests whose point is wall
time (Ctrl-C, socket timeouts): those are marked ``realtime``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from bench.clock import DEVICE, WALL_CLOCK, Clock, LockstepClock, next_multiple, sleep_until
from bench.ports import Axis
from drivers.modbus_link import DEFAULT_TIMING, Endpoint, LinkTiming
from drivers.modbus_turntable import ModbusTurntable
from sim_drivers.clock import SimClock
from sim_drivers.loop_thread import LoopThread
from sim_drivers.motion import AxisId, MotionModel, TableState
from sim_drivers.turntable_server import TurntableSimulator

T = TypeVar("T")
START_DEG = (350.0, 3.0)  # true power-up angles: homing has somewhere (not far) to go
SIM_AXIS = {Axis.OUTER: AxisId.OUTER, Axis.INNER: AxisId.INNER}
POLL_S = 0.02  # the harness polls on the driver's grid, so its polls add no instants


class DeviceClock:
    """The simulator's view of the bench clock, which a test can stop (a frozen device:
    it answers, its clock stands) while the host's clock goes on."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._frozen_at: float | None = None

    def now(self) -> float:
        return self._clock.now() if self._frozen_at is None else self._frozen_at

    def freeze(self) -> None:
        self._frozen_at = self._clock.now()

    def thaw(self) -> None:
        self._frozen_at = None


class SimBench:
    """A TurntableSimulator served from a background event loop, on the lock-step clock
    unless ``speed`` is given (then a ``SimClock`` at that speed, the host on the wall)."""

    def __init__(self, speed: float | None = None,
                 start_deg: tuple[float, float] = START_DEG) -> None:
        self.speed = speed
        self.clock: Clock = LockstepClock() if speed is None else SimClock(speed)
        self.host_clock: Clock = self.clock if speed is None else WALL_CLOCK
        self.device_clock = DeviceClock(self.clock)
        # WATCHDOG_MS counts host milliseconds whatever the speed
        self.motion = MotionModel(self.device_clock, start_deg=start_deg,  # type: ignore[arg-type]
                                  liveness_scale=speed or 1.0)
        self.loop = LoopThread()
        self.sim = TurntableSimulator(self.device_clock, self.motion)  # type: ignore[arg-type]
        self._drivers: list[ModbusTurntable] = []
        self._port: int | None = None
        self._actor = contextlib.ExitStack()

    def __enter__(self) -> SimBench:
        self._actor.enter_context(self.host_clock.actor())  # the test's thread waits on it
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.close()
        finally:
            self._actor.close()

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        return self.loop.run(coro)

    def call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` in the simulator's loop thread (fault injection must)."""
        return self.loop.call(fn, *args, **kwargs)

    def inject(self, fault: str, axis: str | None = None, duration_s: float | None = None
               ) -> None:
        self.call(self.sim.inject, fault, axis, duration_s)

    def clear(self, fault: str, axis: str | None = None) -> None:
        self.call(self.sim.clear, fault, axis)

    @property
    def port(self) -> int:
        """The simulator's Modbus TCP port (served from the first use on)."""
        if self._port is None:
            self._port = self.run(self.sim.start_tcp())
        return self._port

    def endpoint(self, transport: str) -> Endpoint:
        if transport == "tcp":
            return Endpoint.tcp("127.0.0.1", self.port)
        if transport == "rtu-tcp":
            return Endpoint.rtu_over_tcp("127.0.0.1", self.run(self.sim.start_rtu_tcp()))
        return Endpoint.serial(self.run(self.sim.start_rtu_pty()))

    def turntable(self, endpoint: Endpoint, **kw: Any) -> ModbusTurntable:
        """A driver on the host's clock (not connected; closed with the bench)."""
        tt = ModbusTurntable(endpoint, clock=self.host_clock, **kw)
        self._drivers.append(tt)
        return tt

    def driver(self, transport: str = "tcp", *, watchdog_s: float = 1.0,
               keepalive_s: float = 0.2, timing: LinkTiming = DEFAULT_TIMING,
               **kw: Any) -> ModbusTurntable:
        """A connected driver; the watchdog is ``watchdog_s`` of host time (0: off)."""
        tt = self.turntable(self.endpoint(transport), watchdog_ms=round(watchdog_s * 1000),
                            keepalive_s=keepalive_s, timing=timing, **kw)
        tt.connect()
        return tt

    def state(self) -> TableState:
        """The motion model's present state: the truth, not what the driver reports."""
        return self.motion.snapshot()

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` of the host's time pass."""
        self.host_clock.sleep(seconds)

    def wait_until(self, pred: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
        """Poll ``pred`` on the host's clock (on the grid of ``POLL_S``) until it holds."""
        clock = self.host_clock
        deadline = clock.now() + timeout_s
        while not pred():
            if clock.now() > deadline:
                raise AssertionError(f"timed out waiting for {what} (t={clock.now():.3f} s)")
            sleep_until(clock, next_multiple(clock, POLL_S))

    def wait_state(self, pred: Callable[[TableState], bool], what: str,
                   timeout_s: float = 10.0) -> TableState:
        found: list[TableState] = []

        def holds() -> bool:
            found[:] = [self.state()]
            return pred(found[0])
        try:
            self.wait_until(holds, what, timeout_s)
        except AssertionError as exc:
            raise AssertionError(f"{exc}: {found[0]}") from None
        return found[0]

    @staticmethod
    def at_rest(s: TableState) -> bool:
        return not s.outer.moving and not s.inner.moving

    def close(self) -> None:
        for tt in self._drivers:
            tt.close()
        if self.loop.running:
            self.run(self.sim.stop())
        self.loop.close()


class Later:
    """Runs ``fn`` once, ``delay_s`` of the bench's clock from now, in a thread of that clock
    (in the device phase: at its instant it lands before the host's polls), and records when
    (``at`` on that clock, ``wall_at`` on the wall)."""

    def __init__(self, bench: SimBench, delay_s: float, fn: Callable[[], object]) -> None:
        self.at: float | None = None
        self.wall_at: float | None = None
        clock = bench.clock

        def fire() -> None:
            clock.sleep(delay_s)
            fn()
            self.at, self.wall_at = clock.now(), time.monotonic()
        self._thread = clock.thread(fire, "later", phase=DEVICE)
        self._thread.start()

    def join(self) -> float:
        self._thread.join(10.0)
        assert self.at is not None, "the timed action did not run"
        return self.at


def ready_driver(bench: SimBench, transport: str = "tcp", **kw: Any) -> ModbusTurntable:
    """Connected, both axes enabled and homed."""
    tt = bench.driver(transport, **kw)
    tt.enable()
    tt.home(timeout_s=30.0)
    return tt
