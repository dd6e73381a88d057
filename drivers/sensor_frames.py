"""The sensor sub's wire format (``docs/sensor-sub-protocol.md``, version 2) and the host's codec.

This module is the protocol definition both sides share: frame types, status bits, error
codes, the payload layouts (``struct`` formats), the scales and the CRC.  The host driver
decodes with it and the simulator (``sim_drivers/sensor_protocol.py``) encodes with it, so
they cannot drift apart, and a mistake here would not show as a disagreement between them:
``tests/drivers/test_protocol_definitions.py`` therefore pins it to the document's check value and
example frames.

The parser is incremental (bytes in, decoded items out, any chunking gives the same result)
and resynchronises exactly as the document prescribes: scan for ``A5 5A``, check the length,
verify the CRC, and on any failure drop **one** byte and rescan; after a good frame it rescans
from the frame's second byte, so a frame that overlaps it (a byte lost on the line) is still
found.  It is fast because the CRC
is computed a 16-bit word at a time from a 65 536-entry table (21 lookups per data frame
instead of 44 bit-serial bytes), the data header's CRC state is precomputed, and the fields
come out of one ``struct.Struct.unpack_from`` per frame (see ``benchmarks/frame_parser.py``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from functools import lru_cache
from typing import NamedTuple

BAUD = 115200  # 8N1, no flow control
PROTOCOL_VERSION = 2  # what IDENTITY reports (a version-1 sub has no calibration commands)
CAL_PROTOCOL_VERSION = 2  # the first version with WRITE_CAL, COMMIT_CAL, READ_CAL, SET_OUTPUT
ALLOWED_RATES_HZ = (1, 5, 10, 20, 50, 100)  # SET_RATE refuses others with INVALID_RATE

SYNC = b"\xa5\x5a"
HEADER_LEN = 4  # sync (2), type, len
CRC_LEN = 2
MAX_PAYLOAD = 64

G_LSB_MS2 = 1e-6  # m/s² per count of Gx, Gy, Gz (i32)
B_LSB_UT = 1e-3  # µT per count of Bx, By, Bz (i32): 1 nT
TEMP_LSB_C = 0.01  # °C per count of the temperature (i16)


class FrameType(IntEnum):
    """Frame types: host→device commands are 0x10–0x1F; device→host is 0x01 and ≥ 0x80."""

    DATA = 0x01
    PING = 0x10
    IDENTIFY = 0x11
    START = 0x12
    STOP = 0x13
    SET_RATE = 0x14
    WRITE_CAL = 0x15
    COMMIT_CAL = 0x16
    READ_CAL = 0x17
    SET_OUTPUT = 0x18
    PONG = 0x90
    IDENTITY = 0x91
    STARTED = 0x92
    STOPPED = 0x93
    RATE_SET = 0x94
    CAL_WRITTEN = 0x95
    CAL_COMMITTED = 0x96
    CAL_DATA = 0x97
    OUTPUT_SET = 0x98
    ERROR = 0xE0


class Status(IntFlag):
    """Bits of a data frame's status word (others are reserved and sent as 0)."""

    WARMING_UP = 0x0001  # temperature more than 0.5 °C from its settled value
    MAG_OVERRANGE = 0x0002  # a magnetometer axis clipped at its range
    ACCEL_OVERRANGE = 0x0004  # an accelerometer axis clipped at its range
    RATE_CHANGED = 0x0008  # first frame at a new output rate
    STREAM_START = 0x0010  # first frame after START
    CORRECTED = 0x0020  # B is the sub's corrected output K(m − b), not the raw reading


class ErrorCode(IntEnum):
    """The code in an ERROR reply."""

    UNKNOWN_COMMAND = 0x01
    BAD_LENGTH = 0x02
    INVALID_RATE = 0x03
    CAL_RANGE = 0x04
    CAL_STAGE = 0x05
    CAL_CRC = 0x06
    CAL_INVALID = 0x07
    CAL_SERIAL = 0x08
    INVALID_MODE = 0x09
    NO_CAL = 0x0A


class CalState(IntEnum):
    """What READ_CAL says of the active calibration block."""

    VALID = 0
    NONE = 1  # no block was ever committed
    INVALID = 2  # the stored block fails its CRC (the non-volatile memory is corrupted)


class OutputMode(IntEnum):
    """SET_OUTPUT's mode: what a data frame's B carries."""

    RAW = 0
    CORRECTED = 1


_F = FrameType
CAL_COMMANDS = (_F.WRITE_CAL, _F.COMMIT_CAL, _F.READ_CAL, _F.SET_OUTPUT)  # version 2
COMMANDS = (_F.PING, _F.IDENTIFY, _F.START, _F.STOP, _F.SET_RATE, *CAL_COMMANDS)
_STATE_REPLY_TYPES = (_F.PONG, _F.STARTED, _F.STOPPED, _F.RATE_SET)

# The same values as plain ints: the names the driver uses, and what the parser compares.
DATA, IDENTITY, ERROR = int(_F.DATA), int(_F.IDENTITY), int(_F.ERROR)
PING, IDENTIFY, START, STOP, SET_RATE, WRITE_CAL, COMMIT_CAL, READ_CAL, SET_OUTPUT = \
    map(int, COMMANDS)
PONG, STARTED, STOPPED, RATE_SET = map(int, _STATE_REPLY_TYPES)
CAL_WRITTEN, CAL_COMMITTED, CAL_DATA, OUTPUT_SET = map(int, (
    _F.CAL_WRITTEN, _F.CAL_COMMITTED, _F.CAL_DATA, _F.OUTPUT_SET))
WARMING_UP, MAG_OVERRANGE, ACCEL_OVERRANGE, RATE_CHANGED, STREAM_START, CORRECTED = \
    map(int, Status)
STATE_REPLIES = frozenset((PONG, STARTED, STOPPED, RATE_SET))

ERROR_NAMES = {int(c): c.name for c in ErrorCode}
COMMAND_NAMES = {int(t): t.name for t in COMMANDS}

# Payload layouts, all little-endian.
DATA_LAYOUT = struct.Struct("<IQiiiiiihH")  # seq, t_us, G (3), B (3), temp, status
STATE_LAYOUT = struct.Struct("<BBHI")  # token, streaming, rate_hz, next_seq
IDENTITY_LAYOUT = struct.Struct("<B16s12s8sB")  # token, model, serial, firmware, protocol
ERROR_LAYOUT = struct.Struct("<BBB")  # token, command, code
SET_RATE_LAYOUT = struct.Struct("<BH")  # token, rate_hz
TOKEN_LAYOUT = struct.Struct("<B")  # PING, IDENTIFY, START, STOP
# Version 2, the calibration block's commands (fixed lengths: the length check stays a
# resynchronisation check; a chunk's unused data bytes are sent as 0 and ignored)
CAL_CHUNK = 56  # data bytes a WRITE_CAL or CAL_DATA frame carries at most
WRITE_CAL_LAYOUT = struct.Struct(f"<BHB{CAL_CHUNK}s")  # token, offset, count, data
COMMIT_CAL_LAYOUT = struct.Struct("<BHI")  # token, length, crc32
READ_CAL_LAYOUT = struct.Struct("<BHB")  # token, offset, count
SET_OUTPUT_LAYOUT = struct.Struct("<BB")  # token, mode
CAL_WRITTEN_LAYOUT = struct.Struct("<BBHI")  # token, count, offset, crc32 of the chunk stored
CAL_COMMITTED_LAYOUT = struct.Struct("<BHI")  # token, length, crc32 of the active block
CAL_DATA_LAYOUT = struct.Struct(f"<BBHHB{CAL_CHUNK}s")  # token, state, length, offset, count, data
OUTPUT_SET_LAYOUT = struct.Struct("<BBI")  # token, mode, crc32 of the active block (0: none)

# Plain int keys: the parser looks up the type byte as it comes off the wire.
PAYLOAD_LEN: dict[int, int] = {
    DATA: DATA_LAYOUT.size, **dict.fromkeys((PING, IDENTIFY, START, STOP), TOKEN_LAYOUT.size),
    SET_RATE: SET_RATE_LAYOUT.size, **dict.fromkeys(STATE_REPLIES, STATE_LAYOUT.size),
    IDENTITY: IDENTITY_LAYOUT.size, ERROR: ERROR_LAYOUT.size,
    WRITE_CAL: WRITE_CAL_LAYOUT.size, COMMIT_CAL: COMMIT_CAL_LAYOUT.size,
    READ_CAL: READ_CAL_LAYOUT.size, SET_OUTPUT: SET_OUTPUT_LAYOUT.size,
    CAL_WRITTEN: CAL_WRITTEN_LAYOUT.size, CAL_COMMITTED: CAL_COMMITTED_LAYOUT.size,
    CAL_DATA: CAL_DATA_LAYOUT.size, OUTPUT_SET: OUTPUT_SET_LAYOUT.size,
}
DATA_PAYLOAD_LEN = DATA_LAYOUT.size  # 40
DATA_FRAME_LEN = HEADER_LEN + DATA_PAYLOAD_LEN + CRC_LEN  # 46
_DATA_WORDS = struct.Struct("<21H")  # payload (20 words) and the CRC, after the header


# --- CRC-16/MODBUS -------------------------------------------------------------------

def _byte_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_T8 = _byte_table()
# Two byte steps fused: for a 16-bit CRC, feeding the little-endian word w is crc = T16[crc ^ w].
_T16 = [(_T8[x & 0xFF] >> 8) ^ _T8[((x >> 8) ^ _T8[x & 0xFF]) & 0xFF] for x in range(65536)]


@lru_cache(maxsize=128)
def _words(n: int) -> Callable[..., tuple[int, ...]]:
    """``unpack_from`` for ``n`` little-endian words: compiled once per frame length."""
    return struct.Struct(f"<{n}H").unpack_from


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS (reflected 0xA001, init 0xFFFF, no final xor); ``b"123456789"`` → 0x4B37.

    ``crc`` continues from an earlier state; over a frame *with* its CRC the result is 0.
    """
    table = _T16
    n = len(data)
    for w in _words(n >> 1)(data):
        crc = table[crc ^ w]
    if n & 1:
        crc = (crc >> 8) ^ _T8[(crc ^ data[-1]) & 0xFF]
    return crc


DATA_HEADER = SYNC + bytes((DATA, DATA_PAYLOAD_LEN))
_DATA_HEADER_CRC = crc16_modbus(DATA_HEADER)  # the CRC state after every data header


def encode_frame(frame_type: int, payload: bytes = b"") -> bytes:
    """Sync, type, length, payload, CRC (low byte first)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = SYNC + bytes((frame_type, len(payload))) + payload
    return body + struct.pack("<H", crc16_modbus(body))


def encode_command(command: int, token: int = 0, rate_hz: int | None = None) -> bytes:
    """A host→device command; SET_RATE carries ``rate_hz`` as u16."""
    if command == SET_RATE:
        if rate_hz is None or not 0 <= rate_hz <= 0xFFFF:
            raise ValueError("SET_RATE needs a rate_hz in 0..65535")
        return encode_frame(SET_RATE, SET_RATE_LAYOUT.pack(token & 0xFF, rate_hz))
    return encode_frame(command, TOKEN_LAYOUT.pack(token & 0xFF))


def encode_write_cal(token: int, offset: int, data: bytes) -> bytes:
    """WRITE_CAL: ``data`` (1 … 56 bytes) at ``offset`` of the staging area."""
    if not 1 <= len(data) <= CAL_CHUNK or not 0 <= offset <= 0xFFFF:
        raise ValueError(f"WRITE_CAL carries 1..{CAL_CHUNK} bytes at an offset 0..65535")
    return encode_frame(WRITE_CAL, WRITE_CAL_LAYOUT.pack(token & 0xFF, offset, len(data),
                                                         data))


def encode_commit_cal(token: int, length: int, crc32: int) -> bytes:
    """COMMIT_CAL: activate the staged block of ``length`` bytes whose CRC-32 is ``crc32``."""
    return encode_frame(COMMIT_CAL, COMMIT_CAL_LAYOUT.pack(token & 0xFF, length, crc32))


def encode_read_cal(token: int, offset: int, count: int) -> bytes:
    """READ_CAL: ``count`` (0 … 56) bytes of the active block from ``offset``."""
    return encode_frame(READ_CAL, READ_CAL_LAYOUT.pack(token & 0xFF, offset, count))


def encode_set_output(token: int, mode: int) -> bytes:
    """SET_OUTPUT: raw (0) or corrected (1) data frames."""
    return encode_frame(SET_OUTPUT, SET_OUTPUT_LAYOUT.pack(token & 0xFF, mode))


def encode_data(seq: int, t_us: int, g_ms2: tuple[float, float, float],
                m_uT: tuple[float, float, float], temp_c: float, status: int = 0) -> bytes:
    """One data frame, values rounded to counts (for tests and benchmarks)."""
    counts = [round(v / G_LSB_MS2) for v in g_ms2] + [round(v / B_LSB_UT) for v in m_uT]
    body = DATA_HEADER + DATA_LAYOUT.pack(seq % 2**32, t_us, *counts,
                                          round(temp_c / TEMP_LSB_C), status)
    return body + struct.pack("<H", crc16_modbus(body))


# --- decoded items -------------------------------------------------------------------

class DataFrame(NamedTuple):
    """One data frame in engineering units (a NamedTuple: cheap to make 10⁵ times a second)."""

    seq: int
    t_us: int  # device sample time, µs
    g_ms2: tuple[float, float, float]
    m_uT: tuple[float, float, float]
    temp_c: float
    status: int


@dataclass(frozen=True)
class StateReply:
    """PONG, STARTED, STOPPED or RATE_SET: the device state after the command."""

    type: int
    token: int
    streaming: bool
    rate_hz: int
    next_seq: int


@dataclass(frozen=True)
class IdentityReply:
    token: int
    model: str
    serial: str
    firmware: str
    protocol: int

    @property
    def type(self) -> int:
        return IDENTITY


@dataclass(frozen=True)
class ErrorReply:
    token: int
    command: int
    code: int

    @property
    def type(self) -> int:
        return ERROR

    @property
    def code_name(self) -> str:
        return ERROR_NAMES.get(self.code, f"code 0x{self.code:02X}")


@dataclass(frozen=True)
class CalWrittenReply:
    """CAL_WRITTEN: the chunk as the sub stored it (its CRC-32, to compare with the host's)."""

    token: int
    count: int
    offset: int
    crc32: int

    @property
    def type(self) -> int:
        return CAL_WRITTEN


@dataclass(frozen=True)
class CalCommittedReply:
    """CAL_COMMITTED: the active block's length and CRC-32 after the commit."""

    token: int
    length: int
    crc32: int

    @property
    def type(self) -> int:
        return CAL_COMMITTED


@dataclass(frozen=True)
class CalDataReply:
    """CAL_DATA: the active block's state and length, and ``data`` from ``offset``."""

    token: int
    state: int
    length: int
    offset: int
    data: bytes

    @property
    def type(self) -> int:
        return CAL_DATA


@dataclass(frozen=True)
class OutputSetReply:
    """OUTPUT_SET: the output mode now and the CRC-32 of the block it applies (0: none)."""

    token: int
    mode: int
    crc32: int

    @property
    def type(self) -> int:
        return OUTPUT_SET


Reply = (StateReply | IdentityReply | ErrorReply | CalWrittenReply | CalCommittedReply
         | CalDataReply | OutputSetReply)
Item = DataFrame | Reply


def _text(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("ascii", errors="replace")


def _decode_reply(ftype: int, payload: bytes) -> Reply | None:
    if ftype in STATE_REPLIES:
        token, streaming, rate, next_seq = STATE_LAYOUT.unpack(payload)
        return StateReply(ftype, token, bool(streaming), rate, next_seq)
    if ftype == IDENTITY:
        token, model, serial, firmware, version = IDENTITY_LAYOUT.unpack(payload)
        return IdentityReply(token, _text(model), _text(serial), _text(firmware), version)
    if ftype == ERROR:
        return ErrorReply(*ERROR_LAYOUT.unpack(payload))
    if ftype == CAL_WRITTEN:
        return CalWrittenReply(*CAL_WRITTEN_LAYOUT.unpack(payload))
    if ftype == CAL_COMMITTED:
        return CalCommittedReply(*CAL_COMMITTED_LAYOUT.unpack(payload))
    if ftype == CAL_DATA:
        token, state, length, offset, count, data = CAL_DATA_LAYOUT.unpack(payload)
        return CalDataReply(token, state, length, offset, data[:min(count, CAL_CHUNK)])
    if ftype == OUTPUT_SET:
        return OutputSetReply(*OUTPUT_SET_LAYOUT.unpack(payload))
    return None  # a type this host does not take (a later firmware's, or a command echoed)


# --- the parser ----------------------------------------------------------------------

@dataclass
class ParserStats:
    frames_good: int = 0  # frames whose CRC held, of any type
    bad_checksum: int = 0  # candidate frames whose CRC failed
    bad_header: int = 0  # sync found but the length is impossible for the type
    bytes_discarded: int = 0  # bytes not part of any frame whose CRC held
    unknown_type: int = 0  # good frames of a type the host does not decode (skipped)


class FrameParser:
    """Incremental, resynchronising parser: ``feed(bytes) -> list[DataFrame | Reply]``.

    Every frame's CRC is verified; after a bad header or CRC exactly one byte is dropped, so a
    corrupted length byte can never swallow the good frame after it.  After a good frame the
    scan resumes at its second byte, not after its end: when a byte was lost on the line (a
    UART overrun) the frame read took the next frame's first byte, and if the CRC still held
    (the lost byte was the CRC's high byte and equal to ``A5``, or the 2⁻¹⁶ chance of a
    shifted frame) that next frame starts inside the one taken.  Candidates inside a good frame
    are not counted as line errors.  The result does not depend on how the stream is cut into
    chunks.
    """

    def __init__(self) -> None:
        self._buf = b""
        self._acc = 0  # bytes at the front of _buf already counted (part of a good frame)
        self.stats = ParserStats()

    def discard_pending(self) -> None:
        """Forget a partial frame (the line it came from is gone); its bytes are discarded."""
        self.stats.bytes_discarded += len(self._buf) - self._acc
        self._buf, self._acc = b"", 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a frame (not yet counted anywhere)."""
        return len(self._buf) - self._acc

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        out: list[Item] = []
        st = self.stats
        n = len(buf)
        find, t16 = buf.find, _T16
        unpack_words, unpack_data = _DATA_WORDS.unpack_from, DATA_LAYOUT.unpack_from
        g_lsb, b_lsb, t_lsb = G_LSB_MS2, B_LSB_UT, TEMP_LSB_C
        data_crc0, append = _DATA_HEADER_CRC, out.append
        good = discarded = bad_crc = bad_head = 0
        acc = self._acc  # bytes before acc are counted: part of a good frame
        p = 0  # the scan position: everything before p is done with
        while True:
            s = find(SYNC, p)
            if s < 0:
                keep = n - 1 if n > p and buf[n - 1] == 0xA5 else n  # half a sync at the end
                if keep > acc:
                    discarded += keep - (p if p > acc else acc)
                p = keep
                break
            if s > acc:
                discarded += s - (p if p > acc else acc)
            p = s
            if n - s < HEADER_LEN:
                break
            ftype, length = buf[s + 2], buf[s + 3]
            if ftype == DATA and length == DATA_PAYLOAD_LEN:  # the hot path
                if n - s < DATA_FRAME_LEN:
                    break
                crc = data_crc0
                for w in unpack_words(buf, s + 4):  # payload and CRC: the residue is 0
                    crc = t16[crc ^ w]
                if crc:
                    if s >= acc:
                        bad_crc += 1
                        discarded += 1
                    p = s + 1
                    continue
                seq, t_us, gx, gy, gz, bx, by, bz, temp, status = unpack_data(buf, s + 4)
                append(DataFrame(seq, t_us, (gx * g_lsb, gy * g_lsb, gz * g_lsb),
                                 (bx * b_lsb, by * b_lsb, bz * b_lsb), temp * t_lsb, status))
                good += 1
                end = s + DATA_FRAME_LEN
                if end > acc:
                    acc = end
                p = s + 1  # a frame may start inside this one (see the class docstring)
                continue
            expected = PAYLOAD_LEN.get(ftype)
            if length > MAX_PAYLOAD or expected not in (None, length):
                if s >= acc:
                    bad_head += 1
                    discarded += 1
                p = s + 1
                continue
            end = s + HEADER_LEN + length + CRC_LEN
            if n < end:
                break
            if crc16_modbus(buf[s:end]):
                if s >= acc:
                    bad_crc += 1
                    discarded += 1
                p = s + 1
                continue
            good += 1
            item = _decode_reply(ftype, buf[s + HEADER_LEN:end - CRC_LEN])
            if item is None:
                st.unknown_type += 1
            else:
                append(item)
            if end > acc:
                acc = end
            p = s + 1
        self._buf = buf[p:]
        self._acc = acc - p if acc > p else 0
        st.frames_good += good
        st.bad_checksum += bad_crc
        st.bad_header += bad_head
        st.bytes_discarded += discarded
        return out
