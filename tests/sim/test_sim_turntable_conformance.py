"""The simulated turntable against the Modbus Application Protocol v1.1b3, byte by byte.

No pymodbus client here: a few lines of MBAP and RTU framing (CRC included) written in the
test talk to the simulator over a TCP socket, RTU frames over TCP, and the RTU pty, so
what is checked is what is on the wire.  The exception table is the protocol's (01 for a
function the device does not implement, 03 for a malformed request or a quantity out of
range, 02 for an address outside the map) with the functions docs/turntable-modbus.md
lists; the identity (FC 17, FC 43/14) and the pipelined MBAP client are the page's too.
Every wait is for a reply, with a deadline; there are no sleeps.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import pytest
import serial
from helpers.oracle import crc16_bytes, rtu_frame

from drivers.register_map import DEFAULT_MAP_PATH, RegisterMap, load_map
from sim_drivers.bench import SimulatedBench
from sim_drivers.clock import SimClock
from sim_drivers.loop_thread import LoopThread
from sim_drivers.turntable_server import TurntableSimulator

TIMEOUT_S = 2.0  # for one reply; loopback answers in milliseconds
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_FAILURE = 1, 2, 3, 4

# --- the register map and the identity, from the document --------------------------------
MAP_VERSION, KEEPALIVE, OUTER = 0, 9, 20
CONTROL, MODE, STATUS = 0, 1, 16
ENABLE, ENABLED = 1, 1
VENDOR, PRODUCT_CODE, REVISION = b"magbench", b"magbench-v1", b"1"


# --- the simulator in its own thread --------------------------------------------------------


class Sim(NamedTuple):
    tcp_port: int
    rtu_tcp_port: int
    rtu_path: str


@contextmanager
def serve(register_map: RegisterMap | None = None) -> Iterator[Sim]:
    """A simulator on all three transports, served from a background event loop."""
    loop = LoopThread()
    sim = TurntableSimulator(SimClock(1.0), register_map=register_map)
    try:
        yield Sim(loop.run(sim.start_tcp()), loop.run(sim.start_rtu_tcp()),
                  loop.run(sim.start_rtu_pty()))
    finally:
        loop.run(sim.stop())
        loop.close()


@pytest.fixture(scope="module")
def shared() -> Iterator[Sim]:
    """For requests that change nothing (or only KEEPALIVE): one simulator for the module."""
    with serve() as s:
        yield s


@pytest.fixture
def fresh() -> Iterator[Sim]:
    """For tests that look at the effect of a request: a simulator of their own."""
    with serve() as s:
        yield s


# --- a Modbus TCP client by hand --------------------------------------------------------


def req(fc: int, fmt: str = "", *values: int) -> bytes:
    """A request PDU: the function code, then big-endian fields."""
    return bytes([fc]) + struct.pack(">" + fmt, *values)


def mbap(tid: int, pdu: bytes, unit: int = 1, protocol: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1, unit) + pdu


class Reply(NamedTuple):
    tid: int
    unit: int
    pdu: bytes


class MbapClient:
    """Writes whole MBAP frames; splits what comes back by the MBAP length field."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        self.tid = 0x4A00

    def close(self) -> None:
        self.sock.close()

    def send(self, *frames: bytes) -> None:
        """All frames in one ``sendall``: one segment on loopback."""
        self.sock.sendall(b"".join(frames))

    def _recv(self, deadline: float, what: str) -> bytes:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise AssertionError(f"no {what} within {TIMEOUT_S} s")
        self.sock.settimeout(remaining)
        try:
            return self.sock.recv(65536)
        except TimeoutError:
            raise AssertionError(f"no {what} within {TIMEOUT_S} s") from None

    def replies(self, n: int) -> list[Reply]:
        """The next ``n`` replies, each as it was framed."""
        deadline, out = time.monotonic() + TIMEOUT_S, []
        while True:
            while len(self.buf) >= 7 and len(out) < n:
                tid, protocol, length, unit = struct.unpack_from(">HHHB", self.buf)
                if len(self.buf) < 6 + length:
                    break
                assert protocol == 0, self.buf.hex()
                out.append(Reply(tid, unit, self.buf[7:6 + length]))
                self.buf = self.buf[6 + length:]
            if len(out) == n:
                return out
            chunk = self._recv(deadline, f"reply {len(out) + 1} of {n}")
            assert chunk, f"connection closed after {len(out)} of {n} replies"
            self.buf += chunk

    def closed_by_peer(self) -> bool:
        """True once the server has closed the connection (after any replies still due)."""
        deadline = time.monotonic() + TIMEOUT_S
        try:
            while chunk := self._recv(deadline, "end of the connection"):
                self.buf += chunk
        except ConnectionResetError:
            pass
        return True

    def ask(self, pdu: bytes, unit: int = 1) -> bytes:
        self.tid += 1
        self.send(mbap(self.tid, pdu, unit))
        [r] = self.replies(1)
        assert (r.tid, r.unit) == (self.tid, unit), r
        return r.pdu


# --- a Modbus RTU client by hand (over TCP, or on the pty) ------------------------------


rtu = rtu_frame  # the Modbus RTU frame, from the independent oracle


def rtu_reply_size(buf: bytes) -> int:
    """How long the reply at the start of ``buf`` is (0: not known from what has come)."""
    if len(buf) < 3:
        return 0
    fc = buf[1]
    if fc & 0x80:
        return 5
    if fc in (0x03, 0x11, 0x17):
        return 3 + buf[2] + 2
    if fc in (0x06, 0x10):
        return 8
    if fc == 0x16:
        return 10
    if fc == 0x2B:  # unit, fc, MEI, code, conformity, more, next, count, then the objects
        pos = 8
        for _ in range(buf[7] if len(buf) >= pos else 0):
            if len(buf) < pos + 2:
                return 0
            pos += 2 + buf[pos + 1]
        return pos + 2 if len(buf) >= 8 else 0
    raise AssertionError(f"unexpected reply {buf.hex()}")


class RtuClient:
    """Writes RTU frames; reads a reply frame by its function code, checking the CRC."""

    def __init__(self, tcp_port: int | None = None, path: str | None = None) -> None:
        self.sock = (socket.create_connection(("127.0.0.1", tcp_port), timeout=TIMEOUT_S)
                     if tcp_port is not None else None)
        self.line = serial.Serial(path, 19200, timeout=TIMEOUT_S) if path else None
        self.buf = b""

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.line is not None:
            self.line.close()

    def send(self, data: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            assert self.line is not None
            self.line.write(data)

    def _read(self, remaining: float) -> bytes:
        if self.sock is not None:
            self.sock.settimeout(remaining)
            try:
                return self.sock.recv(4096)
            except TimeoutError:
                return b""
        assert self.line is not None
        self.line.timeout = remaining
        return self.line.read(self.line.in_waiting or 1)

    def reply(self) -> tuple[int, bytes]:
        """The next reply: (unit, PDU)."""
        deadline = time.monotonic() + TIMEOUT_S
        while not ((size := rtu_reply_size(self.buf)) and len(self.buf) >= size):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"no RTU reply within {TIMEOUT_S} s: {self.buf.hex()}")
            self.buf += self._read(remaining)
        frame, self.buf = self.buf[:size], self.buf[size:]
        assert crc16_bytes(frame[:-2]) == frame[-2:], frame.hex()
        return frame[0], frame[1:-2]

    def ask(self, pdu: bytes, unit: int = 1) -> bytes:
        self.send(rtu(pdu, unit))
        got_unit, reply = self.reply()
        assert got_unit == unit
        return reply


TRANSPORTS = ("tcp", "rtu-tcp", "rtu-pty")


def connect(sim: Sim, transport: str) -> MbapClient | RtuClient:
    if transport == "tcp":
        return MbapClient(sim.tcp_port)
    if transport == "rtu-tcp":
        return RtuClient(tcp_port=sim.rtu_tcp_port)
    return RtuClient(path=sim.rtu_path)


# --- the exception table ----------------------------------------------------------------


class Case(NamedTuple):
    name: str
    pdu: bytes
    code: int | None  # the exception code, or None for a normal reply
    tcp_only: bool = False  # a PDU whose length its function code contradicts: on RTU
    # that is no frame at all (the CRC is not where the function code puts it)


BLOCK = bytes(2 * 123)
CASES = [
    # the functions the page lists are served
    Case("fc3 read 0..99", req(3, "HH", 0, 100), None),
    Case("fc6 write KEEPALIVE", req(6, "HH", KEEPALIVE, 7), None),
    Case("fc16 write KEEPALIVE", req(16, "HHBH", KEEPALIVE, 1, 2, 7), None),
    Case("fc22 mask-write KEEPALIVE", req(22, "HHH", KEEPALIVE, 0x00FF, 0x0100), None),
    Case("fc23 write KEEPALIVE, read 0..9", req(23, "HHHHBH", 0, 10, KEEPALIVE, 1, 2, 7), None),
    Case("fc17 report server id", req(17), None),
    Case("fc43/14 basic identification", req(43, "BBB", 14, 1, 0), None),
    # 01: functions the device does not implement, whatever follows them
    Case("fc1 read coils", req(1, "HH", 0, 1), ILLEGAL_FUNCTION),
    Case("fc2 read discrete inputs", req(2, "HH", 0, 1), ILLEGAL_FUNCTION),
    Case("fc4 read input registers", req(4, "HH", 0, 1), ILLEGAL_FUNCTION),
    Case("fc4 quantity 0: the function is checked first", req(4, "HH", 0, 0), ILLEGAL_FUNCTION),
    Case("fc5 write single coil", req(5, "HH", 0, 0xFF00), ILLEGAL_FUNCTION),
    Case("fc15 write multiple coils", req(15, "HHBB", 0, 1, 1, 1), ILLEGAL_FUNCTION),
    Case("fc7 read exception status", req(7), ILLEGAL_FUNCTION),
    Case("fc8 diagnostics, return query data", req(8, "HH", 0, 0x1234), ILLEGAL_FUNCTION),
    Case("fc11 get comm event counter", req(11), ILLEGAL_FUNCTION),
    Case("fc12 get comm event log", req(12), ILLEGAL_FUNCTION),
    Case("fc20 read file record", req(20, "BBHHH", 7, 6, 1, 0, 1), ILLEGAL_FUNCTION),
    Case("fc24 read FIFO queue", req(24, "H", 0), ILLEGAL_FUNCTION),
    Case("fc43/13 CANopen general reference", req(43, "BBB", 13, 0, 0), ILLEGAL_FUNCTION),
    Case("fc65 user-defined", req(65, "BB", 1, 2), ILLEGAL_FUNCTION),
    Case("fc0", req(0, "HH", 0, 1), ILLEGAL_FUNCTION),
    # 03: quantities out of range, byte counts that do not match, malformed requests
    Case("fc3 quantity 0", req(3, "HH", 0, 0), ILLEGAL_VALUE),
    Case("fc3 quantity 126", req(3, "HH", 0, 126), ILLEGAL_VALUE),
    Case("fc3 quantity 126 at 1000: quantity before address", req(3, "HH", 1000, 126),
         ILLEGAL_VALUE),
    Case("fc3 quantity 65535", req(3, "HH", 0, 0xFFFF), ILLEGAL_VALUE),
    Case("fc3 one byte short", req(3, "HB", 0, 1), ILLEGAL_VALUE, tcp_only=True),
    Case("fc3 one byte long", req(3, "HHB", 0, 1, 0), ILLEGAL_VALUE, tcp_only=True),
    Case("fc6 one byte short", req(6, "HB", KEEPALIVE, 1), ILLEGAL_VALUE, tcp_only=True),
    Case("fc16 quantity 0", req(16, "HHB", KEEPALIVE, 0, 0), ILLEGAL_VALUE),
    Case("fc16 quantity 124", req(16, "HHBH", KEEPALIVE, 124, 2, 0), ILLEGAL_VALUE),
    Case("fc16 quantity 0 at 1000: quantity before address", req(16, "HHB", 1000, 0, 0),
         ILLEGAL_VALUE),
    Case("fc16 byte count not 2 x quantity", req(16, "HHBH", KEEPALIVE, 2, 2, 0), ILLEGAL_VALUE),
    Case("fc16 byte count not the data's", req(16, "HHBHH", KEEPALIVE, 1, 2, 0, 0),
         ILLEGAL_VALUE, tcp_only=True),
    Case("fc22 two bytes short", req(22, "HH", KEEPALIVE, 0), ILLEGAL_VALUE, tcp_only=True),
    Case("fc23 read quantity 0", req(23, "HHHHBH", 0, 0, KEEPALIVE, 1, 2, 7), ILLEGAL_VALUE),
    Case("fc23 read quantity 126", req(23, "HHHHBH", 0, 126, KEEPALIVE, 1, 2, 7),
         ILLEGAL_VALUE),
    Case("fc23 write quantity 0", req(23, "HHHHB", 0, 1, KEEPALIVE, 0, 0), ILLEGAL_VALUE),
    Case("fc23 write quantity 122", req(23, "HHHHBH", 0, 1, KEEPALIVE, 122, 2, 7),
         ILLEGAL_VALUE),
    Case("fc23 byte count not 2 x write quantity", req(23, "HHHHBHH", 0, 1, KEEPALIVE, 1, 4, 7,
                                                       7), ILLEGAL_VALUE),
    Case("fc17 with data", req(17, "B", 0), ILLEGAL_VALUE, tcp_only=True),
    Case("fc43/14 read code 0", req(43, "BBB", 14, 0, 0), ILLEGAL_VALUE),
    Case("fc43/14 read code 5", req(43, "BBB", 14, 5, 0), ILLEGAL_VALUE),
    Case("fc43 without a MEI type", req(43), ILLEGAL_VALUE, tcp_only=True),
    # 02: addresses outside the map (0-99), or not writable
    Case("fc3 at 100", req(3, "HH", 100, 1), ILLEGAL_ADDRESS),
    Case("fc3 90..100", req(3, "HH", 90, 11), ILLEGAL_ADDRESS),
    Case("fc3 125 registers (a legal quantity) from 0", req(3, "HH", 0, 125), ILLEGAL_ADDRESS),
    Case("fc3 at 65535", req(3, "HH", 0xFFFF, 1), ILLEGAL_ADDRESS),
    Case("fc6 at 100", req(6, "HH", 100, 0), ILLEGAL_ADDRESS),
    Case("fc6 MAP_VERSION (read-only)", req(6, "HH", MAP_VERSION, 1), ILLEGAL_ADDRESS),
    Case("fc16 99..100", req(16, "HHBHH", 99, 2, 4, 0, 0), ILLEGAL_ADDRESS),
    Case("fc16 123 registers from 20", req(16, "HHB", 20, 123, 246) + BLOCK, ILLEGAL_ADDRESS),
    Case("fc16 a bad MODE and half of TARGET_POS: addresses before values",
         req(16, "HHBHHH", OUTER + MODE, 3, 6, 5, 0, 0), ILLEGAL_ADDRESS),
    Case("fc22 at 100", req(22, "HHH", 100, 0xFFFF, 0), ILLEGAL_ADDRESS),
    Case("fc23 read beyond the map", req(23, "HHHHBH", 100, 1, KEEPALIVE, 1, 2, 7),
         ILLEGAL_ADDRESS),
    Case("fc23 write beyond the map", req(23, "HHHHBH", 0, 1, 100, 1, 2, 7), ILLEGAL_ADDRESS),
    Case("fc43/14 object 3 on its own (not implemented)", req(43, "BBB", 14, 4, 3),
         ILLEGAL_ADDRESS),
    Case("fc43/14 object 0x80 on its own", req(43, "BBB", 14, 4, 0x80), ILLEGAL_ADDRESS),
]


TABLE = [pytest.param(case, transport, id=f"{case.name}-{transport}")
         for case in CASES for transport in TRANSPORTS
         if transport == "tcp" or not case.tcp_only]


@pytest.mark.parametrize(("case", "transport"), TABLE)
def test_exception_table(shared: Sim, case: Case, transport: str) -> None:
    client = connect(shared, transport)
    try:
        reply = client.ask(case.pdu)
    finally:
        client.close()
    fc = case.pdu[0]
    if case.code is None:
        assert reply[0] == fc, reply.hex()
    else:
        assert reply == bytes([fc | 0x80, case.code]), reply.hex()


def test_tcp_unit_other_than_1_is_a_device_failure(shared: Sim) -> None:
    client = MbapClient(shared.tcp_port)
    try:
        assert client.ask(req(3, "HH", 0, 1), unit=2) == bytes([0x83, DEVICE_FAILURE])
        assert client.ask(req(65), unit=0) == bytes([0xC1, DEVICE_FAILURE])
        assert client.ask(req(3, "HH", 0, 1)) == bytes([3, 2, 0, 1])  # MAP_VERSION 1
    finally:
        client.close()


def test_a_refused_read_write_writes_nothing(fresh: Sim) -> None:
    """FC 23 writes before it reads; an out-of-map read must stop the write too."""
    client = MbapClient(fresh.tcp_port)
    enable = (OUTER + CONTROL, 1, 2, ENABLE)
    try:
        assert client.ask(req(23, "HHHHBH", 100, 1, *enable)) == bytes([0x97, ILLEGAL_ADDRESS])
        status = client.ask(req(3, "HH", OUTER + STATUS, 1))
        assert not int.from_bytes(status[2:4], "big") & ENABLED
        reply = client.ask(req(23, "HHHHBH", OUTER + STATUS, 1, *enable))  # now a valid read
        assert reply[:2] == bytes([0x17, 2]) and int.from_bytes(reply[2:4], "big") & ENABLED
    finally:
        client.close()


# --- identity -----------------------------------------------------------------------------


class Identification(NamedTuple):
    code: int
    conformity: int
    more_follows: int
    next_object: int
    objects: list[tuple[int, bytes]]


def identification(reply: bytes) -> Identification:
    """Split an FC 43/14 reply into its header and its objects, in order."""
    assert reply[:2] == bytes([0x2B, 0x0E]), reply.hex()
    code, conformity, more, nxt, count = reply[2:7]
    objects, pos = [], 7
    for _ in range(count):
        oid, length = reply[pos], reply[pos + 1]
        objects.append((oid, reply[pos + 2:pos + 2 + length]))
        pos += 2 + length
    assert pos == len(reply), reply.hex()
    return Identification(code, conformity, more, nxt, objects)


BASIC = [(0, VENDOR), (1, PRODUCT_CODE), (2, REVISION)]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_report_server_id_names_the_bench(shared: Sim, transport: str) -> None:
    client = connect(shared, transport)
    try:
        reply = client.ask(req(17))
        map_version = client.ask(req(3, "HH", MAP_VERSION, 1))
    finally:
        client.close()
    text = b" ".join([VENDOR, PRODUCT_CODE, REVISION])
    assert reply == bytes([0x11, 2 + len(text), 1, 0xFF]) + text  # id 1, running
    assert b"Pymodbus" not in reply
    assert str(int.from_bytes(map_version[2:4], "big")).encode() == REVISION


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize(("code", "first", "objects"), [
    (1, 0, BASIC),
    (1, 1, BASIC[1:]),  # a stream from object 1
    (1, 2, BASIC[2:]),
    (1, 0x55, BASIC),  # an unknown first object: from the beginning
    (2, 0, BASIC),  # regular and extended: the device answers at its (basic) level
    (3, 0x80, BASIC),
    (4, 0, BASIC[:1]),  # one object
    (4, 2, BASIC[2:]),
])
def test_read_device_identification(shared: Sim, transport: str, code: int, first: int,
                                    objects: list[tuple[int, bytes]]) -> None:
    client = connect(shared, transport)
    try:
        got = identification(client.ask(req(43, "BBB", 14, code, first)))
    finally:
        client.close()
    assert got == Identification(code, 0x81, 0x00, 0x00, objects)


def test_identity_follows_the_register_map(tmp_path: Path) -> None:
    """ProductCode and revision are the map's, like MAP_VERSION: another map, another name."""
    text = DEFAULT_MAP_PATH.read_text()
    for old, new in [('name = "magbench-v1"', 'name = "acme-tt9"'),
                     ("version = 1 ", "version = 7 ")]:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "acme.toml"
    path.write_text(text)
    with serve(load_map(path)) as sim:
        client = MbapClient(sim.tcp_port)
        try:
            got = identification(client.ask(req(43, "BBB", 14, 1, 0)))
            report = client.ask(req(17))
            map_version = client.ask(req(3, "HH", MAP_VERSION, 1))
        finally:
            client.close()
    assert got.objects == [(0, VENDOR), (1, b"acme-tt9"), (2, b"7")]
    assert report.endswith(b"magbench acme-tt9 7") and map_version == bytes([3, 2, 0, 7])


# --- pipelined Modbus TCP ----------------------------------------------------------------


def test_ten_requests_in_one_segment_get_ten_replies_in_order(shared: Sim) -> None:
    client = MbapClient(shared.tcp_port)
    tids = [0x0100 + 37 * i for i in range(10)]  # distinct, not consecutive
    try:
        client.send(*(mbap(tid, req(3, "HH", 0, i + 1)) for i, tid in enumerate(tids)))
        replies = client.replies(10)
    finally:
        client.close()
    assert [r.tid for r in replies] == tids
    for i, r in enumerate(replies):  # each is the answer to its own request
        assert r.unit == 1 and r.pdu[:2] == bytes([3, 2 * (i + 1)]), r
        assert r.pdu[2:4] == bytes([0, 1])  # MAP_VERSION


def test_pipelined_requests_run_in_order_and_errors_keep_their_place(fresh: Sim) -> None:
    client = MbapClient(fresh.tcp_port)
    requests = [req(6, "HH", KEEPALIVE, 1234), req(3, "HH", KEEPALIVE, 1), req(65),
                req(3, "HH", 0, 0), req(16, "HHBH", KEEPALIVE, 1, 2, 4321),
                req(3, "HH", KEEPALIVE, 1), req(17)]
    try:
        client.send(*(mbap(i + 1, pdu) for i, pdu in enumerate(requests)))
        replies = client.replies(len(requests))
    finally:
        client.close()
    assert [r.tid for r in replies] == list(range(1, len(requests) + 1))
    assert [r.pdu for r in replies[:6]] == [
        req(6, "HH", KEEPALIVE, 1234), bytes([3, 2]) + (1234).to_bytes(2, "big"),
        bytes([0xC1, ILLEGAL_FUNCTION]), bytes([0x83, ILLEGAL_VALUE]),
        req(16, "HH", KEEPALIVE, 1), bytes([3, 2]) + (4321).to_bytes(2, "big")]
    assert replies[6].pdu[0] == 0x11


def test_a_segment_longer_than_pymodbus_buffer_is_answered(shared: Sim) -> None:
    """30 writes are 330 bytes: pymodbus alone drops a chunk over 264 bytes unanswered."""
    client = MbapClient(shared.tcp_port)
    try:
        client.send(*(mbap(i, req(16, "HHBH", KEEPALIVE, 1, 2, i)) for i in range(30)))
        replies = client.replies(30)
    finally:
        client.close()
    assert [r.tid for r in replies] == list(range(30))
    assert all(r.pdu == req(16, "HH", KEEPALIVE, 1) for r in replies)


def test_a_frame_split_across_segments_survives_a_reply_in_between(shared: Sim) -> None:
    """pymodbus empties its receive buffer when it sends; the half frame must not go."""
    client = MbapClient(shared.tcp_port)
    second = mbap(2, req(3, "HH", 0, 2))
    try:
        client.send(mbap(1, req(3, "HH", 0, 1)), second[:5])
        [first] = client.replies(1)
        client.send(second[5:])
        [rest] = client.replies(1)
    finally:
        client.close()
    assert (first.tid, first.pdu[:2]) == (1, bytes([3, 2]))
    assert (rest.tid, rest.pdu[:2]) == (2, bytes([3, 4]))


def test_a_frame_of_another_protocol_is_skipped(shared: Sim) -> None:
    client = MbapClient(shared.tcp_port)
    try:
        client.send(mbap(1, req(3, "HH", 0, 1), protocol=1), mbap(2, req(3, "HH", 0, 1)))
        [reply] = client.replies(1)  # in order: had frame 1 been answered, it came first
    finally:
        client.close()
    assert reply.tid == 2


def test_a_length_no_frame_can_have_ends_the_connection_after_the_replies_due(
        shared: Sim) -> None:
    client = MbapClient(shared.tcp_port)
    try:
        client.send(mbap(1, req(3, "HH", 0, 1)), struct.pack(">HHHB", 2, 0, 0, 1))
        [reply] = client.replies(1)
        assert reply.tid == 1
        assert client.closed_by_peer()
    finally:
        client.close()
    other = MbapClient(shared.tcp_port)  # the server itself goes on
    try:
        assert other.ask(req(3, "HH", 0, 1)) == bytes([3, 2, 0, 1])
    finally:
        other.close()


# --- RTU framing --------------------------------------------------------------------------


@pytest.mark.parametrize("transport", ["rtu-tcp", "rtu-pty"])
def test_rtu_ignores_other_devices_and_answers_back_to_back_frames(shared: Sim,
                                                                    transport: str) -> None:
    client = connect(shared, transport)
    assert isinstance(client, RtuClient)
    try:
        client.send(rtu(req(3, "HH", 0, 1), unit=2) + rtu(req(3, "HH", 0, 0), unit=0)
                    + rtu(req(3, "HH", 0, 1)) + rtu(req(5, "HH", 0, 0)))
        assert client.reply() == (1, bytes([3, 2, 0, 1]))  # not units 2 or 0 (broadcast)
        assert client.reply() == (1, bytes([0x85, ILLEGAL_FUNCTION]))
    finally:
        client.close()


@pytest.mark.parametrize("noise", [
    b"\x00\xff",
    rtu(req(3, "HH", 0, 1))[:-1] + b"\x00",
    bytes([1, 16, 0, 0, 0, 1, 0xF0]),  # byte count 240: a 249-byte frame, were it one
], ids=["no frame", "a bad CRC", "the start of a long write"])
def test_rtu_hunts_past_noise_to_the_next_request(shared: Sim, noise: bytes) -> None:
    client = RtuClient(tcp_port=shared.rtu_tcp_port)
    try:
        client.send(noise + rtu(req(3, "HH", 0, 2)))
        unit, reply = client.reply()
        assert unit == 1 and reply[:4] == bytes([3, 4, 0, 1])  # MAP_VERSION, SYS_STATUS
    finally:
        client.close()


def test_the_benchs_rtu_port_follows_the_same_rules() -> None:
    """``SimulatedBench(rtu=True)``: the turntable's serial device, as ``magbench sim`` has it."""
    with SimulatedBench(rtu=True) as bench:
        assert bench.addresses is not None and bench.addresses.rtu_port is not None
        client = RtuClient(path=bench.addresses.rtu_port)
        try:
            assert client.ask(req(3, "HH", 0, 0)) == bytes([0x83, ILLEGAL_VALUE])
            assert client.ask(req(15, "HHBB", 0, 1, 1, 1)) == bytes([0x8F, ILLEGAL_FUNCTION])
            assert client.ask(req(3, "HH", 100, 1)) == bytes([0x83, ILLEGAL_ADDRESS])
            assert identification(client.ask(req(43, "BBB", 14, 1, 0))).objects == BASIC
        finally:
            client.close()
