"""The Modbus turntable driver against the simulator: commands, waits, limits, rejects.

Real loopback TCP, RTU frames over TCP and RTU on a pty; host and simulator share the
lock-step clock, so every wait and every keep-alive falls on the same simulated instant in
every run.  What the table really did is read from the simulator's motion model, not from
the driver.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from helpers.turntable_bench import SimBench, ready_driver

from bench.ports import Axis, Direction, Turntable
from bench.reference.angles import wrap180
from drivers.modbus_link import Endpoint
from drivers.modbus_turntable import ModbusTurntable
from drivers.register_map import DEFAULT_MAP_PATH
from drivers.turntable_errors import (
    CommandRejected,
    LimitError,
    MapMismatch,
    ModbusExceptionError,
    TurntableError,
)
from drivers.turntable_limits import AxisLimits
from sim_drivers.motion import Reject

TIME_REGS = {4, 5, 6}  # HEARTBEAT, UPTIME_MS: they change by themselves


@pytest.fixture
def bench() -> Iterator[SimBench]:
    with SimBench() as b:
        yield b


def angle_close(a: float, b: float, tol: float = 1e-3) -> bool:
    return abs(wrap180(a - b)) <= tol


def writes(tt: ModbusTurntable) -> list[tuple[int, tuple[int, ...]]]:
    return [(r.addr, r.values) for r in tt.link.history if r.kind == "write"]


def test_endpoints_from_urls() -> None:
    assert Endpoint.parse("tcp://10.0.0.5:5020") == Endpoint.tcp("10.0.0.5", 5020)
    assert Endpoint.parse("tcp://bench") == Endpoint.tcp("bench", 502)
    assert Endpoint.parse("rtu+tcp://127.0.0.1:4001") == Endpoint.rtu_over_tcp("127.0.0.1", 4001)
    ep = Endpoint.parse("rtu:///dev/ttyUSB0?baudrate=38400&parity=E")
    assert ep == Endpoint.serial("/dev/ttyUSB0", 38400, "E")
    assert str(ep) == "rtu:///dev/ttyUSB0?baudrate=38400"
    for bad in ("udp://x:1", "tcp://", "/dev/ttyUSB0"):
        with pytest.raises(ValueError, match="not a turntable address"):
            Endpoint.parse(bad)


# --- connect and status ---------------------------------------------------------------------


def test_connect_reads_identity_maxima_and_sets_the_watchdog(bench: SimBench) -> None:
    tt = bench.driver(watchdog_s=1.0)
    assert isinstance(tt, Turntable)
    assert tt.limits[Axis.OUTER] == AxisLimits(Axis.OUTER, 1200.0, 1200.0, 36000.0, True)
    assert tt.limits[Axis.INNER] == AxisLimits(Axis.INNER, 60.0, 120.0, 360.0, False,
                                               -180.0, 180.0)
    st = tt.status()
    assert st.watchdog_ms == 1000 == bench.motion.watchdog_timeout_ms
    assert st.ready and st.remote and not (st.all_enabled or st.all_homed or st.moving)
    assert st.outer.rate_limit_deg_s == 360.0 and st.inner.accel_limit_deg_s2 == 60.0
    assert st.inner.soft_min_deg == -180.0 and st.outer.soft_min_deg is None
    outer, inner, t1 = tt.read_positions()
    assert (outer, inner) == (0.0, 0.0)  # not homed: reads 0 where it powered up
    assert t1 is not None
    bench.wait_until(lambda: tt.read_positions()[2] > t1, "device time to advance")
    t2 = tt.read_positions()[2]
    assert t2 is not None and abs(t2 - bench.clock.now()) <= 0.001  # one clock: UPTIME_MS
    assert not tt.keepalive_active  # nothing moves: no keep-alives


@pytest.mark.parametrize("transport", ["tcp", "rtu-tcp", "rtu"])
def test_home_move_rotate_stop_on_every_transport(bench: SimBench, transport: str) -> None:
    tt = bench.driver(transport)
    tt.enable()
    assert tt.status().all_enabled
    st = tt.home(timeout_s=30.0)
    assert st.all_homed and st.outer.position_deg == 0.0 and st.inner.position_deg == 0.0
    o, i = bench.motion.angles_at(bench.clock.now())
    assert angle_close(o, 0.0) and abs(i) < 1e-9  # home is the encoder index

    tt.move_to(Axis.INNER, -45.5, rate_deg_s=40.0, accel_deg_s2=100.0)
    st = tt.wait_in_position(Axis.INNER, timeout_s=10.0)
    assert st.inner.position_deg == -45.5 and bench.state().inner.position_deg == -45.5
    assert st.inner.rate_limit_deg_s == 40.0 and st.inner.accel_limit_deg_s2 == 100.0

    tt.move_to(Axis.OUTER, 350.0, direction=Direction.POSITIVE)  # the long way round
    bench.wait_until(lambda: tt.status().outer.rate_deg_s != 0.0, "outer moving")
    assert tt.status().outer.rate_deg_s > 0.0
    assert angle_close(tt.wait_in_position(Axis.OUTER, 10.0).outer.position_deg, 350.0)

    tt.move_by(Axis.OUTER, 380.0, rate_deg_s=360.0, accel_deg_s2=720.0)  # through 0
    assert angle_close(tt.wait_in_position(Axis.OUTER, 10.0).outer.position_deg, 10.0)

    tt.rotate(Axis.OUTER, -200.0, 400.0)
    st = tt.wait_at_rate(Axis.OUTER, timeout_s=10.0)
    assert st.outer.rate_deg_s == -200.0 and bench.state().outer.rate_deg_s == -200.0
    tt.stop(Axis.OUTER)
    tt.wait_stopped(timeout_s=10.0)
    assert not bench.state().outer.moving
    outer, inner, t = tt.read_positions()
    assert angle_close(outer, bench.state().outer.position_deg) and inner == -45.5
    assert t is not None


def test_outer_targets_wrap_and_rate_above_the_limit_raises_it(bench: SimBench) -> None:
    tt = ready_driver(bench)
    tt.move_to(Axis.OUTER, 370.0)
    assert tt.wait_in_position(Axis.OUTER, 10.0).outer.position_deg == 10.0
    tt.move_to(Axis.OUTER, -90.0)
    assert tt.wait_in_position(Axis.OUTER, 10.0).outer.position_deg == 270.0
    tt.rotate(Axis.OUTER, 1146.0, 1200.0)  # 20 rad/s: above the power-on RATE_LIMIT of 360
    st = tt.wait_at_rate(Axis.OUTER, 10.0)
    assert st.outer.rate_deg_s == 1146.0 and st.outer.rate_limit_deg_s == 1146.0


def test_keepalive_feeds_the_watchdog_only_while_moving(bench: SimBench) -> None:
    tt = ready_driver(bench, watchdog_s=0.4, keepalive_s=0.05)
    timeout_s = 0.4
    ka = tt.map.system["keepalive"].addr
    tt.rotate(Axis.OUTER, 90.0)
    assert tt.keepalive_active
    t0 = tt.status().uptime_s
    assert t0 is not None
    # three watchdog timeouts of motion, kept alive
    bench.wait_until(lambda: (tt.status().uptime_s or 0.0) > t0 + 3 * timeout_s,
                     "three watchdog timeouts of motion")
    st = tt.status()
    assert st.moving and not st.watchdog_tripped and st.outer.at_rate
    assert sum(1 for a, _ in writes(tt) if a == ka) >= 3 * 3  # ≥ 3 per timeout
    tt.stop(Axis.OUTER)
    tt.wait_stopped()
    bench.wait_until(lambda: not tt.keepalive_active, "keep-alive thread to go idle")
    n = sum(1 for a, _ in writes(tt) if a == ka)
    bench.sleep(2 * timeout_s)  # two watchdog timeouts at rest
    assert sum(1 for a, _ in writes(tt) if a == ka) == n  # none while idle
    assert not tt.status().watchdog_tripped  # at rest the watchdog does not trip


# --- limits: refused before anything is sent -------------------------------------------------

LIMIT_CASES: list[tuple[str, Callable[[ModbusTurntable], None], str]] = [
    ("inner target beyond travel", lambda tt: tt.move_to(Axis.INNER, 190.0), "target"),
    ("inner target NaN", lambda tt: tt.move_to(Axis.INNER, math.nan), "target"),
    ("outer rate above max", lambda tt: tt.move_to(Axis.OUTER, 10.0, rate_deg_s=1300.0),
     "rate"),
    ("zero rate", lambda tt: tt.move_to(Axis.INNER, 10.0, rate_deg_s=0.0), "rate"),
    ("inner accel above max", lambda tt: tt.move_to(Axis.INNER, 10.0, accel_deg_s2=121.0),
     "acceleration"),
    ("spin above max", lambda tt: tt.rotate(Axis.OUTER, -1250.0), "rate"),
    ("inner spin above max", lambda tt: tt.rotate(Axis.INNER, 61.0), "rate"),
    ("relative beyond device max", lambda tt: tt.move_by(Axis.OUTER, 36001.0), "distance"),
    ("relative end beyond travel", lambda tt: tt.move_by(Axis.INNER, 170.0), "move end"),
    ("inner has no direction", lambda tt: tt.move_to(Axis.INNER, 5.0,
                                                     direction=Direction.NEGATIVE), "direction"),
]


@pytest.mark.parametrize(("call", "quantity"), [c[1:] for c in LIMIT_CASES],
                         ids=[c[0] for c in LIMIT_CASES])
def test_limits_are_refused_before_anything_is_sent(bench: SimBench,
                                                    call: Callable[[ModbusTurntable], None],
                                                    quantity: str) -> None:
    tt = ready_driver(bench)
    tt.move_to(Axis.INNER, 20.0)
    tt.wait_in_position(Axis.INNER, 10.0)
    bench.wait_until(lambda: not tt.keepalive_active, "keep-alives to stop: nothing moves")
    before = tt.link.read(0, 100, "test: registers before")
    n_writes = len(writes(tt))
    with pytest.raises(LimitError, match=quantity) as info:
        call(tt)
    assert "refused before sending" in str(info.value)
    assert len(writes(tt)) == n_writes  # not a single write went out
    after = tt.link.read(0, 100, "test: registers after")
    assert [v for a, v in enumerate(after) if a not in TIME_REGS] == \
        [v for a, v in enumerate(before) if a not in TIME_REGS]
    assert not bench.state().outer.moving and not bench.state().inner.moving


# --- rejects --------------------------------------------------------------------------------


def test_device_rejects_raise_command_rejected_with_the_reason(bench: SimBench) -> None:
    tt = bench.driver()
    with pytest.raises(CommandRejected) as info:
        tt.move_to(Axis.OUTER, 90.0)  # not enabled
    assert info.value.code == Reject.NOT_ENABLED and "NOT_ENABLED" in info.value.text
    tt.enable(Axis.OUTER)
    with pytest.raises(CommandRejected) as info:
        tt.move_to(Axis.OUTER, 90.0)  # not homed
    e = info.value
    assert (e.axis, e.command, e.code) == (Axis.OUTER, "move_to", Reject.NOT_HOMED)
    assert "NOT_HOMED" in str(e) and "outer" in str(e)
    st = tt.status().outer
    assert st.rejected and st.cmd_ack == 0 and st.cmd_seq == 2 and not tt.keepalive_active
    assert not bench.state().outer.moving

    tt.home(Axis.OUTER, timeout_s=30.0)
    bench.inject("local")
    with pytest.raises(CommandRejected) as info:
        tt.rotate(Axis.OUTER, 10.0)
    assert info.value.code == Reject.NOT_REMOTE and "local" in info.value.text
    with pytest.raises(CommandRejected) as info:
        tt.enable(Axis.INNER)
    assert info.value.code == Reject.NOT_REMOTE and info.value.command == "enable"
    bench.clear("local")
    tt.rotate(Axis.OUTER, 10.0)  # accepted again: the sequence continues
    st = tt.status().outer
    assert st.cmd_ack == st.cmd_seq and not st.rejected and st.active_mode == "rate"


def test_a_write_the_device_refuses_names_the_registers(bench: SimBench,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    tt = ready_driver(bench)
    lax = AxisLimits(Axis.OUTER, 5000.0, 1200.0, 36000.0, True)
    monkeypatch.setitem(tt._limits, Axis.OUTER, lax)  # let the driver's own check through
    with pytest.raises(ModbusExceptionError) as info:
        tt.rotate(Axis.OUTER, 1300.0)  # the device checks too: ILLEGAL_DATA_VALUE
    e = info.value
    assert (e.exception_code, e.code_name, e.function_code) == (3, "ILLEGAL_DATA_VALUE", 16)
    assert (e.address, e.count) == (21, 13)
    assert e.names == "outer.mode … outer.cmd_seq" and "21–33" in str(e)
    assert not bench.state().outer.moving  # a refused write changes nothing


# --- map files and identity -----------------------------------------------------------------


def edited_map(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_MAP_PATH.read_text()
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new))
    return path


def test_connect_refuses_another_map_version(bench: SimBench, tmp_path: Path) -> None:
    path = edited_map(tmp_path, "version = 1 ", "version = 2 ")
    tt = bench.turntable(bench.endpoint("tcp"), map_path=path)
    with pytest.raises(MapMismatch, match="reports map version 1"):
        tt.connect()
    assert not tt.link.is_open


def test_modbus_exception_replies_name_the_register(bench: SimBench, tmp_path: Path) -> None:
    # a map that puts the watchdog on a reserved register: the device answers exception 02
    path = edited_map(tmp_path, "watchdog_ms = { addr = 8,", "watchdog_ms = { addr = 12,")
    tt = bench.turntable(bench.endpoint("tcp"), map_path=path)
    with pytest.raises(ModbusExceptionError) as info:
        tt.connect()
    e = info.value
    assert (e.address, e.count, e.exception_code) == (12, 1, 2)
    assert e.names == "watchdog_ms" and "ILLEGAL_DATA_ADDRESS" in str(e)
    assert "configuring the command watchdog" in str(e)
    # another unit id over TCP: DEVICE_FAILURE (04) on the very first read
    path = edited_map(tmp_path, "device_id = 1", "device_id = 2")
    with pytest.raises(ModbusExceptionError) as info:
        bench.turntable(bench.endpoint("tcp"), map_path=path).connect()
    assert info.value.exception_code == 4 and info.value.names == "map_version … inner.soft_max"


def test_a_map_with_split_command_writes_sends_cmd_seq_last(bench: SimBench,
                                                           tmp_path: Path) -> None:
    path = edited_map(tmp_path, "command_one_write = true", "command_one_write = false")
    tt = bench.turntable(bench.endpoint("tcp"), map_path=path, watchdog_ms=0)
    tt.connect()
    tt.enable(Axis.INNER)
    tt.home(Axis.INNER, timeout_s=30.0)
    n = len(writes(tt))
    tt.move_to(Axis.INNER, 12.5)
    assert [a for a, _ in writes(tt)[n:]] == [61, 62, 63, 65, 67, 69, 71, 73]
    assert tt.wait_in_position(Axis.INNER, 10.0).inner.position_deg == 12.5


# --- closing --------------------------------------------------------------------------------


def test_closing_stops_motion(bench: SimBench) -> None:
    tt = ready_driver(bench)
    tt.rotate(Axis.OUTER, 300.0)
    tt.move_by(Axis.INNER, 90.0)
    assert bench.state().outer.moving and bench.state().inner.moving
    tt.close()
    s = bench.state()
    assert s.outer.mode == 0 and s.inner.mode == 0  # stopping at once (ramping down)
    bench.wait_state(bench.at_rest, "table at rest after close")
    assert not bench.state().watchdog_tripped  # stopped by the driver, not the watchdog
    with pytest.raises(TurntableError, match="not connected|closed"):
        tt.move_to(Axis.OUTER, 10.0)
    tt.close()  # closing twice is harmless


def test_leaving_the_context_on_an_error_stops_motion(bench: SimBench) -> None:
    with pytest.raises(RuntimeError, match="procedure bug"):  # noqa: SIM117
        with bench.turntable(bench.endpoint("tcp"), watchdog_ms=0) as tt:
            tt.enable()
            tt.home(timeout_s=30.0)
            tt.rotate(Axis.OUTER, 300.0)
            raise RuntimeError("procedure bug")
    assert bench.state().outer.mode == 0
    bench.wait_state(bench.at_rest, "table at rest after leaving the context")
