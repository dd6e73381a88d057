"""The simulated turntable against an independent, plain pymodbus client on real sockets.

The simulator runs in its own thread and event loop, as a device would (the harness of
``helpers/turntable_bench.py``). The tests talk to it only through Modbus (the addresses
come from docs/turntable-modbus.md and are written out here rather than imported), except
where the motion model's angles are checked directly.  The test's thread and the simulator
share the lock-step clock: simulated time moves only while the test waits on it, so a
trajectory is sampled at exact simulated instants and every outcome is awaited by polling
registers until a deadline in simulated time, whatever the machine's load.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from helpers.turntable_bench import SimBench
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusIOException
from pymodbus.framer import FramerType

from bench.reference.angles import wrap180
from sim_drivers.clock import SimClock
from sim_drivers.motion import AxisId, Command, Degrade, Mode, MotionModel, Reject

F32 = ModbusTcpClient.DATATYPE.FLOAT32

# --- the register map, from the document ------------------------------------------------
MAP_VERSION, SYS_STATUS, FAULT_CODE, FAULT_AXIS, HEARTBEAT, UPTIME = 0, 1, 2, 3, 4, 5
SYS_CONTROL, WATCHDOG_MS, KEEPALIVE = 7, 8, 9
OUTER, INNER = 20, 60  # axis bases
CONTROL, MODE, DIRECTION, TARGET, REL, RATE, RATE_LIM, ACC_LIM = 0, 1, 2, 3, 5, 7, 9, 11
SEQ, ACK, REJECT, STATUS, AX_FAULT, ACTIVE = 13, 14, 15, 16, 17, 18
ACT_POS, ACT_RATE, FOLLOW, MAX_RATE, MAX_ACC, SOFT_MIN, SOFT_MAX = 20, 22, 24, 26, 28, 30, 32
# SYS_STATUS bits
READY, ALL_ENABLED, FAULT, ESTOP_OPEN, INTERLOCK, REMOTE, WD_TRIPPED, ALL_HOMED, ESTOP_PRESSED = (
    1 << i for i in range(9))
# AX_STATUS bits
ENABLED, MOVING, IN_POS, AT_RATE, HOMED, AT_LIMIT, AX_FAULTED, REJECTED, AT_MIN, AT_MAX, HOMING = (
    1 << i for i in range(11))
ENABLE, DISABLE, STOP = 1, 2, 4
ALL_STOP, FAULT_RESET, ESTOP_RESET = 1, 2, 4
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 1, 2, 3
OFF, ABSOLUTE, RELATIVE, RATE_MODE, HOME = 0, 1, 2, 3, 4


# --- harness: the simulator in its own thread, on the lock-step clock ------------------------


@pytest.fixture
def bench() -> Iterator[SimBench]:
    with SimBench() as b:
        yield b


@pytest.fixture
def client(bench: SimBench) -> Iterator[ModbusTcpClient]:
    c = ModbusTcpClient("127.0.0.1", port=bench.port, timeout=1.0, retries=1)
    assert c.connect()
    yield c
    c.close()


# --- a few plain client helpers (deliberately not a driver) ---------------------------------


def read_all(c: ModbusTcpClient) -> list[int]:
    r = c.read_holding_registers(0, count=100, device_id=1)
    assert not r.isError(), r
    return r.registers


def f32(regs: list[int], addr: int) -> float:
    return float(c_from(regs[addr:addr + 2]))


def c_from(words: list[int]) -> float:
    return ModbusTcpClient.convert_from_registers(words, F32, word_order="big")  # type: ignore


def w32(x: float) -> list[int]:
    return ModbusTcpClient.convert_to_registers(x, F32, word_order="big")


def uptime_s(regs: list[int]) -> float:
    return ((regs[UPTIME] << 16) | regs[UPTIME + 1]) / 1000.0


def write(c: ModbusTcpClient, addr: int, values: list[int]) -> Any:
    return c.write_registers(addr, values, device_id=1)


def command(c: ModbusTcpClient, base: int, mode: int, *, target: float = 0.0, dist: float = 0.0,
            rate: float = 0.0, rate_limit: float | None = None, accel: float | None = None,
            direction: int = 0) -> tuple[int, list[int]]:
    """One 13-register write (MODE … CMD_SEQ); returns (seq, registers just after)."""
    regs = read_all(c)
    vlim = f32(regs, base + RATE_LIM) if rate_limit is None else rate_limit
    alim = f32(regs, base + ACC_LIM) if accel is None else accel
    seq = (regs[base + SEQ] + 1) & 0xFFFF
    values = [mode, direction, *w32(target), *w32(dist), *w32(rate), *w32(vlim), *w32(alim), seq]
    r = write(c, base + MODE, values)
    assert not r.isError(), r
    return seq, read_all(c)


def accepted(c: ModbusTcpClient, base: int, mode: int, **kw: Any) -> list[int]:
    seq, regs = command(c, base, mode, **kw)
    assert regs[base + ACK] == seq and not regs[base + STATUS] & REJECTED, (
        f"rejected with reason {regs[base + REJECT]}")
    return regs


def wait_for(bench: SimBench, c: ModbusTcpClient, pred: Callable[[list[int]], bool],
             timeout_s: float = 30.0, what: str = "condition") -> list[int]:
    """Read the registers on the clock's poll grid until ``pred`` holds."""
    got: list[list[int]] = []

    def holds() -> bool:
        got[:] = [read_all(c)]
        return pred(got[0])
    try:
        bench.wait_until(holds, what, timeout_s)
    except AssertionError:
        regs = got[0]
        raise AssertionError(f"timed out waiting for {what}; SYS_STATUS={regs[SYS_STATUS]:#x}"
                             f" outer={regs[OUTER + STATUS]:#x}"
                             f" inner={regs[INNER + STATUS]:#x}") from None
    return got[0]


def stepped(bench: SimBench, c: ModbusTcpClient, dt: float = 0.02) -> list[int]:
    """Let ``dt`` of simulated time pass and read the image of the new instant: a
    trajectory sampled in simulated time, however busy the machine is."""
    bench.sleep(dt)
    return read_all(c)


def bit(base: int, mask: int) -> Callable[[list[int]], bool]:
    return lambda regs: bool(regs[base + STATUS] & mask)


def enable_and_home(bench: SimBench, c: ModbusTcpClient) -> list[int]:
    for base in (OUTER, INNER):
        assert not write(c, base + CONTROL, [ENABLE]).isError()
    for base in (OUTER, INNER):
        accepted(c, base, HOME)
    return wait_for(bench, c, lambda r: bool(r[SYS_STATUS] & ALL_HOMED), what="both homed")


def exc_code(r: Any) -> int | None:
    return r.exception_code if r.isError() else None


def pos_close(a: float, b: float, tol: float = 1e-3) -> bool:
    """Angles equal modulo 360."""
    return abs(wrap180(a - b)) <= tol


# --- identity, status, heartbeat ------------------------------------------------------------


def test_map_version_maxima_and_power_on_state(bench: SimBench, client: ModbusTcpClient) -> None:
    regs = read_all(client)
    assert regs[MAP_VERSION] == 1
    assert f32(regs, OUTER + MAX_RATE) == 1200.0 and f32(regs, OUTER + MAX_ACC) == 1200.0
    assert f32(regs, INNER + MAX_RATE) == 60.0 and f32(regs, INNER + MAX_ACC) == 120.0
    assert math.radians(f32(regs, OUTER + MAX_RATE)) > 20.0  # the paper's 20 rad/s spin
    assert (f32(regs, INNER + SOFT_MIN), f32(regs, INNER + SOFT_MAX)) == (-180.0, 180.0)
    assert regs[SYS_STATUS] & (READY | REMOTE) == READY | REMOTE
    assert not regs[SYS_STATUS] & (ALL_ENABLED | ALL_HOMED | FAULT | ESTOP_OPEN | WD_TRIPPED)
    for base in (OUTER, INNER):
        assert regs[base + STATUS] & (ENABLED | HOMED | MOVING) == 0
        assert f32(regs, base + ACT_POS) == 0.0  # reads 0 where it powered up
    later = wait_for(bench, client, lambda r: r[HEARTBEAT] != regs[HEARTBEAT], what="heartbeat")
    assert uptime_s(later) > uptime_s(regs)


# --- homing, moves, rate --------------------------------------------------------------------


def test_homing_sets_homed_and_position_zero(bench: SimBench, client: ModbusTcpClient) -> None:
    write(client, OUTER + CONTROL, [ENABLE])
    seq, regs = command(client, OUTER, ABSOLUTE, target=90.0)
    assert regs[OUTER + ACK] != seq and regs[OUTER + REJECT] == Reject.NOT_HOMED
    accepted(client, OUTER, HOME)
    regs = read_all(client)
    assert regs[OUTER + STATUS] & HOMING and regs[OUTER + ACTIVE] == HOME
    regs = wait_for(bench, client, bit(OUTER, HOMED), what="outer homed")
    assert not regs[OUTER + STATUS] & HOMING and regs[OUTER + ACTIVE] == OFF
    assert pos_close(f32(regs, OUTER + ACT_POS), 0.0)
    assert 0.0 <= f32(regs, OUTER + ACT_POS) < 360.0
    write(client, INNER + CONTROL, [ENABLE])
    accepted(client, INNER, HOME)
    regs = wait_for(bench, client, lambda r: bool(r[SYS_STATUS] & ALL_HOMED), what="both homed")
    assert abs(f32(regs, INNER + ACT_POS)) < 1e-6
    outer_true, inner_true = bench.motion.angles_at(bench.clock.now())
    assert pos_close(outer_true, 0.0, 1e-9) and abs(inner_true) < 1e-9  # home = encoder index


def test_absolute_move_reaches_target_and_sets_in_position(bench: SimBench,
                                                           client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    regs = accepted(client, OUTER, ABSOLUTE, target=90.0, rate_limit=90.0, accel=180.0)
    assert regs[OUTER + STATUS] & MOVING and not regs[OUTER + STATUS] & IN_POS
    accepted(client, INNER, ABSOLUTE, target=-45.5)
    regs = wait_for(bench, client, lambda r: bool(r[OUTER + STATUS] & r[INNER + STATUS] & IN_POS),
                    what="both in position")
    assert f32(regs, OUTER + ACT_POS) == 90.0 and f32(regs, INNER + ACT_POS) == -45.5
    assert regs[OUTER + ACTIVE] == ABSOLUTE and not regs[SYS_STATUS] & (1 << 9)  # not MOVING


def test_outer_takes_shortest_way_or_commanded_direction(bench: SimBench,
                                                        client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, ABSOLUTE, target=10.0)
    wait_for(bench, client, bit(OUTER, IN_POS))
    for target, direction, sign in ((350.0, 0, -1.0), (20.0, 2, -1.0), (0.0, 1, 1.0)):
        accepted(client, OUTER, ABSOLUTE, target=target, direction=direction, rate_limit=30.0,
                 accel=30.0)
        regs = wait_for(bench, client, lambda r: f32(r, OUTER + ACT_RATE) != 0.0, what="motion")
        assert math.copysign(1.0, f32(regs, OUTER + ACT_RATE)) == sign, (target, direction)
        regs = wait_for(bench, client, bit(OUTER, IN_POS), what=f"in position at {target}")
        assert pos_close(f32(regs, OUTER + ACT_POS), target)


def test_relative_move_and_outer_position_wraps(bench: SimBench, client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RELATIVE, dist=370.0, rate_limit=180.0, accel=360.0)
    seen = []
    regs = stepped(bench, client, 0.05)
    while not regs[OUTER + STATUS] & IN_POS:
        seen.append(f32(regs, OUTER + ACT_POS))
        regs = stepped(bench, client, 0.05)
        assert len(seen) < 200, "never in position"
    assert all(0.0 <= p < 360.0 for p in seen)
    assert any(b < a for a, b in zip(seen, seen[1:], strict=False))  # a positive move wrapped
    assert pos_close(f32(regs, OUTER + ACT_POS), 10.0)
    accepted(client, OUTER, RELATIVE, dist=-20.0)
    regs = wait_for(bench, client, bit(OUTER, IN_POS))
    assert pos_close(f32(regs, OUTER + ACT_POS), 350.0) and f32(regs, OUTER + ACT_POS) > 300.0


def test_rate_mode_ramps_at_the_acceleration_limit(bench: SimBench,
                                                   client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    rate, accel = 1146.0, 1200.0  # 20 rad/s, reached in 0.955 s
    t_before = uptime_s(read_all(client))
    regs = accepted(client, OUTER, RATE_MODE, rate=rate, rate_limit=1200.0, accel=accel)
    t_after = uptime_s(regs)
    samples = []
    while not regs[OUTER + STATUS] & AT_RATE:
        samples.append((uptime_s(regs), f32(regs, OUTER + ACT_RATE)))
        assert 0.0 <= f32(regs, OUTER + ACT_POS) < 360.0
        regs = stepped(bench, client, 0.02)
        assert uptime_s(regs) - t_after < 5.0, "never reached the rate"
    t_at = uptime_s(regs)
    assert f32(regs, OUTER + ACT_RATE) == rate
    assert t_at - t_before >= rate / accel - 0.002  # not faster than the limit allows
    assert t_at - t_after <= rate / accel + 2.0  # nor much slower (poll granularity)
    ramp = [(t, v) for t, v in samples if 0.0 < v < rate]
    assert len(ramp) >= 3, "too few samples on the ramp"
    for t, v in ramp:  # v = accel · (t − t_cmd) with t_cmd in [t_before, t_after]
        assert accel * (t - t_after - 0.001) - 0.01 <= v <= accel * (t - t_before + 0.001) + 0.01
    wait_for(bench, client, lambda r: uptime_s(r) > t_at + 0.6, what="0.6 s at rate")
    t2 = bench.clock.now()
    a1, a2 = bench.motion.angles_at(t2 - 0.5), bench.motion.angles_at(t2)
    assert pos_close(a2[0] - a1[0], rate * 0.5, 1e-9)  # exact at constant rate


def test_stop_decelerates_at_the_acceleration_limit(bench: SimBench,
                                                    client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RATE_MODE, rate=600.0, rate_limit=600.0, accel=300.0)
    wait_for(bench, client, bit(OUTER, AT_RATE))
    t_before = uptime_s(read_all(client))
    assert not write(client, OUTER + CONTROL, [STOP]).isError()
    regs = read_all(client)
    assert regs[OUTER + ACTIVE] == OFF and regs[OUTER + STATUS] & MOVING
    rates = []
    while regs[OUTER + STATUS] & MOVING:
        t, v = uptime_s(regs), f32(regs, OUTER + ACT_RATE)
        assert v >= 600.0 - 300.0 * (t - t_before + 0.001) - 0.01  # no harder than the limit
        rates.append(v)
        regs = stepped(bench, client, 0.05)
        assert len(rates) < 200, "never stopped"
    assert uptime_s(regs) - t_before >= 2.0 - 0.002  # 600 deg/s at 300 deg/s² takes 2 s
    assert f32(regs, OUTER + ACT_RATE) == 0.0 and regs[OUTER + STATUS] & ENABLED
    assert any(100.0 < v < 500.0 for v in rates), "no intermediate rate seen"


def test_disable_stops_then_switches_off(bench: SimBench, client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RATE_MODE, rate=300.0)
    wait_for(bench, client, bit(OUTER, AT_RATE))
    write(client, OUTER + CONTROL, [DISABLE])
    seq, regs = command(client, OUTER, RATE_MODE, rate=300.0)
    assert regs[OUTER + ACK] != seq and regs[OUTER + REJECT] == Reject.NOT_ENABLED
    regs = wait_for(bench, client, lambda r: not r[OUTER + STATUS] & ENABLED, what="disabled")
    assert f32(regs, OUTER + ACT_RATE) == 0.0 and not regs[OUTER + STATUS] & MOVING


# --- safety chain, watchdog -----------------------------------------------------------------


def test_estop_stops_both_axes_at_once_and_needs_a_reset(bench: SimBench,
                                                         client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RATE_MODE, rate=500.0, rate_limit=600.0)
    accepted(client, INNER, RATE_MODE, rate=20.0)
    wait_for(bench, client, lambda r: bool(r[OUTER + STATUS] & r[INNER + STATUS] & AT_RATE))
    bench.call(bench.sim.inject, "estop")
    regs = read_all(client)
    assert regs[SYS_STATUS] & (ESTOP_OPEN | ESTOP_PRESSED) == ESTOP_OPEN | ESTOP_PRESSED
    assert not regs[SYS_STATUS] & READY
    for base in (OUTER, INNER):  # no ramp: stopped at the very next read
        assert f32(regs, base + ACT_RATE) == 0.0
        assert not regs[base + STATUS] & (ENABLED | MOVING)
    t1 = bench.clock.now()
    bench.sleep(0.5)  # half a simulated second later: not a hair moved
    assert bench.motion.angles_at(bench.clock.now()) == bench.motion.angles_at(t1)
    write(client, OUTER + CONTROL, [ENABLE])
    regs = read_all(client)
    assert regs[OUTER + REJECT] == Reject.ESTOP and regs[OUTER + STATUS] & REJECTED
    write(client, SYS_CONTROL, [ESTOP_RESET])  # still pressed: no effect
    assert read_all(client)[SYS_STATUS] & ESTOP_OPEN
    bench.call(bench.sim.clear, "estop")
    regs = read_all(client)
    assert regs[SYS_STATUS] & ESTOP_OPEN and not regs[SYS_STATUS] & ESTOP_PRESSED  # latched
    write(client, SYS_CONTROL, [ESTOP_RESET])
    regs = read_all(client)
    assert not regs[SYS_STATUS] & ESTOP_OPEN and regs[SYS_STATUS] & READY
    write(client, OUTER + CONTROL, [ENABLE])
    regs = read_all(client)
    assert regs[OUTER + STATUS] & (ENABLED | HOMED) == ENABLED | HOMED  # homing kept
    assert not regs[OUTER + STATUS] & REJECTED


def test_interlock_stops_and_refuses_motion(bench: SimBench, client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RATE_MODE, rate=200.0, accel=100.0)
    wait_for(bench, client, bit(OUTER, AT_RATE))
    bench.call(bench.sim.inject, "interlock")
    regs = read_all(client)
    assert regs[SYS_STATUS] & INTERLOCK and not regs[SYS_STATUS] & READY
    assert regs[OUTER + STATUS] & MOVING  # a controlled stop (2 s), not an e-stop
    wait_for(bench, client, lambda r: not r[OUTER + STATUS] & MOVING, what="stopped")
    seq, regs = command(client, INNER, ABSOLUTE, target=10.0)
    assert regs[INNER + ACK] != seq and regs[INNER + REJECT] == Reject.INTERLOCK_OPEN
    assert regs[INNER + STATUS] & REJECTED and regs[INNER + STATUS] & ENABLED
    bench.call(bench.sim.clear, "interlock")
    regs = accepted(client, INNER, ABSOLUTE, target=10.0)
    assert not regs[INNER + STATUS] & REJECTED and regs[INNER + REJECT] == 0
    wait_for(bench, client, bit(INNER, IN_POS))


def test_watchdog_trips_when_keepalive_stops_while_moving(bench: SimBench,
                                                        client: ModbusTcpClient) -> None:
    """Keep-alives every 5 s hold a 10 s watchdog off for 20 s; after the last one it trips
    at 10 s, not a tick before (simulated time: whatever the machine's load)."""
    c = client
    for base in (OUTER, INNER):
        assert not write(c, base + CONTROL, [ENABLE]).isError()
        accepted(c, base, HOME)
    bench.sleep(120.0)
    assert read_all(c)[SYS_STATUS] & ALL_HOMED
    assert not write(c, WATCHDOG_MS, [10000]).isError()
    assert read_all(c)[WATCHDOG_MS] == 10000
    accepted(c, OUTER, RATE_MODE, rate=100.0)
    for n in range(1, 5):  # 20 s simulated, twice the timeout
        assert not write(c, KEEPALIVE, [n]).isError()
        bench.sleep(5.0)
        assert not read_all(c)[SYS_STATUS] & WD_TRIPPED
    assert not write(c, KEEPALIVE, [5]).isError()
    last_keepalive = uptime_s(read_all(c))
    bench.sleep(9.99)
    assert not read_all(c)[SYS_STATUS] & WD_TRIPPED  # not before the timeout
    bench.sleep(0.02)
    regs = read_all(c)
    assert regs[SYS_STATUS] & WD_TRIPPED
    assert 10.0 - 0.002 <= uptime_s(regs) - last_keepalive <= 10.0 + 0.03
    assert regs[OUTER + STATUS] & ENABLED and not regs[SYS_STATUS] & READY
    bench.sleep(30.0)
    assert not read_all(c)[OUTER + STATUS] & MOVING  # stopped after the trip
    seq, regs = command(c, OUTER, RATE_MODE, rate=100.0)
    assert regs[OUTER + ACK] != seq and regs[OUTER + REJECT] == Reject.WATCHDOG_TRIPPED
    write(c, SYS_CONTROL, [FAULT_RESET])
    assert not read_all(c)[SYS_STATUS] & WD_TRIPPED
    accepted(c, OUTER, OFF)


# --- command interface ----------------------------------------------------------------------


def test_sequence_number_ack_and_reject(bench: SimBench, client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    regs = accepted(client, OUTER, RELATIVE, dist=90.0)
    seq = regs[OUTER + SEQ]
    wait_for(bench, client, bit(OUTER, IN_POS))
    assert not write(client, OUTER + SEQ, [seq]).isError()  # same number again: no new move
    regs = read_all(client)
    assert regs[OUTER + STATUS] & IN_POS and pos_close(f32(regs, OUTER + ACT_POS), 90.0)
    seq2, regs = command(client, INNER, RATE_MODE, rate=40.0)  # above RATE_LIMIT 30
    assert regs[INNER + ACK] != seq2 and regs[INNER + SEQ] == seq2
    assert regs[INNER + STATUS] & REJECTED and regs[INNER + REJECT] == Reject.RATE_ABOVE_LIMIT
    regs = accepted(client, INNER, RATE_MODE, rate=20.0)
    assert regs[INNER + REJECT] == 0
    accepted(client, INNER, OFF)
    write(client, OUTER + MODE, [OFF])
    write(client, OUTER + SEQ, [0xFFFF])  # any new number is a command (here: stop)
    assert read_all(client)[OUTER + ACK] == 0xFFFF
    regs = accepted(client, OUTER, OFF)  # and the next one wraps
    assert regs[OUTER + ACK] == 0 and regs[OUTER + SEQ] == 0


def test_inner_soft_limits(bench: SimBench, client: ModbusTcpClient) -> None:
    enable_and_home(bench, client)
    before = read_all(client)[INNER + TARGET:INNER + TARGET + 2]
    r = write(client, INNER + TARGET, w32(190.0))
    assert exc_code(r) == ILLEGAL_VALUE
    assert read_all(client)[INNER + TARGET:INNER + TARGET + 2] == before  # unchanged
    assert not write(client, INNER + SOFT_MIN, [*w32(-30.0), *w32(40.0)]).isError()
    assert exc_code(write(client, INNER + TARGET, w32(50.0))) == ILLEGAL_VALUE
    assert exc_code(write(client, INNER + SOFT_MIN, w32(45.0))) == ILLEGAL_VALUE  # min > max
    assert exc_code(write(client, INNER + SOFT_MAX, w32(181.0))) == ILLEGAL_VALUE
    regs = read_all(client)
    assert (f32(regs, INNER + SOFT_MIN), f32(regs, INNER + SOFT_MAX)) == (-30.0, 40.0)
    seq, regs = command(client, INNER, RELATIVE, dist=50.0)
    assert regs[INNER + ACK] != seq and regs[INNER + REJECT] == Reject.OUT_OF_TRAVEL
    accepted(client, INNER, RATE_MODE, rate=25.0)
    regs = wait_for(bench, client, bit(INNER, AT_LIMIT), what="at limit")
    assert regs[INNER + STATUS] & AT_MAX and not regs[INNER + STATUS] & (AT_MIN | MOVING)
    assert f32(regs, INNER + ACT_POS) == 40.0 and regs[INNER + ACTIVE] == OFF
    seq, regs = command(client, INNER, RATE_MODE, rate=25.0)
    assert regs[INNER + ACK] != seq and regs[INNER + REJECT] == Reject.AT_LIMIT
    accepted(client, INNER, RATE_MODE, rate=-25.0)  # away from the limit is fine
    regs = wait_for(bench, client, bit(INNER, AT_MIN), what="at min limit")
    assert f32(regs, INNER + ACT_POS) == -30.0


@pytest.mark.parametrize(("addr", "values", "code"), [
    (OUTER + MODE, [5], ILLEGAL_VALUE),  # unknown mode
    (OUTER + DIRECTION, [3], ILLEGAL_VALUE),
    (INNER + DIRECTION, [1], ILLEGAL_VALUE),  # the inner axis has no direction choice
    (OUTER + TARGET, w32(360.0), ILLEGAL_VALUE),
    (OUTER + TARGET, w32(-1.0), ILLEGAL_VALUE),
    (OUTER + RATE, w32(1300.0), ILLEGAL_VALUE),  # above the device maximum
    (INNER + RATE, w32(-61.0), ILLEGAL_VALUE),
    (OUTER + RATE_LIM, w32(-5.0), ILLEGAL_VALUE),  # negative
    (INNER + ACC_LIM, w32(0.0), ILLEGAL_VALUE),
    (INNER + ACC_LIM, w32(121.0), ILLEGAL_VALUE),
    (OUTER + REL, w32(float("nan")), ILLEGAL_VALUE),
    (OUTER + CONTROL, [ENABLE | STOP], ILLEGAL_VALUE),
    (SYS_CONTROL, [8], ILLEGAL_VALUE),
    (WATCHDOG_MS, [10], ILLEGAL_VALUE),
    (OUTER + ACT_POS, w32(1.0), ILLEGAL_ADDRESS),  # read-only
    (OUTER + ACK, [1], ILLEGAL_ADDRESS),
    (MAP_VERSION, [2], ILLEGAL_ADDRESS),
    (12, [0], ILLEGAL_ADDRESS),  # reserved
    (OUTER + SOFT_MIN, w32(0.0), ILLEGAL_ADDRESS),  # the outer axis has no soft limits
    (OUTER + TARGET + 1, [0], ILLEGAL_ADDRESS),  # half a float
    (OUTER + SEQ, [1, 0], ILLEGAL_ADDRESS),  # runs into CMD_ACK
    (100, [0], ILLEGAL_ADDRESS),  # unmapped
])
def test_bad_writes_get_an_exception_and_change_nothing(client: ModbusTcpClient, addr: int,
                                                        values: list[int], code: int) -> None:
    before = read_all(client)
    assert exc_code(write(client, addr, values)) == code
    after = read_all(client)
    for a in range(addr, min(addr + len(values), 100)):
        assert after[a] == before[a]
    assert after[OUTER + SEQ] == before[OUTER + SEQ] and not after[OUTER + STATUS] & ENABLED


def test_other_tables_and_unmapped_reads(client: ModbusTcpClient) -> None:
    assert exc_code(client.read_holding_registers(100, count=1, device_id=1)) == ILLEGAL_ADDRESS
    assert exc_code(client.read_holding_registers(90, count=11, device_id=1)) == ILLEGAL_ADDRESS
    assert exc_code(client.read_input_registers(0, count=1, device_id=1)) == ILLEGAL_FUNCTION
    assert exc_code(client.read_coils(0, count=1, device_id=1)) == ILLEGAL_FUNCTION
    single = client.write_register(OUTER + CONTROL, ENABLE, device_id=1)  # FC 6
    assert not single.isError() and single.registers == [0]  # pulse register reads back 0
    assert read_all(client)[OUTER + STATUS] & ENABLED


# --- transports and injected faults ---------------------------------------------------------


def test_rtu_framing_over_tcp(bench: SimBench) -> None:
    port = bench.run(bench.sim.start_rtu_tcp())
    c = ModbusTcpClient("127.0.0.1", port=port, framer=FramerType.RTU, timeout=1.0, retries=1)
    try:
        assert c.connect()
        assert read_all(c)[MAP_VERSION] == 1
        enable_and_home(bench, c)
        accepted(c, INNER, ABSOLUTE, target=30.0)
        regs = wait_for(bench, c, bit(INNER, IN_POS))
        assert f32(regs, INNER + ACT_POS) == 30.0
    finally:
        c.close()


def test_rtu_on_a_serial_device(bench: SimBench) -> None:
    path = bench.run(bench.sim.start_rtu_pty())
    assert path.startswith("/dev/")
    c = ModbusSerialClient(path, framer=FramerType.RTU, baudrate=19200, timeout=0.5, retries=0)
    try:
        assert c.connect()
        r = c.read_holding_registers(0, count=100, device_id=1)
        assert not r.isError() and r.registers[MAP_VERSION] == 1
        assert not c.write_registers(OUTER + CONTROL, [ENABLE], device_id=1).isError()
        r = c.read_holding_registers(OUTER + STATUS, count=1, device_id=1)
        assert r.registers[0] & ENABLED
        with pytest.raises(ModbusIOException):  # another device id on the line: no reply
            c.read_holding_registers(0, count=1, device_id=2)
    finally:
        c.close()


def test_link_drop_times_out_and_recovers(bench: SimBench) -> None:
    c = ModbusTcpClient("127.0.0.1", port=bench.port, timeout=0.3, retries=0)
    try:
        assert c.connect()
        assert read_all(c)[MAP_VERSION] == 1
        bench.call(bench.sim.inject, "link_drop")
        with pytest.raises(ModbusIOException):
            c.read_holding_registers(0, count=1, device_id=1)
        with pytest.raises(ModbusIOException):  # a write that never arrives
            c.write_registers(OUTER + CONTROL, [ENABLE], device_id=1)
        bench.call(bench.sim.clear, "link_drop")
        regs = read_until_answered(bench, c)
        assert not regs[OUTER + STATUS] & ENABLED  # the lost write had no effect
        bench.call(bench.sim.inject, "link_drop", duration_s=1.0)  # simulated seconds
        with pytest.raises(ModbusIOException):
            c.read_holding_registers(0, count=1, device_id=1)
        dropped = bench.clock.now()
        assert read_until_answered(bench, c)[MAP_VERSION] == 1
        assert bench.clock.now() - dropped >= 1.0  # not before the drop's end
    finally:
        c.close()


def read_until_answered(bench: SimBench, c: ModbusTcpClient, timeout_s: float = 5.0
                        ) -> list[int]:
    """Read until the link answers, trying every 0.25 s of simulated time (each try that
    gets no reply costs the client's timeout in wall time)."""
    deadline = bench.clock.now() + timeout_s
    while True:
        try:
            return read_all(c)
        except ModbusIOException:
            if bench.clock.now() > deadline:
                raise
            bench.sleep(0.25)


@pytest.mark.parametrize(("fault", "code"), [("stall", 2), ("following_error", 1)])
def test_stall_and_following_error_fault_the_axis(bench: SimBench, client: ModbusTcpClient,
                                                  fault: str, code: int) -> None:
    enable_and_home(bench, client)
    accepted(client, OUTER, RATE_MODE, rate=100.0)
    wait_for(bench, client, bit(OUTER, AT_RATE))
    bench.call(bench.sim.inject, fault, axis="outer")
    regs = wait_for(bench, client, lambda r: bool(r[SYS_STATUS] & FAULT), what="fault")
    assert regs[FAULT_CODE] == code and regs[FAULT_AXIS] == 1 and regs[OUTER + AX_FAULT] == code
    assert regs[OUTER + STATUS] & AX_FAULTED and not regs[OUTER + STATUS] & ENABLED
    assert f32(regs, OUTER + ACT_RATE) == 0.0 and not regs[SYS_STATUS] & READY
    assert abs(f32(regs, OUTER + FOLLOW)) == 0.0  # the drive holds where it stopped
    seq, regs = command(client, OUTER, RATE_MODE, rate=100.0)
    assert regs[OUTER + REJECT] == Reject.AXIS_FAULT
    bench.call(bench.sim.clear, fault, axis="outer")
    write(client, SYS_CONTROL, [FAULT_RESET])
    write(client, OUTER + CONTROL, [ENABLE])
    regs = read_all(client)
    assert regs[FAULT_CODE] == 0 and not regs[SYS_STATUS] & FAULT
    assert regs[OUTER + STATUS] & ENABLED and regs[SYS_STATUS] & READY
    accepted(client, OUTER, RATE_MODE, rate=100.0)
    wait_for(bench, client, bit(OUTER, AT_RATE))


def test_two_simulators_in_one_process_are_independent(bench: SimBench,
                                                       client: ModbusTcpClient) -> None:
    with SimBench() as other:
        c2 = ModbusTcpClient("127.0.0.1", port=other.port, timeout=1.0, retries=1)
        try:
            assert c2.connect() and other.port != bench.port
            write(client, OUTER + CONTROL, [ENABLE])
            assert read_all(client)[OUTER + STATUS] & ENABLED
            assert not read_all(c2)[OUTER + STATUS] & ENABLED
        finally:
            c2.close()


# --- the motion model on its own ------------------------------------------------------------


def test_motion_is_deterministic_and_history_is_exact() -> None:
    def run() -> list[tuple[float, float]]:
        clock = SimClock(0.0)  # stepped by hand
        m = MotionModel(clock, start_deg=(10.0, 5.0))
        for ax in AxisId:
            assert m.enable(ax) is Reject.NONE
            m.command(ax, Command(Mode.HOMING))
        clock.advance(30.0)
        m.command(AxisId.OUTER, Command(Mode.RATE, rate_deg_s=1146.0, rate_limit_deg_s=1200.0,
                                        accel_limit_deg_s2=1200.0))
        m.command(AxisId.INNER, Command(Mode.ABSOLUTE, target_deg=33.0))
        clock.advance(1.3)
        m.inject_degrade(AxisId.INNER, Degrade.FOLLOWING_ERROR)
        clock.advance(10.0)
        m.snapshot()
        return [m.angles_at(30.0 + 0.05 * k) for k in range(220)]

    a, b = run(), run()
    assert a == b
    # 1 s after the command the outer is at rate: 0.05 s apart is 57.3° exactly
    for (o1, _), (o2, _) in zip(a[40:], a[41:], strict=False):
        assert pos_close(o2 - o1, 1146.0 * 0.05, 1e-9)


# --- an independent peer: mbpoll (libmodbus) -----------------------------------------------

needs_mbpoll = pytest.mark.skipif(shutil.which("mbpoll") is None,
                                  reason="mbpoll not on PATH (Debian: apt-get install mbpoll)")


def mbpoll(*args: str) -> str:
    out = subprocess.run(["mbpoll", *args], capture_output=True, text=True, timeout=10)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


@needs_mbpoll
@pytest.mark.realtime
@pytest.mark.subprocess
def test_mbpoll_reads_the_map_over_tcp(bench: SimBench) -> None:
    # mbpoll counts references from 1 by default: reference 1 is PDU address 0
    out = mbpoll("-m", "tcp", "-a", "1", "-r", "1", "-c", "1", "-t", "4", "-1",
                 "-p", str(bench.port), "127.0.0.1")
    assert re.search(r"^\[1\]:\s+1\s*$", out, re.MULTILINE), out
    out = mbpoll("-m", "tcp", "-a", "1", "-0", "-r", str(OUTER + MAX_RATE), "-c", "1",
                 "-t", "4:float", "-B", "-1", "-p", str(bench.port), "127.0.0.1")
    assert re.search(rf"^\[{OUTER + MAX_RATE}\]:\s+1200(\.0+)?\s*$", out, re.MULTILINE), out


@needs_mbpoll
@pytest.mark.realtime
@pytest.mark.subprocess
def test_mbpoll_reads_the_map_over_the_serial_device(bench: SimBench) -> None:
    path = bench.run(bench.sim.start_rtu_pty())
    out = mbpoll("-m", "rtu", "-b", "19200", "-P", "none", "-a", "1", "-0", "-r", "0",
                 "-c", "1", "-t", "4", "-1", "-o", "1", path)
    assert re.search(r"^\[0\]:\s+1\s*$", out, re.MULTILINE), out
