"""The simulated turntable as a real Modbus peer (pymodbus 3.16 SimDevice server).

The register map is ``docs/turntable-modbus.md``; where each register lives and how it is
encoded (address, type, word order, scale, bit and code values) comes from the driver's map
file (``drivers/register_map.py`` loading ``drivers/maps/magbench-v1.toml``), so a change to
the map reaches the driver and the simulator alike.  What the registers *do* (which are
writable, the value checks, the motion) is this module's.  The simulator owns one image;
every pymodbus server it starts (TCP, RTU over TCP, RTU on a pty) mirrors that image into its
own block through the ``action`` hook, which runs before every read and write.  So several
transports can serve one device at once, every read shows the motion model at the moment of
the request, and a write is validated and applied (or refused with a Modbus exception) before
pymodbus stores it.  Data flows one way: motion model → image → servers; writes go back only
as model calls.

Servers are built directly (``ModbusTcpServer`` / ``ModbusSerialServer``, not the
``StartAsync*`` singletons), so a test process can run many simulators.

Each connection is served by ``_Connection``, our subclass of pymodbus's request handler: it
splits the byte stream into frames itself and answers every request in order, because
pymodbus 3.16.1 answers one request per received chunk and drops the rest (pipelined MBAP
requests, docs/turntable-modbus.md).  It also applies the Modbus application protocol's
exception rules (v1.1b3) before a request reaches the registers, and answers FC 17 and
FC 43/14 with this device's identity, which comes from the register map like ``MAP_VERSION``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import struct
import tty
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerRTU, FramerType
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.server import ModbusBaseServer, ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.register_map import MAX_READ_REGISTERS, AxisMap, Field, RegisterMap, load_map
from sim_drivers.clock import SimClock, device_ticks
from sim_drivers.motion import (
    AxisId,
    AxisSpec,
    AxisState,
    Command,
    Degrade,
    Direction,
    Fault,
    Mode,
    MotionModel,
    Reject,
)

FAULTS = ("link_drop", "stall", "following_error", "estop", "interlock", "local")
VENDOR_NAME = "magbench"  # FC 43 VendorName: who makes this device; the rest is the map's
_log = logging.getLogger(__name__)
_DATATYPES = {"u16": DataType.UINT16, "i16": DataType.INT16, "u32": DataType.UINT32,
              "i32": DataType.INT32, "f32": DataType.FLOAT32}
# Registers a host may write; every other mapped register is read-only.
_SYSTEM_WRITABLE = {"sys_control", "watchdog_ms", "keepalive"}
_AXIS_WRITABLE = {"control", "mode", "direction", "target_pos", "rel_dist", "target_rate",
                  "rate_limit", "accel_limit", "cmd_seq", "soft_min", "soft_max"}


# --- the register image ------------------------------------------------------------------


class _Image:
    """The device's holding registers, read and written through the map's fields."""

    def __init__(self, regs: list[int]) -> None:
        self.regs = regs

    def copy(self) -> _Image:
        return _Image(list(self.regs))

    def get(self, f: Field) -> float | int:
        """The value in the map's unit (raw × scale)."""
        return f.decode(self.regs[f.addr:f.addr + f.size])

    def set(self, f: Field, value: float) -> None:
        """Store a value given in the map's unit; ValueError if the field cannot hold it."""
        self.regs[f.addr:f.addr + f.size] = f.encode(value)

    def set_raw(self, f: Field, raw: int) -> None:
        """Store an integer (a code, bits or a counter) modulo the field's width, as it wraps."""
        bits = 16 * f.size
        raw &= (1 << bits) - 1
        if f.type.startswith("i") and raw >> (bits - 1):
            raw -= 1 << bits
        self.regs[f.addr:f.addr + f.size] = f.pack(raw)


Check = Callable[[_Image], bool]


@dataclass(frozen=True)
class _Served:
    """A map field as this device serves it: may a host write it, and what must hold then."""

    field: Field
    writable: bool = False
    check: Check | None = None  # is the candidate image valid for this field?

    @property
    def addr(self) -> int:
        return self.field.addr

    @property
    def size(self) -> int:
        return self.field.size


def _finite_in(f: Field, lo: float, hi: float, *, lo_open: bool = False,
               hi_open: bool = False) -> Check:
    def check(img: _Image) -> bool:
        x = img.get(f)
        return (math.isfinite(x) and (lo < x if lo_open else lo <= x)
                and (x < hi if hi_open else x <= hi))
    return check


def _value_in(f: Field, allowed: set[int]) -> Check:
    return lambda img: img.get(f) in allowed


def _axis_fields(rmap: RegisterMap, am: AxisMap, spec: AxisSpec) -> list[_Served]:
    f = am.fields

    def target_ok(img: _Image) -> bool:
        x = img.get(f["target_pos"])
        if spec.continuous:
            return math.isfinite(x) and 0.0 <= x < 360.0
        return math.isfinite(x) and img.get(f["soft_min"]) <= x <= img.get(f["soft_max"])

    def limits_ok(img: _Image) -> bool:
        lo, hi = spec.soft_range_deg or (math.nan, math.nan)
        a, z = img.get(f["soft_min"]), img.get(f["soft_max"])
        return math.isfinite(a) and math.isfinite(z) and lo <= a < z <= hi

    directions = (set(rmap.directions.values()) if spec.continuous
                  else {rmap.directions["shortest"]})
    checks: dict[str, Check] = {
        "control": _value_in(f["control"], {0, *rmap.axis_control.values()}),
        "mode": _value_in(f["mode"], set(rmap.modes.values())),
        "direction": _value_in(f["direction"], directions),
        "target_pos": target_ok,
        "rel_dist": _finite_in(f["rel_dist"], -spec.max_relative_deg, spec.max_relative_deg),
        "target_rate": _finite_in(f["target_rate"], -spec.max_rate_deg_s,
                                  spec.max_rate_deg_s),
        "rate_limit": _finite_in(f["rate_limit"], 0.0, spec.max_rate_deg_s, lo_open=True),
        "accel_limit": _finite_in(f["accel_limit"], 0.0, spec.max_accel_deg_s2,
                                  lo_open=True),
        "soft_min": limits_ok,
        "soft_max": limits_ok,
    }
    return [_Served(field, name in _AXIS_WRITABLE, checks.get(name))
            for name, field in f.items()]


def _field_table(rmap: RegisterMap, axes: dict[AxisId, AxisMap],
                 motion: MotionModel) -> dict[int, _Served]:
    """Every mapped field by start address; addresses not covered are reserved (read 0)."""
    lo, hi = rmap.watchdog_range_ms
    sys_control, watchdog = rmap.system["sys_control"], rmap.system["watchdog_ms"]
    control_bits = sum(rmap.system_control.values())  # distinct bits: the loader checks
    checks: dict[str, Check] = {
        "sys_control": lambda img: int(img.get(sys_control)) & ~control_bits == 0,
        "watchdog_ms": lambda img: img.get(watchdog) == 0 or lo <= img.get(watchdog) <= hi,
    }
    fields = [_Served(field, name in _SYSTEM_WRITABLE, checks.get(name))
              for name, field in rmap.system.items()]
    for axis, am in axes.items():
        fields += _axis_fields(rmap, am, motion.spec(axis))
    return {f.addr: f for f in fields}


def _simdata(fields: dict[int, _Served], size: int) -> list[SimData]:
    """pymodbus blocks: read-only fields and reserved words are flagged read-only."""
    out: list[SimData] = []
    addr = 0
    while addr < size:
        f = fields.get(addr)
        if f is not None:
            out.append(SimData(addr, values=0.0 if f.field.type == "f32" else 0,
                               datatype=_DATATYPES[f.field.type], readonly=not f.writable))
            addr += f.size
            continue
        end = addr
        while end < size and end not in fields:
            end += 1
        out.append(SimData(addr, count=end - addr, values=0, datatype=DataType.REGISTERS,
                           readonly=True))
        addr = end
    return out


def _axes_of(rmap: RegisterMap, motion: MotionModel) -> dict[AxisId, AxisMap]:
    """The map's axis blocks by the motion model's axis ids; the two must agree on travel."""
    axes = {AxisId[axis.value.upper()]: am for axis, am in rmap.axes.items()}
    for axis, am in axes.items():
        spec = motion.spec(axis)
        soft = am.has("soft_min") and am.has("soft_max")
        if am.continuous != spec.continuous or soft != (spec.soft_range_deg is not None):
            raise ValueError(f"register map {rmap.path.name}: the {spec.name} axis block "
                             f"(continuous = {am.continuous}, soft limits: {soft}) does not "
                             f"fit the motion model (continuous = {spec.continuous}, soft "
                             f"range {spec.soft_range_deg})")
    return axes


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


# --- the Modbus application layer ----------------------------------------------------------
#
# Function codes and limits are the Modbus Application Protocol Specification v1.1b3's.

_READ_HOLDING, _WRITE_SINGLE, _WRITE_MULTIPLE, _REPORT_SERVER_ID = 0x03, 0x06, 0x10, 0x11
_MASK_WRITE, _READ_WRITE, _MEI, _MEI_DEVICE_ID = 0x16, 0x17, 0x2B, 0x0E
_REGISTER_FUNCTIONS = {_READ_HOLDING, _WRITE_SINGLE, _WRITE_MULTIPLE, _MASK_WRITE, _READ_WRITE}
_SUPPORTED_FUNCTIONS = _REGISTER_FUNCTIONS | {_REPORT_SERVER_ID, _MEI}  # anything else: 01
_MAX_WRITE_REGISTERS, _MAX_READ_WRITE_REGISTERS = 123, 121  # FC 16, FC 23's write part
_CONFORMITY = 0x81  # basic identification objects, stream and individual access
_RUN_ON = 0xFF  # FC 17 run indicator status: on
_MAX_PDU = 253
# asyncio reads at most 256 KiB at a time; pymodbus drops a chunk above max_buffer_size
_CHUNK_LIMIT = 1 << 20


def _u16(pdu: bytes, at: int) -> int:
    return int.from_bytes(pdu[at:at + 2], "big")


def _request_error(pdu: bytes, size: int) -> ExcCodes | None:
    """The exception a request earns before any register is touched, or None to serve it.

    In the specification's order: function (01), then the request's structure and
    quantities (03), then the address range (02, ``size`` registers from 0).  Whether a
    register may be written, and the value checks, come later (``_write``).
    """
    fc, n = pdu[0], len(pdu)
    if fc not in _SUPPORTED_FUNCTIONS or (fc == _MEI and n >= 2 and pdu[1] != _MEI_DEVICE_ID):
        return ExcCodes.ILLEGAL_FUNCTION
    spans: list[tuple[int, int]] = []  # (address, quantity) the request touches
    if fc == _READ_HOLDING:
        ok = n == 5 and 1 <= _u16(pdu, 3) <= MAX_READ_REGISTERS
        spans = [(_u16(pdu, 1), _u16(pdu, 3))]
    elif fc == _WRITE_SINGLE:
        ok, spans = n == 5, [(_u16(pdu, 1), 1)]
    elif fc == _WRITE_MULTIPLE:
        qty = _u16(pdu, 3)
        ok = n >= 6 and 1 <= qty <= _MAX_WRITE_REGISTERS and pdu[5] == 2 * qty == n - 6
        spans = [(_u16(pdu, 1), qty)]
    elif fc == _MASK_WRITE:
        ok, spans = n == 7, [(_u16(pdu, 1), 1)]
    elif fc == _READ_WRITE:
        rq, wq = _u16(pdu, 3), _u16(pdu, 7)
        ok = (n >= 10 and 1 <= rq <= MAX_READ_REGISTERS and 1 <= wq <= _MAX_READ_WRITE_REGISTERS
              and pdu[9] == 2 * wq == n - 10)
        spans = [(_u16(pdu, 1), rq), (_u16(pdu, 5), wq)]  # both, before the write is done
    elif fc == _REPORT_SERVER_ID:
        ok = n == 1
    else:  # MEI type 14, read device identification
        ok = n == 4 and 1 <= pdu[2] <= 4
    if not ok:
        return ExcCodes.ILLEGAL_VALUE
    if any(addr + qty > size for addr, qty in spans):
        return ExcCodes.ILLEGAL_ADDRESS
    return None


def _identity_objects(rmap: RegisterMap) -> dict[int, bytes]:
    """FC 43/14 basic objects: VendorName, ProductCode (the map's name), MajorMinorRevision
    (the map's version, which ``MAP_VERSION`` reads), so the identity follows the map."""
    return {0x00: VENDOR_NAME.encode(), 0x01: rmap.name.encode(),
            0x02: str(rmap.version).encode()}


class _Reply(ModbusPDU):
    """A response whose data bytes we build (the identity functions), sent by pymodbus."""

    def __init__(self, function_code: int, data: bytes) -> None:
        super().__init__()
        self.function_code = function_code
        self.data = data

    def encode(self) -> bytes:
        return self.data


class _BadHeader(Exception):
    """An MBAP length no Modbus peer sends: the stream cannot be split into frames any more."""


# (used, device id, transaction id, PDU): used 0 = wait for more; PDU None = skip those bytes
_Split = tuple[int, int, int, bytes | None]


def _split_mbap(buf: memoryview) -> _Split:
    """The first Modbus TCP frame in ``buf``; a protocol id other than 0 is skipped."""
    if len(buf) < 7:
        return 0, 0, 0, None
    tid, protocol, length, unit = struct.unpack_from(">HHHB", buf)
    if not 2 <= length <= _MAX_PDU + 1:
        raise _BadHeader(f"MBAP length {length}")
    end = 6 + length
    if len(buf) < end:
        return 0, 0, 0, None
    return end, unit, tid, bytes(buf[7:end]) if protocol == 0 else None


# RTU request sizes (address to CRC) by function code, or where the byte count is
_RTU_SIZE = {1: 8, 2: 8, 3: 8, 4: 8, 5: 8, 6: 8, 7: 4, 8: 8, 11: 4, 12: 4, 17: 4, 22: 10,
             24: 6, 43: 7}
_RTU_COUNT_AT = {15: 6, 16: 6, 20: 2, 21: 2, 23: 10}
_RTU_MAX = 256


def _rtu_size(buf: memoryview) -> int | None:
    """The request size the function code implies (0: need more bytes; None: it does not)."""
    fc = buf[1]
    if fc in _RTU_SIZE:
        return _RTU_SIZE[fc]
    if (at := _RTU_COUNT_AT.get(fc)) is not None:
        return at + 1 + buf[at] + 2 if len(buf) > at else 0
    return None


def _crc_ok(frame: memoryview) -> bool:
    return FramerRTU.check_CRC(bytes(frame[:-2]), int.from_bytes(frame[-2:], "big"))


def _split_rtu(buf: memoryview) -> _Split:
    """The first RTU request in ``buf``, hunting past noise.

    RTU has no length field: the function code gives the size, and for a code the device
    does not know, the shortest prefix with a good CRC is the frame (so it can be answered
    01).  A frame that does not check is noise: skip a byte.  While the first frame is
    incomplete, a complete known frame further on means the bytes before it were noise.
    """
    n = len(buf)
    if n < 4:
        return 0, 0, 0, None
    size = _rtu_size(buf)
    if size is None:
        size = next((k for k in range(4, min(n, _RTU_MAX) + 1) if _crc_ok(buf[:k])), 0)
    if size > _RTU_MAX:
        return 1, 0, 0, None
    if size and size <= n:
        return (size, buf[0], 0, bytes(buf[1:size - 2])) if _crc_ok(buf[:size]) else (
            1, 0, 0, None)
    for skip in range(1, n - 3):
        s = _rtu_size(buf[skip:])
        if s and skip + s <= n and _crc_ok(buf[skip:skip + s]):
            return skip, 0, 0, None
    return (1, 0, 0, None) if n >= _RTU_MAX else (0, 0, 0, None)


_Request = tuple[int, int, bytes, tuple[str, int] | None]  # device id, tid, PDU, address


class _Connection(ServerRequestHandler):
    """One client connection (or the serial line): every request answered, in order.

    pymodbus 3.16.1's handler decodes one frame per received chunk, keeps one request in a
    single slot, and its transport empties the receive buffer whenever a reply is sent, so
    requests that arrive together are lost.  Here ``callback_data`` takes every byte into
    our own buffer, splits it into frames, and one task answers them first come first
    served.  pymodbus still decodes the register requests, runs them against the SimDevice
    (our ``_action``) and frames the replies.
    """

    def __init__(self, server: _TcpServer | _SerialServer) -> None:
        super().__init__(server, server.trace_packet, server.trace_pdu, server.trace_connect)
        self.max_buffer_size = _CHUNK_LIMIT
        self._sim, self._rtu = server.sim, server.rtu
        self._rx = b""
        self._queue: deque[_Request] = deque()
        self._worker: asyncio.Task[None] | None = None
        self._hang_up = False

    def callback_data(self, data: bytes, addr: tuple[str, int] | None = None) -> int:
        """Queue every complete request; keep a partial one for the next chunk."""
        if self._hang_up:
            return len(data)
        self._rx += data
        view, pos = memoryview(self._rx), 0
        try:
            while True:
                used, dev_id, tid, pdu = (_split_rtu if self._rtu else _split_mbap)(view[pos:])
                if not used:
                    break
                pos += used
                if pdu is not None and self._sim._admits(dev_id, rtu=self._rtu):
                    self._queue.append((dev_id, tid, pdu, addr))
        except _BadHeader as exc:
            _log.warning("turntable: closing a Modbus TCP connection: %s", exc)
            self._hang_up, pos = True, len(self._rx)
        self._rx = self._rx[pos:]
        if (self._queue or self._hang_up) and (self._worker is None or self._worker.done()):
            self._worker = self.loop.create_task(self._serve())
        return len(data)  # all of it: pymodbus's own buffer stays empty

    async def _serve(self) -> None:
        """Answer the queue in arrival order: one task, so replies cannot overtake."""
        while self._queue:
            dev_id, tid, pdu, addr = self._queue.popleft()
            reply = await self._answer(dev_id, pdu)
            if reply is not None and self.transport:
                reply.dev_id, reply.transaction_id = dev_id, tid
                self.pdu_send(reply, addr)
        if self._hang_up and self.transport:
            self.transport.close()

    async def _answer(self, dev_id: int, pdu: bytes) -> ModbusPDU | None:
        """The reply to one request: our checks and identity first, then pymodbus's datastore."""
        sim, fc = self._sim, pdu[0]
        if dev_id != sim.device_id:  # TCP: RTU frames for other devices are not queued
            return ExceptionResponse(fc, ExcCodes.DEVICE_FAILURE)
        if (exc := _request_error(pdu, len(sim._img.regs))) is not None:
            return ExceptionResponse(fc, exc)
        if fc == _REPORT_SERVER_ID:
            return sim._report_server_id()
        if fc == _MEI:
            return sim._device_identification(pdu[2], pdu[3])
        request = self.server.decoder.decode(pdu)
        if request is None:  # not expected: _request_error checks what pymodbus's decode does
            return ExceptionResponse(fc, ExcCodes.ILLEGAL_VALUE)
        request.dev_id = dev_id
        try:
            return await request.datastore_update(self.server.context, dev_id)
        except Exception:
            _log.exception("turntable: request %s failed", pdu.hex())
            return ExceptionResponse(fc, ExcCodes.DEVICE_FAILURE)

    def callback_disconnected(self, exc: Exception | None) -> None:
        """Nobody is left to answer: drop what is queued."""
        super().callback_disconnected(exc)
        self._queue.clear()
        if self._worker is not None:
            self._worker.cancel()


class _TcpServer(ModbusTcpServer):
    """pymodbus's TCP server with our connection handler (MBAP, or RTU frames over TCP)."""

    def __init__(self, sim: TurntableSimulator, framer: FramerType,
                 address: tuple[str, int]) -> None:
        super().__init__(sim._device(), framer=framer, address=address)
        self.sim, self.rtu = sim, framer is FramerType.RTU

    def callback_new_connection(self) -> _Connection:
        return _Connection(self)


class _SerialServer(ModbusSerialServer):
    """pymodbus's serial server (RTU) with our connection handler."""

    def __init__(self, sim: TurntableSimulator, port: str, baudrate: int) -> None:
        super().__init__(sim._device(), framer=FramerType.RTU, port=port, baudrate=baudrate)
        self.sim, self.rtu = sim, True

    def callback_new_connection(self) -> _Connection:
        return _Connection(self)



# --- the simulator -------------------------------------------------------------------------


class TurntableSimulator:
    """A dual-axis turntable on Modbus, driven by a ``MotionModel`` in simulated time.

    The ``start_*`` coroutines must run in the event loop that will serve it; ``inject`` and
    ``clear`` belong to that loop's thread too.  ``refresh_s`` is the wall period of the
    background task that advances the model and refreshes the image between requests (every
    request refreshes it anyway).  ``register_map`` (default: the driver's
    ``drivers/maps/magbench-v1.toml``) places and encodes every register; ``device_id``
    defaults to the map's.
    """

    def __init__(self, clock: SimClock, motion: MotionModel | None = None,
                 device_id: int | None = None, refresh_s: float = 0.01,
                 register_map: RegisterMap | None = None) -> None:
        self.clock = clock
        self.motion = motion if motion is not None else MotionModel(clock)
        self.map = register_map if register_map is not None else load_map()
        self.device_id = self.map.device_id if device_id is None else device_id
        self.refresh_s = refresh_s
        self._axes = _axes_of(self.map, self.motion)
        self._fields = _field_table(self.map, self._axes, self.motion)
        self._codes = _Codes(self.map)
        self._identity = _identity_objects(self.map)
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
        server = _SerialServer(self, bridge.device_path, baudrate)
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
        server = _TcpServer(self, framer, (host, port))
        await server.serve_forever(background=True)
        self._register(server)
        return server.transport.sockets[0].getsockname()[1]  # type: ignore[union-attr]

    def _register(self, server: ModbusBaseServer) -> None:
        self._servers.append(server)
        if self._refresher is None:
            self._refresher = asyncio.create_task(self._refresh_loop(), name="turntable refresh")

    def _device(self) -> SimDevice:
        return SimDevice(id=self.device_id, simdata=_simdata(self._fields, len(self._img.regs)),
                         action=self._action)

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

    def _admits(self, dev_id: int, *, rtu: bool) -> bool:
        """Does a request arrive? Not while the link is down, nor (RTU) for other devices."""
        self._expire()
        return not (self._link_down or (rtu and dev_id != self.device_id))

    # --- identity (FC 17, FC 43/14) ------------------------------------------------------

    def _report_server_id(self) -> ModbusPDU:
        """Server ID (the device id), run indicator on, then "vendor product revision"."""
        text = b" ".join(self._identity.values())
        return _Reply(_REPORT_SERVER_ID,
                      bytes([2 + len(text), self.device_id, _RUN_ON]) + text)

    def _device_identification(self, code: int, object_id: int) -> ModbusPDU:
        """Basic objects: a stream from ``object_id`` (0 if unknown), or code 4 just that one.

        Regular and extended requests (codes 2, 3) get the basic objects: the device answers
        at its conformity level, as the specification says.
        """
        objects = self._identity
        if code == 4:
            if object_id not in objects:
                return ExceptionResponse(_MEI, ExcCodes.ILLEGAL_ADDRESS)
            chosen = {object_id: objects[object_id]}
        else:
            start = object_id if object_id in objects else 0
            chosen = {k: v for k, v in objects.items() if k >= start}
        data = bytes([_MEI_DEVICE_ID, code, _CONFORMITY, 0x00, 0x00, len(chosen)])
        for k, v in chosen.items():
            data += bytes([k, len(v)]) + v
        return _Reply(_MEI, data)

    # --- the action hook -----------------------------------------------------------------

    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      registers: list[int], set_values: list[int] | list[bool] | None
                      ) -> ExcCodes | None:
        """Called by pymodbus before every read and write of this device (holding registers:
        ``_request_error`` has let only those functions by)."""
        self._expire()
        self._refresh()
        if set_values is not None:
            values = [int(v) for v in set_values]
            exc = self._write(address, values)
            if exc is not None:
                return exc
            set_values[:] = values  # pulse registers are stored as 0
            self._refresh()
        registers[:len(self._img.regs)] = self._img.regs  # the block starts at address 0
        return None

    def _write(self, address: int, values: list[int]) -> ExcCodes | None:
        """Validate a whole write against the candidate image, then apply it.

        Every address first (02), then every value (03), in the specification's order.
        """
        end = address + len(values)
        cand = self._img.copy()
        cand.regs[address:end] = values
        touched = [f for start in range(address - 1, end)
                   if (f := self._fields.get(start)) is not None and start + f.size > address]
        for f in touched:
            if f.addr < address or f.addr + f.size > end or not f.writable:
                return ExcCodes.ILLEGAL_ADDRESS  # half a float, or read-only
        for f in touched:
            if f.check is not None and not f.check(cand):
                return ExcCodes.ILLEGAL_VALUE
        self._apply(cand, range(address, end))
        values[:] = self._img.regs[address:end]
        return None

    def _apply(self, cand: _Image, written: range) -> None:
        old, self._img = self._img, cand
        m, sys_regs, codes = self.motion, self.map.system, self._codes

        def hit(f: Field) -> bool:
            return f.addr in written  # a write covers whole fields

        inner = self._axes[AxisId.INNER]
        if inner.has("soft_min") and (hit(inner["soft_min"]) or hit(inner["soft_max"])):
            m.set_soft_limits(cand.get(inner["soft_min"]), cand.get(inner["soft_max"]))
        if hit(sys_regs["watchdog_ms"]):
            m.set_watchdog(int(cand.get(sys_regs["watchdog_ms"])))
        if hit(sys_regs["sys_control"]):
            bits = int(cand.get(sys_regs["sys_control"]))
            cand.set_raw(sys_regs["sys_control"], 0)
            control = self.map.system_control
            if bits & control["all_stop"]:
                m.all_stop()
            if bits & control["estop_reset"]:
                m.estop_reset()
            if bits & control["fault_reset"]:
                m.fault_reset()
        for axis, am in self._axes.items():
            value = int(cand.get(am["control"]))
            if hit(am["control"]) and value:
                cand.set_raw(am["control"], 0)
                if value == self.map.axis_control["enable"]:
                    self._reject[axis] = m.enable(axis)
                else:
                    disable = value == self.map.axis_control["disable"]
                    (m.disable if disable else m.stop)(axis)
                    self._reject[axis] = Reject.NONE
        if hit(sys_regs["keepalive"]):
            m.keepalive()
        for axis, am in self._axes.items():
            seq = int(cand.get(am["cmd_seq"]))
            if hit(am["cmd_seq"]) and seq != old.get(am["cmd_seq"]):
                reason = m.command(axis, self._command(cand, am, codes))
                self._reject[axis] = reason
                if reason is Reject.NONE:
                    self._ack[axis] = seq

    @staticmethod
    def _command(img: _Image, am: AxisMap, codes: _Codes) -> Command:
        return Command(mode=codes.mode[int(img.get(am["mode"]))],
                       target_deg=img.get(am["target_pos"]),
                       distance_deg=img.get(am["rel_dist"]),
                       rate_deg_s=img.get(am["target_rate"]),
                       rate_limit_deg_s=img.get(am["rate_limit"]),
                       accel_limit_deg_s2=img.get(am["accel_limit"]),
                       direction=codes.direction[int(img.get(am["direction"]))])

    # --- model → image -------------------------------------------------------------------

    def _power_on_image(self) -> _Image:
        img = _Image([0] * (self.map.snapshot_start + self.map.snapshot_count))
        img.set_raw(self.map.system["map_version"], self.map.version)
        for axis, am in self._axes.items():
            spec = self.motion.spec(axis)
            img.set(am["rate_limit"], spec.default_rate_limit_deg_s)
            img.set(am["accel_limit"], spec.default_accel_limit_deg_s2)
            img.set(am["max_rate"], spec.max_rate_deg_s)
            img.set(am["max_accel"], spec.max_accel_deg_s2)
        return img

    def _refresh(self) -> None:
        """Copy the model's present state into the read-only registers."""
        s = self.motion.snapshot()
        img, sys_regs, codes = self._img, self.map.system, self._codes
        axes = {AxisId.OUTER: s.outer, AxisId.INNER: s.inner}
        img.set_raw(sys_regs["sys_status"], _flags(self.map.system_bits, {
            "ready": s.ready,
            "enabled": s.outer.enabled and s.inner.enabled,
            "fault": any(a.fault for a in axes.values()),
            "estop_open": s.estop_active,
            "interlock_open": s.interlock_open,
            "remote": s.remote,
            "watchdog_tripped": s.watchdog_tripped,
            "all_homed": s.outer.homed and s.inner.homed,
            "estop_pressed": s.estop_pressed,
            "moving": s.outer.moving or s.inner.moving,
        }))
        img.set_raw(sys_regs["fault_code"], codes.fault[s.first_fault])
        img.set_raw(sys_regs["fault_axis"], codes.fault_axis.get(s.first_fault_axis, 0))
        ms = device_ticks(s.t, 1000)  # the device clock, in whole ms
        if "heartbeat" in sys_regs:
            img.set_raw(sys_regs["heartbeat"], ms // 10)  # one tick per 10 ms
        if "uptime" in sys_regs:
            img.set_raw(sys_regs["uptime"], _ticks(ms, sys_regs["uptime"].scale))
        img.set_raw(sys_regs["watchdog_ms"], self.motion.watchdog_timeout_ms)
        for axis, a in axes.items():
            self._refresh_axis(axis, a)
        inner = self._axes[AxisId.INNER]
        if inner.has("soft_min"):
            lo, hi = self.motion.soft_limits
            img.set(inner["soft_min"], lo)
            img.set(inner["soft_max"], hi)

    def _refresh_axis(self, axis: AxisId, a: AxisState) -> None:
        img, am, codes = self._img, self._axes[axis], self._codes
        img.set_raw(am["cmd_ack"], self._ack[axis])
        img.set_raw(am["reject_reason"], codes.reject[self._reject[axis]])
        img.set_raw(am["status"], _flags(self.map.axis_bits, {
            "enabled": a.enabled,
            "moving": a.moving,
            "in_position": a.in_position,
            "at_rate": a.at_rate,
            "homed": a.homed,
            "at_limit": a.at_min_limit or a.at_max_limit,
            "fault": bool(a.fault),
            "rejected": self._reject[axis] is not Reject.NONE,
            "at_min_limit": a.at_min_limit,
            "at_max_limit": a.at_max_limit,
            "homing": a.homing,
        }))
        img.set_raw(am["fault_code"], codes.fault[a.fault])
        img.set_raw(am["active_mode"], codes.mode_value[a.mode])
        pos, act_pos = a.position_deg, am["act_pos"]
        if self.motion.spec(axis).continuous and act_pos.decode(act_pos.encode(pos)) >= 360.0:
            pos = 0.0  # rounding to the register's resolution must not show 360
        img.set(act_pos, pos)
        img.set(am["act_rate"], a.rate_deg_s)
        if am.has("follow_err"):
            img.set(am["follow_err"], a.following_error_deg)


# --- codes and bits ------------------------------------------------------------------------


def _flags(masks: Mapping[str, int], conditions: Mapping[str, bool]) -> int:
    """A status word: the map's mask of every condition that holds."""
    word = 0
    for name, on in conditions.items():
        if on:
            word |= masks[name]
    return word


def _ticks(ms: int, scale_s: float) -> int:
    """Device time ``ms`` in counts of ``scale_s`` seconds, exact when 1/scale is whole."""
    per_s = 1.0 / scale_s
    if per_s == round(per_s):
        return ms * round(per_s) // 1000
    return math.floor(ms / 1000 / scale_s)


class _Codes:
    """The motion model's enums ↔ the map's register values, by name.

    A map that lacks a value the model can produce raises ``KeyError`` here, at start-up,
    naming it, rather than serving a wrong code later.
    """

    def __init__(self, m: RegisterMap) -> None:
        self.mode = {v: Mode[name.upper()] for name, v in m.modes.items()}
        self.mode_value = {mode: v for v, mode in self.mode.items()}
        self.direction = {v: Direction[name.upper()] for name, v in m.directions.items()}
        self.reject = {r: 0 if r is Reject.NONE else m.reject_code(r.name) for r in Reject}
        self.fault = {f: 0 if f is Fault.NONE else m.fault_code(f.name) for f in Fault}
        self.fault_axis: dict[AxisId | None, int] = {
            AxisId[axis.value.upper()]: code for code, axis in m.fault_axis.items()}
