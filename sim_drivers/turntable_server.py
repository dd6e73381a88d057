"""The simulated turntable as a real Modbus peer (pymodbus 3.16 SimDevice server).

The register map is ``docs/turntable-modbus.md``.  The simulator owns one register image;
every pymodbus server it starts (TCP, RTU over TCP, RTU on a pty) mirrors that image into its
own block through the ``action`` hook, which runs before every read and write.  So several
transports can serve one device at once, every read shows the motion model at the moment of
the request, and a write is validated and applied (or refused with a Modbus exception) before
pymodbus stores it.  Data flows one way: motion model → image → servers; writes go back only
as model calls.

Servers are built directly (``ModbusTcpServer`` / ``ModbusSerialServer``, not the
``StartAsync*`` singletons), so a test process can run many simulators.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import os
import struct
import tty
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusBaseServer, ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from sim_drivers.clock import SimClock
from sim_drivers.motion import (
    AxisId,
    AxisSpec,
    AxisState,
    Command,
    Degrade,
    Direction,
    Mode,
    MotionModel,
    Reject,
)

MAP_VERSION = 1
DEVICE_ID = 1
MAP_SIZE = 100  # addresses 0..99 are readable; 100 and up are unmapped
AXIS_BASE = {AxisId.OUTER: 20, AxisId.INNER: 60}
AXIS_STRIDE = 40
WATCHDOG_RANGE_MS = (50, 60000)  # or 0 = off
FAULTS = ("link_drop", "stall", "following_error", "estop", "interlock", "local")
_FUNCTION_CODES = {3, 6, 16, 22, 23}  # holding registers only


class SysReg(IntEnum):
    MAP_VERSION = 0
    SYS_STATUS = 1
    FAULT_CODE = 2
    FAULT_AXIS = 3
    HEARTBEAT = 4
    UPTIME_MS = 5  # uint32, 5-6
    SYS_CONTROL = 7
    WATCHDOG_MS = 8
    KEEPALIVE = 9


class AxisReg(IntEnum):
    """Offsets inside an axis block; +1..+13 is one write for a whole command."""

    CONTROL = 0
    MODE = 1
    DIRECTION = 2
    TARGET_POS = 3  # float32, 3-4
    REL_DIST = 5
    TARGET_RATE = 7
    RATE_LIMIT = 9
    ACCEL_LIMIT = 11
    CMD_SEQ = 13
    CMD_ACK = 14
    REJECT_REASON = 15
    STATUS = 16
    FAULT_CODE = 17
    ACTIVE_MODE = 18
    ACT_POS = 20  # float32, 20-21
    ACT_RATE = 22
    FOLLOW_ERR = 24
    MAX_RATE = 26
    MAX_ACCEL = 28
    SOFT_MIN = 30  # inner axis only
    SOFT_MAX = 32  # inner axis only


class SysStatus(IntFlag):
    READY = 1 << 0
    ENABLED = 1 << 1  # both axes
    FAULT = 1 << 2
    ESTOP_OPEN = 1 << 3  # pressed, or released but not yet reset
    INTERLOCK_OPEN = 1 << 4
    REMOTE = 1 << 5
    WATCHDOG_TRIPPED = 1 << 6
    ALL_HOMED = 1 << 7
    ESTOP_PRESSED = 1 << 8
    MOVING = 1 << 9  # either axis


class SysControl(IntFlag):
    ALL_STOP = 1 << 0
    FAULT_RESET = 1 << 1
    ESTOP_RESET = 1 << 2


_SYS_CONTROL_BITS = 0b111


class AxisStatus(IntFlag):
    ENABLED = 1 << 0
    MOVING = 1 << 1
    IN_POSITION = 1 << 2
    AT_RATE = 1 << 3
    HOMED = 1 << 4
    AT_LIMIT = 1 << 5
    FAULT = 1 << 6
    REJECTED = 1 << 7
    AT_MIN_LIMIT = 1 << 8
    AT_MAX_LIMIT = 1 << 9
    HOMING = 1 << 10


class AxisControl(IntFlag):
    ENABLE = 1 << 0
    DISABLE = 1 << 1
    STOP = 1 << 2


# --- the register image ------------------------------------------------------------------


def f32_to_regs(x: float) -> list[int]:
    """IEEE-754 float32, high word first (pymodbus word_order="big")."""
    hi, lo = struct.unpack(">HH", struct.pack(">f", x))
    return [hi, lo]


def regs_to_f32(hi: int, lo: int) -> float:
    return struct.unpack(">f", struct.pack(">HH", hi, lo))[0]


class _Image:
    """The 100 holding registers of the device."""

    def __init__(self, regs: list[int] | None = None) -> None:
        self.regs = list(regs) if regs is not None else [0] * MAP_SIZE

    def copy(self) -> _Image:
        return _Image(self.regs)

    def u16(self, addr: int) -> int:
        return self.regs[addr]

    def f32(self, addr: int) -> float:
        return regs_to_f32(self.regs[addr], self.regs[addr + 1])

    def set_u16(self, addr: int, value: int) -> None:
        self.regs[addr] = int(value) & 0xFFFF

    def set_u32(self, addr: int, value: int) -> None:
        value &= 0xFFFFFFFF
        self.regs[addr:addr + 2] = [value >> 16, value & 0xFFFF]

    def set_f32(self, addr: int, value: float) -> None:
        self.regs[addr:addr + 2] = f32_to_regs(value)


Check = Callable[[_Image], bool]


@dataclass(frozen=True)
class _Field:
    addr: int
    kind: str  # "u16", "u32", "f32"
    writable: bool = False
    check: Check | None = None  # is the candidate image valid for this field?

    @property
    def size(self) -> int:
        return 1 if self.kind == "u16" else 2


def _finite_in(addr: int, lo: float, hi: float, *, lo_open: bool = False,
               hi_open: bool = False) -> Check:
    def check(img: _Image) -> bool:
        x = img.f32(addr)
        return (math.isfinite(x) and (lo < x if lo_open else lo <= x)
                and (x < hi if hi_open else x <= hi))
    return check


def _axis_fields(axis: AxisId, spec: AxisSpec) -> list[_Field]:
    b = AXIS_BASE[axis]

    def at(off: AxisReg) -> int:
        return b + off

    def target_ok(img: _Image) -> bool:
        x = img.f32(at(AxisReg.TARGET_POS))
        if spec.continuous:
            return math.isfinite(x) and 0.0 <= x < 360.0
        return math.isfinite(x) and img.f32(at(AxisReg.SOFT_MIN)) <= x <= img.f32(
            at(AxisReg.SOFT_MAX))

    max_dir = Direction.NEGATIVE if spec.continuous else Direction.SHORTEST
    fields = [
        _Field(at(AxisReg.CONTROL), "u16", True,
               lambda img: img.u16(at(AxisReg.CONTROL)) in (0, *map(int, AxisControl))),
        _Field(at(AxisReg.MODE), "u16", True, lambda img: img.u16(at(AxisReg.MODE)) <= max(Mode)),
        _Field(at(AxisReg.DIRECTION), "u16", True,
               lambda img: img.u16(at(AxisReg.DIRECTION)) <= max_dir),
        _Field(at(AxisReg.CMD_SEQ), "u16", True),
        *(_Field(at(r), "u16") for r in (AxisReg.CMD_ACK, AxisReg.REJECT_REASON, AxisReg.STATUS,
                                         AxisReg.FAULT_CODE, AxisReg.ACTIVE_MODE)),
        _Field(at(AxisReg.TARGET_POS), "f32", True, target_ok),
        _Field(at(AxisReg.REL_DIST), "f32", True,
               _finite_in(at(AxisReg.REL_DIST), -spec.max_relative_deg, spec.max_relative_deg)),
        _Field(at(AxisReg.TARGET_RATE), "f32", True,
               _finite_in(at(AxisReg.TARGET_RATE), -spec.max_rate_deg_s, spec.max_rate_deg_s)),
        _Field(at(AxisReg.RATE_LIMIT), "f32", True,
               _finite_in(at(AxisReg.RATE_LIMIT), 0.0, spec.max_rate_deg_s, lo_open=True)),
        _Field(at(AxisReg.ACCEL_LIMIT), "f32", True,
               _finite_in(at(AxisReg.ACCEL_LIMIT), 0.0, spec.max_accel_deg_s2, lo_open=True)),
        *(_Field(at(r), "f32") for r in (AxisReg.ACT_POS, AxisReg.ACT_RATE, AxisReg.FOLLOW_ERR,
                                         AxisReg.MAX_RATE, AxisReg.MAX_ACCEL)),
    ]
    if spec.soft_range_deg is not None:
        lo, hi = spec.soft_range_deg

        def limits_ok(img: _Image) -> bool:
            a, z = img.f32(at(AxisReg.SOFT_MIN)), img.f32(at(AxisReg.SOFT_MAX))
            return math.isfinite(a) and math.isfinite(z) and lo <= a < z <= hi

        fields += [_Field(at(AxisReg.SOFT_MIN), "f32", True, limits_ok),
                   _Field(at(AxisReg.SOFT_MAX), "f32", True, limits_ok)]
    return fields


def _field_table(motion: MotionModel) -> dict[int, _Field]:
    """Every mapped field by start address; addresses not covered are reserved (read 0)."""
    lo, hi = WATCHDOG_RANGE_MS
    fields = [
        *(_Field(r, "u16") for r in (SysReg.MAP_VERSION, SysReg.SYS_STATUS, SysReg.FAULT_CODE,
                                     SysReg.FAULT_AXIS, SysReg.HEARTBEAT)),
        _Field(SysReg.UPTIME_MS, "u32"),
        _Field(SysReg.SYS_CONTROL, "u16", True,
               lambda img: img.u16(SysReg.SYS_CONTROL) & ~_SYS_CONTROL_BITS == 0),
        _Field(SysReg.WATCHDOG_MS, "u16", True,
               lambda img: img.u16(SysReg.WATCHDOG_MS) in range(lo, hi + 1)
               or img.u16(SysReg.WATCHDOG_MS) == 0),
        _Field(SysReg.KEEPALIVE, "u16", True),
    ]
    for axis in AxisId:
        fields += _axis_fields(axis, motion.spec(axis))
    return {f.addr: f for f in fields}


def _simdata(fields: dict[int, _Field]) -> list[SimData]:
    """pymodbus blocks: read-only fields and reserved words are flagged read-only."""
    kinds = {"u16": DataType.UINT16, "u32": DataType.UINT32, "f32": DataType.FLOAT32}
    out: list[SimData] = []
    addr = 0
    while addr < MAP_SIZE:
        f = fields.get(addr)
        if f is not None:
            out.append(SimData(addr, values=0.0 if f.kind == "f32" else 0,
                               datatype=kinds[f.kind], readonly=not f.writable))
            addr += f.size
            continue
        end = addr
        while end < MAP_SIZE and end not in fields:
            end += 1
        out.append(SimData(addr, count=end - addr, values=0, datatype=DataType.REGISTERS,
                           readonly=True))
        addr = end
    return out


# --- a null-modem cable made of two ptys ---------------------------------------------------


class _PtyBridge:
    """Two pty pairs joined master to master: two real serial device paths.

    The simulator's serial server opens ``device_path``; the host opens ``host_path``.  We hold
    both slave ends open so the masters never see EIO while a side is closed.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        (self._ma, self._sa), (self._mb, self._sb) = os.openpty(), os.openpty()
        for fd in (self._sa, self._sb):
            tty.setraw(fd)
        for fd in (self._ma, self._mb):
            os.set_blocking(fd, False)
        self.device_path, self.host_path = os.ttyname(self._sa), os.ttyname(self._sb)
        loop.add_reader(self._ma, self._copy, self._ma, self._mb)
        loop.add_reader(self._mb, self._copy, self._mb, self._ma)

    @staticmethod
    def _copy(src: int, dst: int) -> None:
        try:
            data = os.read(src, 4096)
            os.write(dst, data)
        except OSError:
            pass  # nothing to read, or the far side's buffer is full: bytes lost, as on a line

    def close(self) -> None:
        for fd in (self._ma, self._mb):
            self._loop.remove_reader(fd)
        for fd in (self._ma, self._sa, self._mb, self._sb):
            with contextlib.suppress(OSError):
                os.close(fd)


# --- the simulator -------------------------------------------------------------------------


class TurntableSimulator:
    """A dual-axis turntable on Modbus, driven by a ``MotionModel`` in simulated time.

    The ``start_*`` coroutines must run in the event loop that will serve it; ``inject`` and
    ``clear`` belong to that loop's thread too.  ``refresh_s`` is the wall period of the
    background task that advances the model and refreshes the image between requests (every
    request refreshes it anyway).
    """

    def __init__(self, clock: SimClock, motion: MotionModel | None = None,
                 device_id: int = DEVICE_ID, refresh_s: float = 0.01) -> None:
        self.clock = clock
        self.motion = motion if motion is not None else MotionModel(clock)
        self.device_id = device_id
        self.refresh_s = refresh_s
        self._fields = _field_table(self.motion)
        self._img = self._power_on_image()
        self._ack = dict.fromkeys(AxisId, 0)
        self._reject = dict.fromkeys(AxisId, Reject.NONE)
        self._servers: list[ModbusBaseServer] = []
        self._bridges: list[_PtyBridge] = []
        self._refresher: asyncio.Task[None] | None = None
        self._link_down = False
        self._expiry: dict[tuple[str, AxisId | None], float] = {}

    # --- lifecycle -----------------------------------------------------------------------

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Modbus TCP (MBAP framing); returns the bound port (``port=0``: ephemeral)."""
        return await self._start_tcp(host, port, FramerType.SOCKET)

    async def start_rtu_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """RTU frames (with CRC) over a TCP socket, like a serial-to-Ethernet converter."""
        return await self._start_tcp(host, port, FramerType.RTU)

    async def start_rtu_pty(self, baudrate: int = 19200) -> str:
        """RTU on a real serial device (a pty); returns the path the host should open."""
        bridge = _PtyBridge(asyncio.get_running_loop())
        server = ModbusSerialServer(self._device(), framer=FramerType.RTU,
                                    port=bridge.device_path, baudrate=baudrate,
                                    trace_pdu=functools.partial(self._trace_pdu, rtu=True))
        try:
            await server.serve_forever(background=True)
        except Exception:
            bridge.close()
            raise
        self._bridges.append(bridge)
        self._register(server)
        return bridge.host_path

    async def stop(self) -> None:
        if self._refresher is not None:
            self._refresher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._refresher
            self._refresher = None
        for server in self._servers:
            await server.shutdown()
        self._servers.clear()
        for bridge in self._bridges:
            bridge.close()
        self._bridges.clear()

    async def __aenter__(self) -> TurntableSimulator:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _start_tcp(self, host: str, port: int, framer: FramerType) -> int:
        server = ModbusTcpServer(self._device(), framer=framer, address=(host, port),
                                 trace_pdu=functools.partial(
                                     self._trace_pdu, rtu=framer is FramerType.RTU))
        await server.serve_forever(background=True)
        self._register(server)
        return server.transport.sockets[0].getsockname()[1]  # type: ignore[union-attr]

    def _register(self, server: ModbusBaseServer) -> None:
        self._servers.append(server)
        if self._refresher is None:
            self._refresher = asyncio.create_task(self._refresh_loop(), name="turntable refresh")

    def _device(self) -> SimDevice:
        return SimDevice(id=self.device_id, simdata=_simdata(self._fields), action=self._action)

    async def _refresh_loop(self) -> None:
        while True:
            self._expire()
            self._refresh()
            await asyncio.sleep(self.refresh_s)

    # --- fault injection -----------------------------------------------------------------

    def inject(self, fault: str, axis: AxisId | int | str | None = None,
               duration_s: float | None = None) -> None:
        """Start a fault; ``duration_s`` (simulated) clears it at the first cycle after.

        ``link_drop``: requests are swallowed unanswered (a pulled cable: writes do not
        arrive, so the watchdog sees no keep-alive).  ``stall`` / ``following_error``
        (``axis`` needed): the axis stops / lags at half speed until it trips.  ``estop``:
        the button is pressed.  ``interlock``: the door opens.  ``local``: the panel's
        local/remote switch goes to local.  Call from the simulator's event-loop thread.
        """
        ax = self._axis_arg(fault, axis)
        if fault == "link_drop":
            self._link_down = True
        elif fault in ("stall", "following_error"):
            assert ax is not None
            self.motion.inject_degrade(ax, Degrade(fault))
        elif fault == "estop":
            self.motion.press_estop()
        elif fault == "interlock":
            self.motion.set_interlock(True)
        else:
            self.motion.set_remote(False)
        self._expiry.pop((fault, ax), None)
        if duration_s is not None:
            self._expiry[(fault, ax)] = self.clock.now() + duration_s

    def clear(self, fault: str, axis: AxisId | int | str | None = None) -> None:
        """End a fault (the e-stop latch still needs an e-stop reset; axis faults a reset)."""
        ax = self._axis_arg(fault, axis)
        self._expiry.pop((fault, ax), None)
        if fault == "link_drop":
            self._link_down = False
        elif fault in ("stall", "following_error"):
            assert ax is not None
            self.motion.inject_degrade(ax, None)
        elif fault == "estop":
            self.motion.release_estop()
        elif fault == "interlock":
            self.motion.set_interlock(False)
        else:
            self.motion.set_remote(True)

    @property
    def link_down(self) -> bool:
        return self._link_down

    @staticmethod
    def _axis_arg(fault: str, axis: AxisId | int | str | None) -> AxisId | None:
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {FAULTS}")
        if fault not in ("stall", "following_error"):
            return None
        if axis is None:
            raise ValueError(f"{fault} needs an axis")
        return AxisId(axis) if isinstance(axis, int) else AxisId[axis.upper()]

    def _expire(self) -> None:
        now = self.clock.now()
        for (fault, ax), t_end in list(self._expiry.items()):
            if now >= t_end:
                self.clear(fault, ax)

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU, *, rtu: bool = False) -> ModbusPDU | None:
        """Swallow requests while the link is down, and (RTU) those for other devices."""
        if sending:
            return pdu
        self._expire()
        if self._link_down or (rtu and pdu.dev_id != self.device_id):
            return None
        return pdu

    # --- the action hook -----------------------------------------------------------------

    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      registers: list[int], set_values: list[int] | list[bool] | None
                      ) -> ExcCodes | None:
        """Called by pymodbus before every read and write of this device."""
        if function_code not in _FUNCTION_CODES:
            return ExcCodes.ILLEGAL_FUNCTION
        self._expire()
        self._refresh()
        if set_values is not None:
            values = [int(v) for v in set_values]
            exc = self._write(address, values)
            if exc is not None:
                return exc
            set_values[:] = values  # pulse registers are stored as 0
            self._refresh()
        registers[:MAP_SIZE] = self._img.regs  # the block starts at address 0
        return None

    def _write(self, address: int, values: list[int]) -> ExcCodes | None:
        """Validate a whole write against the candidate image, then apply it."""
        end = address + len(values)
        cand = self._img.copy()
        cand.regs[address:end] = values
        for start in range(address - 1, end):
            f = self._fields.get(start)
            if f is None or start + f.size <= address:
                continue
            if start < address or start + f.size > end or not f.writable:
                return ExcCodes.ILLEGAL_ADDRESS  # half a float, or read-only
            if f.check is not None and not f.check(cand):
                return ExcCodes.ILLEGAL_VALUE
        self._apply(cand, range(address, end))
        values[:] = self._img.regs[address:end]
        return None

    def _apply(self, cand: _Image, written: range) -> None:
        old, self._img = self._img, cand
        m = self.motion
        inner = AXIS_BASE[AxisId.INNER]
        if inner + AxisReg.SOFT_MIN in written or inner + AxisReg.SOFT_MAX in written:
            m.set_soft_limits(cand.f32(inner + AxisReg.SOFT_MIN),
                              cand.f32(inner + AxisReg.SOFT_MAX))
        if SysReg.WATCHDOG_MS in written:
            m.set_watchdog(cand.u16(SysReg.WATCHDOG_MS))
        if SysReg.SYS_CONTROL in written:
            bits = SysControl(cand.u16(SysReg.SYS_CONTROL))
            cand.set_u16(SysReg.SYS_CONTROL, 0)
            if SysControl.ALL_STOP in bits:
                m.all_stop()
            if SysControl.ESTOP_RESET in bits:
                m.estop_reset()
            if SysControl.FAULT_RESET in bits:
                m.fault_reset()
        for axis, base in AXIS_BASE.items():
            if base + AxisReg.CONTROL in written and cand.u16(base + AxisReg.CONTROL):
                bits = AxisControl(cand.u16(base + AxisReg.CONTROL))
                cand.set_u16(base + AxisReg.CONTROL, 0)
                if bits == AxisControl.ENABLE:
                    self._reject[axis] = m.enable(axis)
                else:
                    (m.disable if bits == AxisControl.DISABLE else m.stop)(axis)
                    self._reject[axis] = Reject.NONE
        if SysReg.KEEPALIVE in written:
            m.keepalive()
        for axis, base in AXIS_BASE.items():
            seq = cand.u16(base + AxisReg.CMD_SEQ)
            if base + AxisReg.CMD_SEQ in written and seq != old.u16(base + AxisReg.CMD_SEQ):
                reason = m.command(axis, self._command(cand, base))
                self._reject[axis] = reason
                if reason is Reject.NONE:
                    self._ack[axis] = seq

    @staticmethod
    def _command(img: _Image, base: int) -> Command:
        return Command(mode=Mode(img.u16(base + AxisReg.MODE)),
                       target_deg=img.f32(base + AxisReg.TARGET_POS),
                       distance_deg=img.f32(base + AxisReg.REL_DIST),
                       rate_deg_s=img.f32(base + AxisReg.TARGET_RATE),
                       rate_limit_deg_s=img.f32(base + AxisReg.RATE_LIMIT),
                       accel_limit_deg_s2=img.f32(base + AxisReg.ACCEL_LIMIT),
                       direction=Direction(img.u16(base + AxisReg.DIRECTION)))

    # --- model → image -------------------------------------------------------------------

    def _power_on_image(self) -> _Image:
        img = _Image()
        img.set_u16(SysReg.MAP_VERSION, MAP_VERSION)
        for axis, base in AXIS_BASE.items():
            spec = self.motion.spec(axis)
            img.set_f32(base + AxisReg.RATE_LIMIT, spec.default_rate_limit_deg_s)
            img.set_f32(base + AxisReg.ACCEL_LIMIT, spec.default_accel_limit_deg_s2)
            img.set_f32(base + AxisReg.MAX_RATE, spec.max_rate_deg_s)
            img.set_f32(base + AxisReg.MAX_ACCEL, spec.max_accel_deg_s2)
        return img

    def _refresh(self) -> None:
        """Copy the model's present state into the read-only registers."""
        s = self.motion.snapshot()
        img = self._img
        axes = {AxisId.OUTER: s.outer, AxisId.INNER: s.inner}
        flags = SysStatus(0)
        for cond, bit in ((s.ready, SysStatus.READY),
                          (s.outer.enabled and s.inner.enabled, SysStatus.ENABLED),
                          (any(a.fault for a in axes.values()), SysStatus.FAULT),
                          (s.estop_active, SysStatus.ESTOP_OPEN),
                          (s.interlock_open, SysStatus.INTERLOCK_OPEN),
                          (s.remote, SysStatus.REMOTE),
                          (s.watchdog_tripped, SysStatus.WATCHDOG_TRIPPED),
                          (s.outer.homed and s.inner.homed, SysStatus.ALL_HOMED),
                          (s.estop_pressed, SysStatus.ESTOP_PRESSED),
                          (s.outer.moving or s.inner.moving, SysStatus.MOVING)):
            if cond:
                flags |= bit
        img.set_u16(SysReg.SYS_STATUS, flags)
        img.set_u16(SysReg.FAULT_CODE, s.first_fault)
        img.set_u16(SysReg.FAULT_AXIS, s.first_fault_axis or 0)
        ms = math.floor(s.t * 1000.0)
        img.set_u16(SysReg.HEARTBEAT, ms // 10)
        img.set_u32(SysReg.UPTIME_MS, ms)
        img.set_u16(SysReg.WATCHDOG_MS, self.motion.watchdog_timeout_ms)
        for axis, a in axes.items():
            self._refresh_axis(axis, a)
        lo, hi = self.motion.soft_limits
        inner = AXIS_BASE[AxisId.INNER]
        img.set_f32(inner + AxisReg.SOFT_MIN, lo)
        img.set_f32(inner + AxisReg.SOFT_MAX, hi)

    def _refresh_axis(self, axis: AxisId, a: AxisState) -> None:
        img, base = self._img, AXIS_BASE[axis]
        flags = AxisStatus(0)
        for cond, bit in ((a.enabled, AxisStatus.ENABLED), (a.moving, AxisStatus.MOVING),
                          (a.in_position, AxisStatus.IN_POSITION),
                          (a.at_rate, AxisStatus.AT_RATE), (a.homed, AxisStatus.HOMED),
                          (a.at_min_limit or a.at_max_limit, AxisStatus.AT_LIMIT),
                          (bool(a.fault), AxisStatus.FAULT),
                          (self._reject[axis] is not Reject.NONE, AxisStatus.REJECTED),
                          (a.at_min_limit, AxisStatus.AT_MIN_LIMIT),
                          (a.at_max_limit, AxisStatus.AT_MAX_LIMIT),
                          (a.homing, AxisStatus.HOMING)):
            if cond:
                flags |= bit
        img.set_u16(base + AxisReg.CMD_ACK, self._ack[axis])
        img.set_u16(base + AxisReg.REJECT_REASON, self._reject[axis])
        img.set_u16(base + AxisReg.STATUS, flags)
        img.set_u16(base + AxisReg.FAULT_CODE, a.fault)
        img.set_u16(base + AxisReg.ACTIVE_MODE, a.mode)
        pos = a.position_deg
        if self.motion.spec(axis).continuous and regs_to_f32(*f32_to_regs(pos)) >= 360.0:
            pos = 0.0  # float32 rounding must not show 360
        img.set_f32(base + AxisReg.ACT_POS, pos)
        img.set_f32(base + AxisReg.ACT_RATE, a.rate_deg_s)
        img.set_f32(base + AxisReg.FOLLOW_ERR, a.following_error_deg)
