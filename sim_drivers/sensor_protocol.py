"""The sensor sub's serial protocol: frames, CRC-16/MODBUS, commands and replies.

One framing carries everything in both directions, so a host needs a single parser and can
resynchronise anywhere (``docs/sensor-sub-protocol.md`` is the contract; this module is the
simulator's implementation of it)::

    A5 5A | type u8 | len u8 | payload (len bytes) | crc u16 LE over sync..payload

All multi-byte fields are little-endian.  The data frame's payload is 40 bytes; command and
reply payloads start with a host-chosen token that the reply echoes.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np
from numpy.typing import ArrayLike

SYNC = b"\xa5\x5a"
HEADER_LEN = 4  # sync (2), type, len
CRC_LEN = 2
MAX_PAYLOAD = 64
BAUD = 115200
ALLOWED_RATES_HZ = (1, 5, 10, 20, 50, 100)
PROTOCOL_VERSION = 1

G_LSB_MS2 = 1e-6  # m/s² per count of Gx, Gy, Gz (int32)
B_LSB_UT = 1e-3  # µT per count of Bx, By, Bz (int32): 1 nT
TEMP_LSB_C = 0.01  # °C per count of the temperature (int16)


class FrameType(IntEnum):
    """Frame types: host→device commands are 0x10–0x1F; device→host is 0x01 and ≥ 0x80."""

    DATA = 0x01
    PING = 0x10
    IDENTIFY = 0x11
    START = 0x12
    STOP = 0x13
    SET_RATE = 0x14
    PONG = 0x90
    IDENTITY = 0x91
    STARTED = 0x92
    STOPPED = 0x93
    RATE_SET = 0x94
    ERROR = 0xE0


COMMANDS = (FrameType.PING, FrameType.IDENTIFY, FrameType.START, FrameType.STOP,
            FrameType.SET_RATE)
STATE_REPLIES = (FrameType.PONG, FrameType.STARTED, FrameType.STOPPED, FrameType.RATE_SET)


class Status(IntFlag):
    """Bits of a data frame's status word."""

    WARMING_UP = 0x0001  # temperature more than 0.5 °C from its settled value
    MAG_OVERRANGE = 0x0002  # a magnetometer axis clipped at its range
    ACCEL_OVERRANGE = 0x0004  # an accelerometer axis clipped at its range
    RATE_CHANGED = 0x0008  # first frame at a new output rate
    STREAM_START = 0x0010  # first frame after START


class ErrorCode(IntEnum):
    UNKNOWN_COMMAND = 0x01
    BAD_LENGTH = 0x02
    INVALID_RATE = 0x03


_DATA = struct.Struct("<IQiiiiiihH")
_STATE = struct.Struct("<BBHI")
_IDENTITY = struct.Struct("<B16s12s8sB")
_ERROR = struct.Struct("<BBB")
_SET_RATE = struct.Struct("<BH")

PAYLOAD_LEN: Mapping[int, int] = {
    FrameType.DATA: _DATA.size, FrameType.PING: 1, FrameType.IDENTIFY: 1,
    FrameType.START: 1, FrameType.STOP: 1, FrameType.SET_RATE: _SET_RATE.size,
    FrameType.PONG: _STATE.size, FrameType.STARTED: _STATE.size,
    FrameType.STOPPED: _STATE.size, FrameType.RATE_SET: _STATE.size,
    FrameType.IDENTITY: _IDENTITY.size, FrameType.ERROR: _ERROR.size,
}
DATA_FRAME_LEN = HEADER_LEN + _DATA.size + CRC_LEN  # 46 bytes


# --- CRC-16/MODBUS -------------------------------------------------------------------

def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF, no final xor); check 0x4B37."""
    table = _CRC_TABLE
    for byte in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


# --- frames --------------------------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """A frame whose CRC held: its type byte and payload."""

    type: int
    payload: bytes


def encode_frame(frame_type: int, payload: bytes = b"") -> bytes:
    """Sync, type, length, payload and the CRC over all of those."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = SYNC + bytes((frame_type, len(payload))) + payload
    return body + crc16_modbus(body).to_bytes(2, "little")


@dataclass(frozen=True)
class DataFrame:
    """One sample in engineering units (decoded from the integer counts)."""

    seq: int
    t_us: int
    g_ms2: tuple[float, float, float]
    b_uT: tuple[float, float, float]
    temp_c: float
    status: Status


def encode_data(seq: int, t_us: int, g_ms2: ArrayLike, b_uT: ArrayLike, temp_c: float,
                status: int = 0) -> bytes:
    """One data frame; values are rounded to the protocol's counts."""
    return encode_data_batch(seq, [t_us], np.reshape(g_ms2, (1, 3)),
                             np.reshape(b_uT, (1, 3)), [temp_c], [status])[0]


def encode_data_batch(seq0: int, t_us: ArrayLike, g_ms2: ArrayLike, b_uT: ArrayLike,
                      temp_c: ArrayLike, status: ArrayLike) -> list[bytes]:
    """Consecutive data frames (seq0, seq0 + 1, … wrapping at 2³²), rounded in one go."""
    g = np.rint(np.asarray(g_ms2, float) / G_LSB_MS2).astype(np.int64)
    b = np.rint(np.asarray(b_uT, float) / B_LSB_UT).astype(np.int64)
    temp = np.rint(np.asarray(temp_c, float) / TEMP_LSB_C).astype(np.int64)
    g, b = np.clip(g, -2**31, 2**31 - 1), np.clip(b, -2**31, 2**31 - 1)
    temp = np.clip(temp, -2**15, 2**15 - 1)
    head = SYNC + bytes((FrameType.DATA, _DATA.size))
    frames = []
    for k, (t, gk, bk, tk, sk) in enumerate(zip(np.asarray(t_us, np.int64).tolist(),
                                                g.tolist(), b.tolist(), temp.tolist(),
                                                np.asarray(status, np.int64).tolist(),
                                                strict=True)):
        body = head + _DATA.pack((seq0 + k) % 2**32, t, *gk, *bk, tk, sk)
        frames.append(body + crc16_modbus(body).to_bytes(2, "little"))
    return frames


def decode_data(payload: bytes) -> DataFrame:
    seq, t_us, gx, gy, gz, bx, by, bz, temp, status = _DATA.unpack(payload)
    return DataFrame(seq, t_us, (gx * G_LSB_MS2, gy * G_LSB_MS2, gz * G_LSB_MS2),
                     (bx * B_LSB_UT, by * B_LSB_UT, bz * B_LSB_UT), temp * TEMP_LSB_C,
                     Status(status))


# --- commands and replies ------------------------------------------------------------

def encode_command(command: FrameType, token: int = 0, rate_hz: int | None = None) -> bytes:
    """A host→device command frame; SET_RATE needs ``rate_hz``."""
    if command == FrameType.SET_RATE:
        if rate_hz is None:
            raise ValueError("SET_RATE needs rate_hz")
        return encode_frame(command, _SET_RATE.pack(token & 0xFF, rate_hz))
    return encode_frame(command, bytes((token & 0xFF,)))


@dataclass(frozen=True)
class StateReply:
    """The reply to PING, START, STOP and SET_RATE: the device's state after the command.

    ``next_seq`` is the sequence number the next sampled frame will carry, so after STOP a
    host knows exactly how many frames were sampled, trailing drops included.
    """

    type: FrameType
    token: int
    streaming: bool
    rate_hz: int
    next_seq: int


def encode_state(reply: FrameType, token: int, streaming: bool, rate_hz: int,
                 next_seq: int) -> bytes:
    return encode_frame(reply, _STATE.pack(token & 0xFF, int(streaming), rate_hz,
                                           next_seq % 2**32))


def decode_state(frame: Frame) -> StateReply:
    token, streaming, rate, next_seq = _STATE.unpack(frame.payload)
    return StateReply(FrameType(frame.type), token, bool(streaming), rate, next_seq)


@dataclass(frozen=True)
class Identity:
    """What IDENTIFY reports; fields are ASCII, NUL-padded to 16/12/8 bytes on the wire."""

    model: str = "MAGSUB-3X"
    serial: str = "SIM-000000"
    firmware: str = "1.0.0"
    protocol_version: int = PROTOCOL_VERSION


def encode_identity(token: int, ident: Identity) -> bytes:
    return encode_frame(FrameType.IDENTITY, _IDENTITY.pack(
        token & 0xFF, ident.model.encode("ascii"), ident.serial.encode("ascii"),
        ident.firmware.encode("ascii"), ident.protocol_version))


def decode_identity(frame: Frame) -> tuple[int, Identity]:
    token, model, serial, firmware, version = _IDENTITY.unpack(frame.payload)

    def text(raw: bytes) -> str:
        return raw.rstrip(b"\0").decode("ascii")

    return token, Identity(text(model), text(serial), text(firmware), version)


@dataclass(frozen=True)
class ErrorReply:
    token: int
    command: int
    code: ErrorCode


def encode_error(token: int, command: int, code: ErrorCode) -> bytes:
    return encode_frame(FrameType.ERROR, _ERROR.pack(token & 0xFF, command & 0xFF, code))


def decode_error(frame: Frame) -> ErrorReply:
    token, command, code = _ERROR.unpack(frame.payload)
    return ErrorReply(token, command, ErrorCode(code))


# --- stream parser -------------------------------------------------------------------

class FrameParser:
    """Incremental parser with resynchronisation: feed bytes, get frames whose CRC held.

    After a bad header or CRC it drops one byte and scans for the next sync, never the whole
    claimed length, because a corrupted length byte must not swallow the next good frame.
    ``strict`` also rejects known types whose length is wrong before waiting for the CRC
    (what a host should do); the device parses leniently so it can answer BAD_LENGTH.
    """

    def __init__(self, strict: bool = True) -> None:
        self._buf = bytearray()
        self.strict = strict
        self.crc_errors = 0
        self.bad_headers = 0
        self.bytes_skipped = 0  # bytes not part of any good frame

    def feed(self, data: bytes) -> list[Frame]:
        self._buf += data
        frames: list[Frame] = []
        buf = self._buf
        while True:
            start = buf.find(SYNC)
            if start < 0:
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self.bytes_skipped += len(buf) - keep
                del buf[:len(buf) - keep]
                return frames
            self.bytes_skipped += start
            del buf[:start]
            if len(buf) < HEADER_LEN:
                return frames
            ftype, length = buf[2], buf[3]
            expected = PAYLOAD_LEN.get(ftype)
            if length > MAX_PAYLOAD or (self.strict and expected not in (None, length)):
                self._reject()
                self.bad_headers += 1
                continue
            end = HEADER_LEN + length
            if len(buf) < end + CRC_LEN:
                return frames
            if crc16_modbus(buf[:end]) != int.from_bytes(buf[end:end + CRC_LEN], "little"):
                self._reject()
                self.crc_errors += 1
                continue
            frames.append(Frame(ftype, bytes(buf[HEADER_LEN:end])))
            del buf[:end + CRC_LEN]

    def _reject(self) -> None:
        del self._buf[:1]
        self.bytes_skipped += 1
