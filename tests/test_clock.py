"""The Clock port: real-time scaling, and the lock-step clock's rules (time moves only when
every actor waits and every channel is read; phases order the wake-ups of one instant)."""

from __future__ import annotations

import threading
import time

import pytest

from bench.clock import (
    CONSUMER,
    DEVICE,
    HOST,
    LockstepClock,
    LockstepError,
    RealTimeClock,
    next_multiple,
    sleep_until,
)


def test_real_time_clock_scales_waits() -> None:
    clock = RealTimeClock(speed=100.0)
    t0, w0 = clock.now(), time.monotonic()
    assert not clock.event().wait(1.0)  # 1 clock second = 10 ms
    assert clock.now() - t0 >= 1.0
    assert time.monotonic() - w0 < 1.0


def test_paused_real_time_clock_moves_by_hand() -> None:
    clock = RealTimeClock(speed=0.0)
    clock.advance(2.5)
    assert clock.now() == pytest.approx(2.5)
    stepper = threading.Timer(0.05, clock.advance, (1.0,))
    stepper.start()
    clock.sleep(0.5)  # returns once someone has stepped the clock past it
    stepper.join()
    assert clock.now() == pytest.approx(3.5)


def test_lockstep_sleepers_wake_in_time_order_on_the_grid() -> None:
    clock = LockstepClock(quantum_s=0.01)
    seen: list[tuple[str, float]] = []

    def sleeper(name: str, period: float, n: int) -> None:
        for _ in range(n):
            clock.sleep(period)
            seen.append((name, round(clock.now(), 6)))

    a = clock.thread(sleeper, "a", ("a", 0.025, 4))
    b = clock.thread(sleeper, "b", ("b", 0.04, 2))
    with clock.actor():
        a.start()
        b.start()
        a.join()
        b.join()
    times = {name: [t for n, t in seen if n == name] for name in "ab"}
    assert times["a"] == [0.03, 0.06, 0.09, 0.12]  # 25 ms rounds up to the 10 ms grid
    assert times["b"] == [0.04, 0.08]


def test_lockstep_time_stands_still_while_an_actor_runs() -> None:
    clock = LockstepClock()
    other = clock.thread(lambda: clock.sleep(1.0), "sleeper")
    with clock.actor():
        other.start()
        t0 = clock.now()
        time.sleep(0.05)  # busy, from the clock's point of view
        assert clock.now() == t0
        other.join()
        assert clock.now() == pytest.approx(1.0)


def test_lockstep_phases_order_one_instant() -> None:
    clock = LockstepClock()
    order: list[str] = []

    def at_one(name: str) -> None:
        clock.sleep(1.0)
        time.sleep(0.01 if name == "device" else 0.0)  # the device is slow: still first
        order.append(name)

    threads = [clock.thread(at_one, name, (name,), phase=phase)
               for name, phase in (("consumer", CONSUMER), ("host", HOST), ("device", DEVICE))]
    with clock.actor():
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert order == ["device", "host", "consumer"]


def test_lockstep_waits_for_bytes_in_flight() -> None:
    clock = LockstepClock()
    line = clock.channel("pty")
    got: list[float] = []
    line.sent(10)

    def reader() -> None:  # not an actor: a thread that blocks on real I/O
        time.sleep(0.05)
        got.append(clock.now())
        line.received(10)

    with clock.actor():
        threading.Thread(target=reader).start()
        clock.sleep(0.5)  # cannot start before the bytes are read
    assert got == [0.0]
    assert clock.now() == pytest.approx(0.5)


def test_lockstep_notify_hands_over_without_a_gap() -> None:
    clock = LockstepClock()
    cond = clock.condition()
    woke_at: list[float] = []
    ready = clock.event()

    def waiter() -> None:
        with cond:
            ready.set()
            cond.wait(10.0)
            woke_at.append(clock.now())

    def notifier() -> None:
        ready.wait()
        clock.sleep(0.2)
        with cond:
            cond.notify()

    threads = [clock.thread(waiter, "waiter"), clock.thread(notifier, "notifier")]
    with clock.actor():
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert woke_at == [pytest.approx(0.2)]


def test_lockstep_event_timeout_and_sleep_until() -> None:
    clock = LockstepClock()
    with clock.actor():
        stop = clock.event()
        assert not stop.wait(0.3)
        assert clock.now() == pytest.approx(0.3)
        assert sleep_until(clock, 1.0, stop)
        assert clock.now() == pytest.approx(1.0)


def test_lockstep_wait_for_a_time_a_hair_ahead_moves_one_step() -> None:
    """A remainder far below a quantum (float arithmetic) still moves time: sleep_until
    ends instead of waiting forever."""
    clock = LockstepClock()
    with clock.actor():
        clock.sleep(0.25)
        target = clock.now() + 1e-13
        assert sleep_until(clock, target)
        assert clock.now() == pytest.approx(0.251)
        stop = clock.event()
        assert sleep_until(clock, clock.now() + 1e-12, stop)
        assert clock.now() == pytest.approx(0.252)


def test_lockstep_refuses_a_wait_from_outside() -> None:
    clock = LockstepClock()
    with pytest.raises(LockstepError, match="not one of its actors"):
        clock.sleep(1.0)


def test_polls_of_one_period_share_their_instants_whenever_they_started() -> None:
    """Two 20 ms polls begun 3 ms and 11 ms in: on the period's grid they wake together,
    so five rounds of both cost five instants, not ten."""
    clock = LockstepClock()
    seen: dict[str, list[float]] = {"a": [], "b": []}

    def poller(name: str, start_s: float) -> None:
        clock.sleep(start_s)
        for _ in range(5):
            assert sleep_until(clock, next_multiple(clock, 0.02))
            seen[name].append(round(clock.now(), 9))

    threads = [clock.thread(poller, n, (n, t)) for n, t in (("a", 0.003), ("b", 0.011))]
    with clock.actor():
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert seen["a"] == seen["b"] == [0.02, 0.04, 0.06, 0.08, 0.1]
    assert clock.instants == 2 + 5


def test_next_multiple_on_a_real_time_clock() -> None:
    clock = RealTimeClock(speed=0.0)
    clock.advance(0.013)
    assert next_multiple(clock, 0.02) == pytest.approx(0.02)
    clock.advance(0.017)
    assert next_multiple(clock, 0.02) == pytest.approx(0.04)


def test_lockstep_keeps_the_wall_clocks_pace_while_only_background_threads_wait() -> None:
    """Nobody waits for the clock (a console waiting for its operator): a background
    ticker's deadlines move time no faster than the wall clock, not flat out."""
    clock = LockstepClock()
    stop = clock.event()
    ticker = clock.thread(_tick_until, "ticker", (stop, 0.01), background=True)
    wall0 = time.monotonic()
    ticker.start()
    _wait_for_instants(clock, 5)  # this thread is no actor: the clock does not wait for it
    simulated, elapsed = clock.now(), time.monotonic() - wall0
    stop.set()
    assert simulated <= elapsed + 1e-9  # never ahead of the wall, at any load
    assert clock.instants == clock.paced


def test_lockstep_a_foreground_wait_moves_time_at_once_past_background_deadlines() -> None:
    clock = LockstepClock()
    stop = clock.event()
    ticker = clock.thread(_tick_until, "ticker", (stop, 0.5), background=True)
    with clock.actor():
        ticker.start()
        clock.sleep(10.0)  # a foreground deadline: nothing is paced
        stop.set()
        ticker.join()
    assert clock.now() == pytest.approx(10.0)
    assert clock.instants == 20 and clock.paced == 0


def test_device_threads_are_background_unless_said() -> None:
    clock = LockstepClock()
    stop = clock.event()
    device = clock.thread(_tick_until, "device", (stop, 0.01), phase=DEVICE)
    device.start()
    _wait_for_instants(clock, 2)
    stop.set()
    assert clock.instants == clock.paced  # paced: a device alone does not race


def _tick_until(stop: object, period_s: float) -> None:
    while not stop.wait(period_s):  # type: ignore[attr-defined]
        pass


def _wait_for_instants(clock: LockstepClock, n: int) -> None:
    """Until time has moved ``n`` times (the deadline only turns a hang into a failure)."""
    deadline = time.monotonic() + 30.0
    while clock.instants < n:
        assert time.monotonic() < deadline, clock.describe()
        time.sleep(0.005)
