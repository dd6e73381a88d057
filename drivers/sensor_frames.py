"""Host-side frame codec for the sensor sub (``docs/sensor-sub-protocol.md``, version 1).

Written from the protocol document alone, independent of the simulator's code, so the tests
that run the two against each other check the documented layout.

The parser is incremental (bytes in, decoded items out, any chunking gives the same result)
and resynchronises exactly as the document prescribes: scan for ``A5 5A``, check the length,
verify the CRC, and on any failure drop **one** byte and rescan.  It is fast because the CRC
is computed a 16-bit word at a time from a 65 536-entry table (21 lookups per data frame
instead of 44 bit-serial bytes), the data header's CRC state is precomputed, and the fields
come out of one ``struct.Struct.unpack_from`` per frame (see ``benchmarks/frame_parser.py``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

SYNC = b"\xa5\x5a"
HEADER_LEN = 4  # sync (2), type, len
CRC_LEN = 2
MAX_PAYLOAD = 64
DATA_PAYLOAD_LEN = 40
DATA_FRAME_LEN = HEADER_LEN + DATA_PAYLOAD_LEN + CRC_LEN  # 46

G_LSB_MS2 = 1e-6  # m/s² per count
B_LSB_UT = 1e-3  # µT per count (1 nT)
TEMP_LSB_C = 0.01  # °C per count

# frame types
DATA = 0x01
PING, IDENTIFY, START, STOP, SET_RATE = 0x10, 0x11, 0x12, 0x13, 0x14
PONG, IDENTITY, STARTED, STOPPED, RATE_SET = 0x90, 0x91, 0x92, 0x93, 0x94
ERROR = 0xE0
STATE_REPLIES = frozenset((PONG, STARTED, STOPPED, RATE_SET))

PAYLOAD_LEN: dict[int, int] = {
    DATA: DATA_PAYLOAD_LEN, PING: 1, IDENTIFY: 1, START: 1, STOP: 1, SET_RATE: 3,
    PONG: 8, IDENTITY: 38, STARTED: 8, STOPPED: 8, RATE_SET: 8, ERROR: 3,
}

# status bits
WARMING_UP, MAG_OVERRANGE, ACCEL_OVERRANGE = 0x0001, 0x0002, 0x0004
RATE_CHANGED, STREAM_START = 0x0008, 0x0010

ERROR_NAMES = {0x01: "UNKNOWN_COMMAND", 0x02: "BAD_LENGTH", 0x03: "INVALID_RATE"}
COMMAND_NAMES = {PING: "PING", IDENTIFY: "IDENTIFY", START: "START", STOP: "STOP",
                 SET_RATE: "SET_RATE"}

_DATA = struct.Struct("<IQiiiiiihH")  # seq, t_us, G (3), B (3), temp, status
_DATA_WORDS = struct.Struct("<21H")  # payload (20 words) and the CRC, after the header
_STATE = struct.Struct("<BBHI")  # token, streaming, rate, next_seq
_IDENTITY = struct.Struct("<B16s12s8sB")
_ERROR = struct.Struct("<BBB")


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


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS (reflected 0xA001, init 0xFFFF, no final xor); ``b"123456789"`` → 0x4B37."""
    table, t8 = _T16, _T8
    data = bytes(data)
    n = len(data) & ~1
    for w in struct.unpack_from(f"<{n // 2}H", data):
        crc = table[crc ^ w]
    if n < len(data):
        crc = (crc >> 8) ^ t8[(crc ^ data[-1]) & 0xFF]
    return crc


_DATA_HEADER = SYNC + bytes((DATA, DATA_PAYLOAD_LEN))
_DATA_HEADER_CRC = crc16_modbus(_DATA_HEADER)  # the CRC state after every data header


def encode_frame(frame_type: int, payload: bytes = b"") -> bytes:
    """Sync, type, length, payload, CRC (low byte first)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = SYNC + bytes((frame_type, len(payload))) + payload
    return body + struct.pack("<H", crc16_modbus(body))


def encode_command(command: int, token: int, rate_hz: int | None = None) -> bytes:
    """A host→device command; SET_RATE carries ``rate_hz`` as u16."""
    if command == SET_RATE:
        if rate_hz is None or not 0 <= rate_hz <= 0xFFFF:
            raise ValueError("SET_RATE needs a rate_hz in 0..65535")
        return encode_frame(SET_RATE, struct.pack("<BH", token & 0xFF, rate_hz))
    return encode_frame(command, bytes((token & 0xFF,)))


def encode_data(seq: int, t_us: int, g_ms2: tuple[float, float, float],
                m_uT: tuple[float, float, float], temp_c: float, status: int = 0) -> bytes:
    """One data frame, values rounded to counts (for tests and benchmarks)."""
    counts = [round(v / G_LSB_MS2) for v in g_ms2] + [round(v / B_LSB_UT) for v in m_uT]
    body = _DATA_HEADER + _DATA.pack(seq % 2**32, t_us, *counts, round(temp_c / TEMP_LSB_C),
                                     status)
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


Reply = StateReply | IdentityReply | ErrorReply
Item = DataFrame | Reply


def _text(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("ascii", errors="replace")


def _decode_reply(ftype: int, payload: bytes) -> Reply | None:
    if ftype in STATE_REPLIES:
        token, streaming, rate, next_seq = _STATE.unpack(payload)
        return StateReply(ftype, token, bool(streaming), rate, next_seq)
    if ftype == IDENTITY:
        token, model, serial, firmware, version = _IDENTITY.unpack(payload)
        return IdentityReply(token, _text(model), _text(serial), _text(firmware), version)
    if ftype == ERROR:
        return ErrorReply(*_ERROR.unpack(payload))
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
    corrupted length byte can never swallow the good frame after it.  The result does not
    depend on how the stream is cut into chunks.
    """

    def __init__(self) -> None:
        self._buf = b""
        self.stats = ParserStats()

    def discard_pending(self) -> None:
        """Forget a partial frame (the line it came from is gone); its bytes are discarded."""
        self.stats.bytes_discarded += len(self._buf)
        self._buf = b""

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        out: list[Item] = []
        st = self.stats
        n = len(buf)
        find, t16 = buf.find, _T16
        unpack_words, unpack_data = _DATA_WORDS.unpack_from, _DATA.unpack_from
        data_crc0, append = _DATA_HEADER_CRC, out.append
        good = discarded = bad_crc = bad_head = 0
        p = 0  # everything before p is consumed
        while True:
            s = find(SYNC, p)
            if s < 0:
                keep = n - 1 if n > p and buf[n - 1] == 0xA5 else n  # half a sync at the end
                discarded += keep - p
                p = keep
                break
            discarded += s - p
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
                    bad_crc += 1
                    discarded += 1
                    p = s + 1
                    continue
                seq, t_us, gx, gy, gz, bx, by, bz, temp, status = unpack_data(buf, s + 4)
                append(DataFrame(seq, t_us, (gx * 1e-6, gy * 1e-6, gz * 1e-6),
                                 (bx * 1e-3, by * 1e-3, bz * 1e-3), temp * 0.01, status))
                good += 1
                p = s + DATA_FRAME_LEN
                continue
            expected = PAYLOAD_LEN.get(ftype)
            if length > MAX_PAYLOAD or expected not in (None, length):
                bad_head += 1
                discarded += 1
                p = s + 1
                continue
            end = s + HEADER_LEN + length
            if n < end + CRC_LEN:
                break
            if crc16_modbus(buf[s:end + CRC_LEN]):
                bad_crc += 1
                discarded += 1
                p = s + 1
                continue
            good += 1
            item = _decode_reply(ftype, buf[s + HEADER_LEN:end])
            if item is None:
                st.unknown_type += 1
            else:
                append(item)
            p = end + CRC_LEN
        self._buf = buf[p:]
        st.frames_good += good
        st.bad_checksum += bad_crc
        st.bad_header += bad_head
        st.bytes_discarded += discarded
        return out
