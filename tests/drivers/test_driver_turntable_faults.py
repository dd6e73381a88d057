"""The driver against injected faults: a lost link, the watchdog, e-stop, interlock, a stall,
a frozen device, Ctrl-C, a timeout.  In every case the table must end up stopped, and what
stopped it (the driver, the device's watchdog, the hardware chain) is read from the
simulator's motion model.  Faults are injected from a timer thread while the driver is
inside a wait, as they would arrive in a real run.

Host and simulator share the lock-step clock (``helpers/turntable_bench.py``): a fault
lands at its simulated instant and the driver sees it at the poll that follows, in every
run.  The tests whose point is wall time (Ctrl-C, how long a lost link takes to report,
a late reply against a socket timeout) are marked ``realtime``.
"""

from __future__ import annotations

import _thread
import signal
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from helpers.turntable_bench import Later, SimBench, ready_driver

from bench.ports import Axis
from drivers.modbus_link import Endpoint, LinkTiming
from drivers.modbus_turntable import ModbusTurntable
from drivers.turntable_errors import (
    CommandRejected,
    DeviceFault,
    DeviceFrozen,
    EStopActive,
    InterlockOpen,
    LinkLost,
    MotionAborted,
    NotRemote,
    WaitTimeout,
)
from sim_drivers.motion import Fault, Reject

LONG_MOVE_DEG = 36000.0  # 100 turns at 100 deg/s: 6 min of device time


@pytest.fixture
def bench() -> Iterator[SimBench]:
    with SimBench() as b:
        yield b


@pytest.fixture
def rt_bench() -> Iterator[SimBench]:
    """The simulator at 40× the wall clock, the driver on the wall (a real-time test)."""
    with SimBench(speed=40.0) as b:
        yield b


def start_long_move(tt: ModbusTurntable, bench: SimBench) -> None:
    tt.move_by(Axis.OUTER, LONG_MOVE_DEG, rate_deg_s=100.0)
    assert bench.state().outer.moving


def all_stop_writes(tt: ModbusTurntable) -> list[str]:
    sc = tt.map.system["sys_control"].addr
    return [r.doing for r in tt.link.history if r.kind == "write" and r.addr == sc and r.ok
            and r.values == (tt.map.system_control["all_stop"],)]


# --- a lost link ----------------------------------------------------------------------------


@pytest.mark.parametrize("transport", ["tcp", "rtu-tcp", "rtu"])
def test_link_drop_mid_move_raises_link_lost_and_the_returned_link_stops_the_table(
        bench: SimBench, transport: str) -> None:
    tt = ready_driver(bench, transport, watchdog_s=0)  # watchdog off: only we can stop it
    start_long_move(tt, bench)
    drop = Later(bench, 0.2, lambda: bench.inject("link_drop"))
    with pytest.raises(LinkLost) as info:
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    drop.join()
    # retried: two attempts of 0.5 s (a socket timeout never ends early, whatever the load)
    assert info.value.elapsed_s >= 0.9 * tt.timing.no_reply_s
    assert "waiting for outer in position" in str(info.value)
    assert tt.link.lost and bench.state().outer.moving  # nothing could reach the table

    bench.clear("link_drop")
    cleared = bench.clock.now()
    s = bench.wait_state(lambda s: s.outer.mode == 0, "the driver's stop after the link returned")
    # the keep-alive thread's next probe sends the stop first (plus the harness's poll)
    assert bench.clock.now() - cleared <= tt._keepalive.period_s + 0.02 + 1e-9
    bench.wait_state(bench.at_rest, "the table at rest")
    assert not s.watchdog_tripped
    bench.wait_until(lambda: not tt.link.lost, "the restore write's reply")  # may trail the stop
    assert drop.wall_at is not None
    first_ok = next(r for r in tt.link.history if r.t > drop.wall_at and r.ok)
    assert first_ok.kind == "write" and first_ok.addr == tt.map.system["sys_control"].addr
    assert "first act" in first_ok.doing
    assert tt.status().outer.homed  # and the driver is usable again
    tt.move_to(Axis.OUTER, 0.0)
    tt.wait_in_position(Axis.OUTER, timeout_s=10.0)


@pytest.mark.realtime
def test_a_lost_link_is_reported_within_the_documented_worst_case(bench: SimBench) -> None:
    """``LinkTiming.worst_case_s`` is wall time (socket timeouts): measured on the wall."""
    tt = bench.driver(watchdog_s=0)
    bench.inject("link_drop")
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="reading the status"):
        tt.status()
    took = time.monotonic() - t0
    assert 0.9 * tt.timing.no_reply_s <= took <= tt.timing.worst_case_s + 0.3
    bench.clear("link_drop")


def test_link_down_longer_than_the_watchdog_the_device_stops_itself(bench: SimBench) -> None:
    # short socket timeouts: while the link is down each probe blocks that long (wall)
    tt = ready_driver(bench, watchdog_s=1.0, keepalive_s=0.3, timing=LinkTiming(0.5, 0))
    start_long_move(tt, bench)
    drop = Later(bench, 0.3, lambda: bench.inject("link_drop"))
    with pytest.raises(LinkLost):
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    dropped_at = drop.join()
    s = bench.wait_state(lambda s: s.watchdog_tripped and not s.outer.moving,
                         "the device's watchdog to stop the table")
    assert bench.sim.link_down  # the host could not have sent anything
    assert s.outer.enabled and s.outer.position_deg != 0.0  # a stop, not an e-stop
    # tripped one timeout after the last keep-alive that arrived (at most one period
    # before the drop), then a ramp down at the power-on 360°/s²
    assert dropped_at + 1.0 - 0.3 < bench.clock.now() <= dropped_at + 1.0 + 100.0 / 360.0 + 0.1

    bench.clear("link_drop")
    bench.wait_until(lambda: not tt.link.lost, "the keep-alive thread to bring the link back")
    st = tt.status()
    assert st.watchdog_tripped and not st.ready
    with pytest.raises(CommandRejected) as info:
        tt.rotate(Axis.OUTER, 10.0)
    assert info.value.code == Reject.WATCHDOG_TRIPPED
    tt.fault_reset()
    tt.rotate(Axis.OUTER, 10.0)
    tt.wait_at_rate(Axis.OUTER, timeout_s=5.0)


def test_a_server_that_goes_away_and_comes_back(bench: SimBench) -> None:
    tt = ready_driver(bench, watchdog_s=0)
    port = tt.link.endpoint.port
    tt.rotate(Axis.OUTER, 50.0)
    bench.run(bench.sim.stop())  # the connection is closed under the driver
    with pytest.raises(LinkLost, match="reading the status"):
        tt.status()
    assert bench.state().outer.moving
    assert bench.run(bench.sim.start_tcp(port=port)) == port
    st = tt.status()  # reconnects; ALL_STOP goes first
    assert st.outer.active_mode == "off" and "first act" in all_stop_writes(tt)[-1]
    bench.wait_state(bench.at_rest, "the table at rest")


def test_a_request_queued_behind_a_failing_one_fails_with_it(bench: SimBench) -> None:
    tt = bench.driver(watchdog_s=0)
    bench.inject("link_drop")
    first: list[BaseException] = []
    sent_before = len(tt.link.history)

    def poll() -> None:
        try:
            tt.status()
        except LinkLost as exc:
            first.append(exc)

    def held_by_the_other_thread() -> bool:
        if tt.link.lock.acquire(blocking=False):
            tt.link.lock.release()
            return False
        return True
    ahead = threading.Thread(target=poll)  # Modbus only: it never waits on the clock
    ahead.start()
    bench.wait_until(held_by_the_other_thread, "the other thread's request to be in flight")
    with pytest.raises(LinkLost, match="failed with the request ahead of it"):
        tt.status()
    ahead.join()
    # it failed as soon as the request ahead of it had, without attempts of its own: the
    # link recorded the one failed request ahead of it and nothing for this one
    assert first and len(tt.link.history) == sent_before + 1
    assert not tt.link.history[-1].ok
    bench.clear("link_drop")


class DelayingProxy:
    """A TCP proxy that holds back the next replies: a congested or slow link."""

    def __init__(self, target_port: int) -> None:
        self._target = target_port
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.port = self._srv.getsockname()[1]
        self._hold: list[float] = []
        self.released = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def hold_next_replies(self, *delays_s: float) -> None:
        self.released.clear()
        self._hold = list(delays_s)

    def close(self) -> None:
        self._srv.close()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._srv.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self._target))
            for src, dst, replies in ((client, upstream, False), (upstream, client, True)):
                threading.Thread(target=self._pump, args=(src, dst, replies), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, replies: bool) -> None:
        try:
            while data := src.recv(4096):
                if replies and self._hold:
                    time.sleep(self._hold.pop(0))
                    if not self._hold:
                        self.released.set()
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                s.close()


@pytest.mark.realtime
def test_a_late_reply_is_not_taken_for_the_next_one_over_rtu(bench: SimBench) -> None:
    """A reply later than the socket timeout (wall time: the proxy holds it back)."""
    proxy = DelayingProxy(bench.endpoint("rtu-tcp").port)
    tt = bench.turntable(Endpoint.rtu_over_tcp("127.0.0.1", proxy.port), watchdog_ms=0)
    tt.connect()
    try:
        # the first reply comes after the 0.5 s timeout, so the request is sent again; the
        # late reply answers the retry, and the retry's own reply follows 0.1 s later
        proxy.hold_next_replies(0.7, 0.1)
        assert tt.status().remote
        assert proxy.released.wait(5.0)
        tt.enable(Axis.OUTER)  # RTU has no transaction id: a stale reply would answer this
        assert tt.status().outer.enabled and bench.state().outer.enabled
        assert tt.read_positions()[2] is not None
    finally:
        tt.close()
        proxy.close()


# --- the device's own safety chain ------------------------------------------------------------


def test_estop_during_a_wait(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    tt.move_by(Axis.INNER, 90.0)
    estop = Later(bench, 0.2, lambda: bench.inject("estop"))
    with pytest.raises(EStopActive) as info:
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    assert bench.clock.now() - estop.join() <= tt.poll_s  # seen at the next poll
    assert info.value.pressed and "pressed" in info.value.reason
    s = bench.state()
    assert bench.at_rest(s) and not s.outer.enabled and not s.inner.enabled
    with pytest.raises(EStopActive, match="pressed"):
        tt.estop_reset()  # no effect while the button is down
    with pytest.raises(CommandRejected) as rej:
        tt.enable()
    assert rej.value.code == Reject.ESTOP
    bench.clear("estop")
    tt.estop_reset()
    tt.enable()
    assert tt.status().all_homed  # homing survives an e-stop
    tt.move_to(Axis.INNER, 0.0)
    tt.wait_in_position(Axis.INNER, timeout_s=10.0)


def test_interlock_during_a_wait(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    opened = Later(bench, 0.2, lambda: bench.inject("interlock"))
    with pytest.raises(InterlockOpen, match="interlock"):
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    assert bench.clock.now() - opened.join() <= tt.poll_s
    assert bench.state().outer.mode == 0
    s = bench.wait_state(bench.at_rest, "a controlled stop")
    assert s.outer.enabled  # the interlock stops; it does not disable
    with pytest.raises(CommandRejected) as info:
        tt.move_to(Axis.OUTER, 0.0)
    assert info.value.code == Reject.INTERLOCK_OPEN
    bench.clear("interlock")
    tt.move_to(Axis.OUTER, 0.0)
    tt.wait_in_position(Axis.OUTER, timeout_s=10.0)


def test_stall_during_a_wait_raises_the_device_fault(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    Later(bench, 0.2, lambda: bench.inject("stall", "outer"))
    with pytest.raises(DeviceFault) as info:
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    e = info.value
    assert (e.code, e.axis) == (Fault.STALL, Axis.OUTER) and e.text.startswith("STALL")
    s = bench.state()
    assert s.outer.fault is Fault.STALL and not s.outer.enabled and not s.outer.moving
    bench.clear("stall", "outer")
    tt.fault_reset()
    tt.enable(Axis.OUTER)
    tt.move_to(Axis.OUTER, 0.0)
    tt.wait_in_position(Axis.OUTER, timeout_s=10.0)


def test_panel_switched_to_local_during_a_wait(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    Later(bench, 0.2, lambda: bench.inject("local"))
    with pytest.raises(NotRemote):
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    assert bench.state().outer.mode == 0  # ALL_STOP is accepted even on local
    bench.wait_state(bench.at_rest, "the table at rest")


# --- the host side: Ctrl-C, timeouts, aborted motion, a frozen device ---------------------------


@pytest.mark.realtime
def test_keyboard_interrupt_during_a_wait_stops_motion_and_propagates(rt_bench: SimBench
                                                                      ) -> None:
    bench = rt_bench
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    # a process started with SIGINT ignored (a background job) would ignore the simulated
    # Ctrl-C too: give this one Python's own handler
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        ctrl_c = Later(bench, 8.0, _thread.interrupt_main)  # 0.2 s of wall time
        with pytest.raises(KeyboardInterrupt):
            tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
        ctrl_c.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert bench.state().outer.mode == 0
    assert "outer in position failed" in all_stop_writes(tt)[-1]
    s = bench.wait_state(bench.at_rest, "the table at rest")
    assert not s.watchdog_tripped
    assert s.outer.position_deg != 0.0  # stopped long before the end of the move
    tt.move_to(Axis.OUTER, 0.0)  # the link is clean after the interrupted request
    tt.wait_in_position(Axis.OUTER, timeout_s=10.0)


def test_a_wait_that_times_out_stops_motion(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    t0 = bench.clock.now()
    with pytest.raises(WaitTimeout, match="outer in position.*last seen: outer") as info:
        tt.wait_in_position(Axis.OUTER, timeout_s=0.2)
    assert isinstance(info.value, TimeoutError)
    assert 0.2 <= bench.clock.now() - t0 <= 0.2 + tt.poll_s + 1e-9
    assert bench.state().outer.mode == 0
    bench.wait_state(bench.at_rest, "the table at rest")


def test_motion_stopped_by_someone_else_aborts_the_wait(bench: SimBench) -> None:
    tt = ready_driver(bench)
    start_long_move(tt, bench)
    Later(bench, 0.2, lambda: tt.stop(Axis.OUTER))  # another thread, through the same lock
    with pytest.raises(MotionAborted, match="mode off"):
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    tt.move_to(Axis.INNER, 175.0)
    tt.wait_in_position(Axis.INNER, timeout_s=30.0)
    tt.rotate(Axis.INNER, 30.0)  # too close to the limit to reach the rate: stops at 180
    with pytest.raises(MotionAborted, match="soft limit"):
        tt.wait_at_rate(Axis.INNER, timeout_s=10.0)
    st = tt.wait_stopped(Axis.INNER)
    assert st.inner.at_max_limit and st.inner.position_deg == 180.0


def test_a_frozen_device_is_reported(bench: SimBench) -> None:
    tt = ready_driver(bench, watchdog_s=0, frozen_after_s=0.3)
    start_long_move(tt, bench)
    frozen = Later(bench, 0.1, bench.device_clock.freeze)  # it answers, its clock stands
    with pytest.raises(DeviceFrozen, match="heartbeat"):
        tt.wait_in_position(Axis.OUTER, timeout_s=30.0)
    # the heartbeat's last change came at most 10 ms (one tick) before the freeze
    assert bench.clock.now() - frozen.join() <= 0.3 + tt.poll_s + 1e-9
    bench.device_clock.thaw()
    assert bench.state().outer.mode == 0  # the stop was sent anyway
    bench.wait_state(bench.at_rest, "the table at rest")
