"""The ``Clock`` port: every timer of the bench reads and waits through one of these.

Two kinds of clock implement it:

- ``RealTimeClock``: the wall clock (``time.monotonic``), optionally running ``speed`` times
  faster for a simulated device (the simulator's own time).  Waits are ordinary
  ``threading`` waits, scaled.
- ``LockstepClock``: simulated time shared by the simulator and the host, which moves only
  when nothing is left to do at the present instant.  Every thread that waits on it is an
  *actor*; time advances when every actor is waiting on the clock (none is running) and
  every byte written into a channel (a pty line) has been read by its consumer.  It then
  jumps to the earliest deadline, on a grid of ``quantum_s``, and wakes the waiters due
  there, one *phase* at a time: the devices first (they emit the frames due), then the
  host's I/O (polls, keep-alives, the procedure), then the host's consumers (acquisition).
  So each actor sees everything due so far, whatever the machine's load: the same seed
  gives the same samples, bit for bit.  Modbus needs no channel: the requesting thread is
  running while it waits for the reply, so time cannot move under a request.
  Time jumps ahead only for someone who waits for it: a foreground actor waiting with a
  deadline (a run's thread, a test, a worker).  Background threads (devices, keep-alives,
  a console's telemetry) run whether anyone waits or not; while they alone have deadlines
  (a console waiting for its operator), the clock keeps pace with the wall clock instead
  of racing through simulated time on a whole core.  Pacing only delays the moves, it
  never changes which one comes next, so a run stays the same.

Code written against the port runs unchanged on both: use ``clock.now()``, ``clock.sleep``,
``clock.event()``, ``clock.condition()``, ``clock.thread()`` and, for a byte stream between
two threads, ``clock.channel(name)`` (``sent`` before writing, ``received`` after handling).
A periodic poll waits until ``next_multiple(clock, period)``: polls of one period then
share their instants whenever each started, and every lock-step instant costs a round of
thread hand-offs.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol, runtime_checkable

DEVICE, HOST, CONSUMER = 0, 1, 2  # wake-up phases within one instant (see the module doc)


class Channel(Protocol):
    """Bytes in flight from one thread to another (a pty line).  The lock-step clock does not
    advance while any are unread; the real-time clock ignores it."""

    def sent(self, n: int) -> None: ...

    def received(self, n: int) -> None: ...

    def reset(self) -> None:
        """Forget what is in flight (the line was closed; its bytes are gone)."""
        ...


class ClockEvent(Protocol):
    def set(self) -> None: ...

    def clear(self) -> None: ...

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool:
        """True once set; False after ``timeout`` clock seconds."""
        ...


class ClockCondition(Protocol):
    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: object) -> None: ...

    def wait(self, timeout: float | None = None) -> bool: ...

    def notify(self, n: int = 1) -> None: ...

    def notify_all(self) -> None: ...


class ClockThread(Protocol):
    name: str

    def start(self) -> None: ...

    def join(self, timeout: float | None = None) -> None: ...

    def is_alive(self) -> bool: ...


@runtime_checkable
class Clock(Protocol):
    """Time for every host-side and simulated timer (seconds)."""

    @property
    def lockstep(self) -> bool: ...

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    def event(self) -> ClockEvent: ...

    def condition(self, lock: Any = None) -> ClockCondition: ...

    def thread(self, target: Callable[..., object], name: str, args: tuple[Any, ...] = (),
               phase: int = HOST, background: bool | None = None) -> ClockThread:
        """A daemon thread that may wait on this clock (not started).  ``background``
        (default: the device phase) marks one that runs whether or not anyone waits for
        it: its deadlines alone do not make a lock-step clock race ahead."""
        ...

    def actor(self, phase: int = HOST) -> contextlib.AbstractContextManager[None]:
        """Make the calling thread an actor for the block (the main thread of a run)."""
        ...

    def channel(self, name: str) -> Channel: ...


def next_multiple(clock: Clock, period_s: float) -> float:
    """The first whole multiple of ``period_s`` after the clock's present (on a lock-step
    clock: of the grid step nearest ``period_s``, computed in steps, so that a multiple
    never lands a hair beside its instant).  Periodic polls that wait for it share their
    instants whatever moment each of them started at."""
    if isinstance(clock, LockstepClock):
        return clock._next_multiple(period_s)
    return (math.floor(clock.now() / period_s) + 1) * period_s


def sleep_until(clock: Clock, t: float, stop: ClockEvent | None = None) -> bool:
    """Wait until clock time ``t``; False if ``stop`` was set first."""
    while (remaining := t - clock.now()) > 0:
        if stop is None:
            clock.sleep(remaining)
        elif stop.wait(remaining):
            return False
    return stop is None or not stop.is_set()


# --- real time ---------------------------------------------------------------------------

class _NullChannel:
    def sent(self, n: int) -> None:
        pass

    def received(self, n: int) -> None:
        pass

    def reset(self) -> None:
        pass


_POLL_WHEN_PAUSED_S = 0.01  # wall seconds between looks at a paused (speed 0) clock


class _ScaledEvent:
    """A ``threading.Event`` whose timeouts are clock seconds."""

    def __init__(self, clock: RealTimeClock) -> None:
        self._clock, self._event = clock, threading.Event()

    def set(self) -> None:
        self._event.set()

    def clear(self) -> None:
        self._event.clear()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is None:
            return self._event.wait()
        deadline = self._clock.now() + timeout
        while not self._event.is_set():
            remaining = deadline - self._clock.now()
            if remaining <= 0:
                return False
            self._event.wait(self._clock.wall_delay(remaining))
        return True


class _ScaledCondition:
    def __init__(self, clock: RealTimeClock, lock: Any = None) -> None:
        self._clock, self._cond = clock, threading.Condition(lock)

    def __enter__(self) -> Any:
        return self._cond.__enter__()

    def __exit__(self, *exc: object) -> None:
        self._cond.__exit__(*exc)

    def wait(self, timeout: float | None = None) -> bool:
        return self._cond.wait(None if timeout is None else self._clock.wall_delay(timeout))

    def notify(self, n: int = 1) -> None:
        self._cond.notify(n)

    def notify_all(self) -> None:
        self._cond.notify_all()


class _RealThread(threading.Thread):
    def join(self, timeout: float | None = None) -> None:
        super().join(timeout)


class RealTimeClock:
    """The wall clock, running ``speed`` times faster (1: the host's own time).

    ``speed`` 0 pauses it: time then moves only by ``advance`` (tests stepping by hand).
    """

    lockstep = False

    def __init__(self, speed: float = 1.0) -> None:
        if speed < 0:
            raise ValueError("speed must be ≥ 0")
        self._lock = threading.Lock()
        self._speed = float(speed)
        self._wall0 = time.monotonic()
        self._t0 = 0.0

    @property
    def speed(self) -> float:
        return self._speed

    def set_speed(self, speed: float) -> None:
        """Change the speed without a jump in time."""
        with self._lock:
            self._t0 = self._now_locked()
            self._wall0 = time.monotonic()
            self._speed = float(speed)

    def advance(self, seconds: float) -> None:
        """Step time by hand (tests with speed 0)."""
        with self._lock:
            self._t0 += seconds

    def now(self) -> float:
        with self._lock:
            return self._now_locked()

    def _now_locked(self) -> float:
        return self._t0 + (time.monotonic() - self._wall0) * self._speed

    def wall_delay(self, seconds: float) -> float:
        """Wall seconds for ``seconds`` of this clock (a short poll while paused)."""
        if self._speed == 0:
            return _POLL_WHEN_PAUSED_S
        return max(seconds, 0.0) / self._speed

    def sleep(self, seconds: float) -> None:
        if self._speed == 0:  # paused: only ``advance`` moves it
            deadline = self.now() + seconds
            while self.now() < deadline:
                time.sleep(_POLL_WHEN_PAUSED_S)
        else:
            time.sleep(self.wall_delay(seconds))

    def event(self) -> ClockEvent:
        return _ScaledEvent(self)

    def condition(self, lock: Any = None) -> ClockCondition:
        return _ScaledCondition(self, lock)

    def thread(self, target: Callable[..., object], name: str, args: tuple[Any, ...] = (),
               phase: int = HOST, background: bool | None = None) -> ClockThread:
        return _RealThread(target=target, name=name, args=args, daemon=True)

    @contextlib.contextmanager
    def actor(self, phase: int = HOST) -> Iterator[None]:
        yield

    def channel(self, name: str) -> Channel:
        return _NullChannel()


class WallClock(RealTimeClock):
    """The host's own time: ``time.monotonic()`` itself."""

    def __init__(self) -> None:
        super().__init__(1.0)

    def now(self) -> float:
        return time.monotonic()

    def set_speed(self, speed: float) -> None:
        raise TypeError("the wall clock runs at its own speed")

    def advance(self, seconds: float) -> None:
        raise TypeError("the wall clock cannot be stepped")


WALL_CLOCK = WallClock()  # the default of every driver and host-side timer


# --- lock-step ---------------------------------------------------------------------------

class LockstepError(RuntimeError):
    """The lock-step clock was used in a way that would make time stall or race."""


class _Actor:
    __slots__ = ("phase", "busy", "name", "background")

    def __init__(self, phase: int, name: str, background: bool = False) -> None:
        self.phase, self.busy, self.name, self.background = phase, True, name, background


class _Waiter:
    __slots__ = ("actor", "tick", "flag", "woken", "notified")

    def __init__(self, actor: _Actor, tick: int | None) -> None:
        self.actor, self.tick = actor, tick
        self.flag = threading.Event()
        self.woken = self.notified = False


_PACER_LINGER_S = 1.0  # wall seconds the pacing thread waits for more work before it ends


class LockstepClock:
    """Simulated time that advances only when every actor waits and every channel is read.

    ``quantum_s`` is the grid time moves on (1 ms: finer than any device period here).  A
    thread that waits on this clock must be an actor: started by ``thread()``, or inside
    ``with clock.actor():``; waiting from any other thread raises ``LockstepError``, because
    time could otherwise move while that thread runs.  Time jumps to the next deadline at
    once while a foreground actor waits for one; with only background deadlines ahead it
    moves at the wall clock's pace (``paced`` counts those moves, ``instants`` all of them:
    the cost figure of a lock-step run).
    """

    lockstep = True

    def __init__(self, quantum_s: float = 0.001, start_s: float = 0.0) -> None:
        if quantum_s <= 0:
            raise ValueError("quantum_s must be > 0")
        self.quantum_s = quantum_s
        self._lock = threading.Lock()
        self._tick = round(start_s / quantum_s)
        self._actors: dict[threading.Thread, _Actor] = {}
        self._busy = 0
        self._timed: list[_Waiter] = []  # parked with a deadline (a handful: one per actor)
        self._in_flight = 0  # bytes sent into channels and not yet received
        self._channels: dict[str, _LockstepChannel] = {}
        self.instants = 0  # how often time moved
        self.paced = 0  # of which at the wall clock's pace (nobody waited for them)
        self._pace_anchor: tuple[float, int] | None = None  # (wall, tick) pacing began at
        self._pace_due: float | None = None  # wall time of the next paced move
        self._pace_cond = threading.Condition(self._lock)
        self._pacer: threading.Thread | None = None

    @property
    def speed(self) -> float:
        """Not a rate: lock-step time is the host's time (host and devices share it)."""
        return 1.0

    # --- reading -----------------------------------------------------------------------
    def now(self) -> float:
        return self._tick * self.quantum_s

    def _next_multiple(self, period_s: float) -> float:
        step = max(1, round(period_s / self.quantum_s))
        return (self._tick // step + 1) * step * self.quantum_s

    def _ticks(self, seconds: float) -> int:
        """Grid steps for a wait of ``seconds``: any positive wait is at least one step (a
        remainder far below a quantum would otherwise round to none, and a loop waiting
        for a time just ahead, as ``sleep_until`` does, would never see it come)."""
        if seconds <= 0:
            return 0
        return max(1, math.ceil(seconds / self.quantum_s - 1e-9))

    # --- actors ------------------------------------------------------------------------
    def thread(self, target: Callable[..., object], name: str, args: tuple[Any, ...] = (),
               phase: int = HOST, background: bool | None = None) -> ClockThread:
        return _LockstepThread(self, target, name, args, phase,
                               phase == DEVICE if background is None else background)

    @contextlib.contextmanager
    def actor(self, phase: int = HOST) -> Iterator[None]:
        me = threading.current_thread()
        with self._lock:
            if me in self._actors:
                registered = False
            else:
                self._register(me, phase)
                registered = True
        try:
            yield
        finally:
            if registered:
                self._deregister(me)

    def _register(self, thread: threading.Thread, phase: int, background: bool = False
                  ) -> None:
        self._actors[thread] = _Actor(phase, thread.name, background)
        self._busy += 1

    def _deregister(self, thread: threading.Thread) -> None:
        with self._lock:
            actor = self._actors.pop(thread, None)
            if actor is not None and actor.busy:
                self._busy -= 1
            self._advance_if_idle()

    def _me(self) -> _Actor:
        actor = self._actors.get(threading.current_thread())
        if actor is None:
            raise LockstepError(f"thread {threading.current_thread().name!r} waits on the "
                                "lock-step clock but is not one of its actors: start it with "
                                "clock.thread() or wrap it in clock.actor()")
        return actor

    # --- waiting -----------------------------------------------------------------------
    def _wait(self, waiter: _Waiter) -> None:
        """Park the calling actor (clock lock held); returns, lock held, once woken."""
        waiter.actor.busy = False
        self._busy -= 1
        if waiter.tick is not None:
            self._timed.append(waiter)
        self._advance_if_idle()
        self._lock.release()
        try:
            waiter.flag.wait()
        finally:
            self._lock.acquire()
            self._wake(waiter)  # interrupted (Ctrl-C): it runs again, so it counts as busy

    def _wake(self, waiter: _Waiter) -> None:
        """Make a parked actor runnable at once (lock held): it counts as busy from now."""
        if waiter.woken:
            return
        waiter.woken = True
        waiter.actor.busy = True
        self._busy += 1
        waiter.flag.set()

    def _advance_if_idle(self) -> None:
        """Nobody runs and nothing is in flight: wake the next phase due now, or move time
        to the earliest deadline and wake its first phase (lock held)."""
        if self._busy or self._in_flight:
            return
        waiting = [w for w in self._timed if not w.woken]
        if not waiting:
            self._timed = waiting
            return
        first: int = min(w.tick for w in waiting)  # type: ignore[type-var, assignment]
        if first > self._tick:
            if not self._may_move_to(first, waiting):
                return
            self._tick = first
            self.instants += 1
        due = [w for w in waiting if w.tick <= self._tick]  # type: ignore[operator]
        phase = min(w.actor.phase for w in due)
        for w in due:
            if w.actor.phase == phase:
                self._wake(w)
        self._timed = [w for w in waiting if not w.woken]

    # --- pacing ----------------------------------------------------------------------
    def _may_move_to(self, tick: int, waiting: list[_Waiter]) -> bool:
        """Time may jump to ``tick`` now if a foreground actor waits for a deadline;
        otherwise only once the wall clock has caught up with it (lock held)."""
        if any(not w.actor.background for w in waiting):
            self._pace_anchor = None
            return True
        wall = time.monotonic()
        if self._pace_anchor is None:
            self._pace_anchor = (wall, self._tick)
        wall0, tick0 = self._pace_anchor
        due = wall0 + (tick - tick0) * self.quantum_s
        if wall >= due:
            self.paced += 1
            return True
        self._pace_due = due
        if self._pacer is None:
            self._pacer = threading.Thread(target=self._pace_loop, name="lockstep pacer",
                                           daemon=True)
            self._pacer.start()
        else:
            self._pace_cond.notify()
        return False

    def _pace_loop(self) -> None:
        """Make the paced moves when they fall due; end after a while with none to make."""
        with self._lock:
            while True:
                due = self._pace_due
                if due is None:
                    if not self._pace_cond.wait(_PACER_LINGER_S) and self._pace_due is None:
                        self._pacer = None
                        return
                    continue
                remaining = due - time.monotonic()
                if remaining > 0:
                    self._pace_cond.wait(remaining)
                    continue
                self._pace_due = None
                self._advance_if_idle()

    def sleep(self, seconds: float) -> None:
        with self._lock:
            waiter = _Waiter(self._me(), self._tick + self._ticks(seconds))
            if seconds <= 0:
                return
            self._wait(waiter)

    def event(self) -> ClockEvent:
        return _LockstepEvent(self)

    def condition(self, lock: Any = None) -> ClockCondition:
        return _LockstepCondition(self, lock)

    # --- channels ----------------------------------------------------------------------
    def channel(self, name: str) -> Channel:
        """The channel called ``name``: both ends ask for it by the same name."""
        with self._lock:
            found = self._channels.get(name)
            if found is None:
                found = self._channels[name] = _LockstepChannel(self, name)
            return found

    def _flight(self, delta: int) -> None:
        with self._lock:
            self._in_flight += delta
            if self._in_flight == 0:
                self._advance_if_idle()

    def describe(self) -> str:
        """Who is running and what is in flight (for a stall's diagnosis)."""
        with self._lock:
            busy = [a.name for a in self._actors.values() if a.busy]
            paced = ", keeping pace with the wall clock" if self._pace_due is not None else ""
            return (f"t={self.now():.3f} s, running: {busy or 'none'}, waiting: "
                    f"{len(self._timed)} with a deadline, bytes in flight: {self._in_flight}"
                    f"{paced}")


class _LockstepChannel:
    def __init__(self, clock: LockstepClock, name: str) -> None:
        self._clock, self.name = clock, name
        self._lock = threading.Lock()
        self._pending = 0

    def sent(self, n: int) -> None:
        if n > 0:
            with self._lock:
                self._pending += n
            self._clock._flight(n)

    def received(self, n: int) -> None:
        with self._lock:
            n = min(n, self._pending)  # bytes from before the count began are not owed
            self._pending -= n
        if n > 0:
            self._clock._flight(-n)

    def reset(self) -> None:
        with self._lock:
            n, self._pending = self._pending, 0
        if n:
            self._clock._flight(-n)


class _LockstepCondition:
    """``threading.Condition`` whose waits park the actor on the lock-step clock; a notify
    makes the waiter runnable at once, so time cannot move between notify and wake-up."""

    def __init__(self, clock: LockstepClock, lock: Any = None) -> None:
        self._clock = clock
        self._cond_lock = lock if lock is not None else threading.RLock()
        self._waiters: list[_Waiter] = []

    def __enter__(self) -> Any:
        return self._cond_lock.__enter__()

    def __exit__(self, *exc: object) -> None:
        self._cond_lock.__exit__(*exc)

    def wait(self, timeout: float | None = None) -> bool:
        clock = self._clock
        with clock._lock:
            actor = clock._me()
            tick = None if timeout is None else clock._tick + clock._ticks(timeout)
            waiter = _Waiter(actor, tick)
            if timeout is not None and timeout <= 0:
                return False
            self._waiters.append(waiter)
            saved = _release_all(self._cond_lock)
            clock._wait(waiter)
        _acquire_all(self._cond_lock, saved)
        if not waiter.notified:
            with contextlib.suppress(ValueError):
                self._waiters.remove(waiter)
        return waiter.notified

    def notify(self, n: int = 1) -> None:
        clock = self._clock
        with clock._lock:
            while n > 0 and self._waiters:
                waiter = self._waiters.pop(0)
                if waiter.woken:  # timed out meanwhile: not this one
                    continue
                waiter.notified = True
                clock._wake(waiter)
                n -= 1

    def notify_all(self) -> None:
        self.notify(len(self._waiters))


def _release_all(lock: Any) -> Any:
    """Release a (re-entrant) lock completely; returns what ``_acquire_all`` restores."""
    if hasattr(lock, "_release_save"):
        return lock._release_save()
    lock.release()
    return None


def _acquire_all(lock: Any, saved: Any) -> None:
    if hasattr(lock, "_acquire_restore"):
        lock._acquire_restore(saved)
    else:
        lock.acquire()


class _LockstepEvent:
    def __init__(self, clock: LockstepClock) -> None:
        self._cond = _LockstepCondition(clock, threading.Lock())
        self._flag = False

    def set(self) -> None:
        with self._cond:
            self._flag = True
            self._cond.notify_all()

    def clear(self) -> None:
        with self._cond:
            self._flag = False

    def is_set(self) -> bool:
        return self._flag

    def wait(self, timeout: float | None = None) -> bool:
        with self._cond:
            if not self._flag:
                self._cond.wait(timeout)
            return self._flag


class _LockstepThread(threading.Thread):
    """A daemon thread registered as an actor from ``start()`` (no gap in which time could
    move before it runs) until its target returns; ``join`` parks the joiner."""

    def __init__(self, clock: LockstepClock, target: Callable[..., object], name: str,
                 args: tuple[Any, ...], phase: int, background: bool) -> None:
        super().__init__(name=name, daemon=True)
        self._clock, self._target_fn, self._args, self._phase = clock, target, args, phase
        self._background = background
        self._done = clock.event()

    def start(self) -> None:
        with self._clock._lock:
            self._clock._register(self, self._phase, self._background)
        try:
            super().start()
        except BaseException:
            self._clock._deregister(self)
            raise

    def run(self) -> None:
        try:
            self._target_fn(*self._args)
        finally:
            self._done.set()  # wakes the joiners before this actor leaves
            self._clock._deregister(self)

    def join(self, timeout: float | None = None) -> None:
        if threading.current_thread() in self._clock._actors and self.is_alive():
            self._done.wait(timeout)
        super().join(None if self._done.is_set() else 0.0)
