"""The simulated sensor sub's side of its serial protocol: encoders, replies, command parser.

The wire format itself (frame types, status bits, error codes, payload layouts, scales and
the CRC) is defined once, in ``drivers/sensor_frames.py``, and re-exported here, so the
simulator and the host driver cannot disagree about it (``docs/sensor-sub-protocol.md`` is
the contract; ``tests/drivers/test_protocol_definitions.py`` pins the shared definitions to it)::

    A5 5A | type u8 | len u8 | payload (len bytes) | crc u16 LE over sync..payload

What stays here is the device's own behaviour: counts that saturate instead of overflowing,
a vectorised batch encoder (the simulator's fast path), the replies it sends, and a lenient
parser for the commands it receives.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from drivers.sensor_frames import (
    ALLOWED_RATES_HZ,
    B_LSB_UT,
    BAUD,
    CAL_COMMANDS,
    CAL_COMMITTED_LAYOUT,
    CAL_DATA_LAYOUT,
    CAL_PROTOCOL_VERSION,
    CAL_WRITTEN_LAYOUT,
    COMMANDS,
    COMMIT_CAL_LAYOUT,
    CRC_LEN,
    DATA_FRAME_LEN,
    DATA_HEADER,
    DATA_LAYOUT,
    ERROR_LAYOUT,
    G_LSB_MS2,
    HEADER_LEN,
    IDENTITY_LAYOUT,
    MAX_PAYLOAD,
    OUTPUT_SET_LAYOUT,
    PAYLOAD_LEN,
    PROTOCOL_VERSION,
    READ_CAL_LAYOUT,
    STATE_LAYOUT,
    STATE_REPLIES,
    SYNC,
    TEMP_LSB_C,
    WRITE_CAL_LAYOUT,
    CalState,
    ErrorCode,
    ErrorReply,
    FrameType,
    OutputMode,
    StateReply,
    Status,
    crc16_modbus,
    encode_command,
    encode_frame,
)

__all__ = [
    "ALLOWED_RATES_HZ", "B_LSB_UT", "BAUD", "CAL_COMMANDS", "CAL_COMMITTED_LAYOUT",
    "CAL_DATA_LAYOUT", "CAL_PROTOCOL_VERSION", "CAL_WRITTEN_LAYOUT", "COMMANDS",
    "COMMIT_CAL_LAYOUT", "CRC_LEN", "DATA_FRAME_LEN", "DATA_LAYOUT", "OUTPUT_SET_LAYOUT",
    "READ_CAL_LAYOUT", "WRITE_CAL_LAYOUT", "CalState", "OutputMode", "encode_cal_committed",
    "encode_cal_data", "encode_cal_written", "encode_output_set",
    "G_LSB_MS2", "HEADER_LEN", "MAX_PAYLOAD", "PAYLOAD_LEN", "PROTOCOL_VERSION",
    "STATE_REPLIES", "SYNC", "TEMP_LSB_C", "DataFrame", "ErrorCode", "ErrorReply", "Frame",
    "FrameParser", "FrameType", "Identity", "StateReply", "Status", "crc16_modbus",
    "decode_data", "decode_error", "decode_identity", "decode_state", "encode_command",
    "encode_data", "encode_data_batch", "encode_error", "encode_frame", "encode_identity",
    "encode_state",
]

_CRC = struct.Struct("<H")
_I32 = (-2**31, 2**31 - 1)
_I16 = (-2**15, 2**15 - 1)


@dataclass(frozen=True)
class Frame:
    """A frame whose CRC held: its type byte and payload."""

    type: int
    payload: bytes


# --- data frames ---------------------------------------------------------------------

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
    """One data frame; values are rounded to the protocol's counts and saturate."""
    return encode_data_batch(seq, [t_us], np.reshape(g_ms2, (1, 3)),
                             np.reshape(b_uT, (1, 3)), [temp_c], [status])[0]


def encode_data_batch(seq0: int, t_us: ArrayLike, g_ms2: ArrayLike, b_uT: ArrayLike,
                      temp_c: ArrayLike, status: ArrayLike) -> list[bytes]:
    """Consecutive data frames (seq0, seq0 + 1, … wrapping at 2³²), rounded in one go.

    Counts beyond a field's range saturate, as a device's would, rather than raising.
    """
    g = np.rint(np.asarray(g_ms2, float) / G_LSB_MS2).astype(np.int64)
    b = np.rint(np.asarray(b_uT, float) / B_LSB_UT).astype(np.int64)
    temp = np.rint(np.asarray(temp_c, float) / TEMP_LSB_C).astype(np.int64)
    g, b, temp = np.clip(g, *_I32), np.clip(b, *_I32), np.clip(temp, *_I16)
    pack, crc_of, head = DATA_LAYOUT.pack, crc16_modbus, DATA_HEADER
    frames = []
    for k, (t, gk, bk, tk, sk) in enumerate(zip(np.asarray(t_us, np.int64).tolist(),
                                                g.tolist(), b.tolist(), temp.tolist(),
                                                np.asarray(status, np.int64).tolist(),
                                                strict=True)):
        body = head + pack((seq0 + k) % 2**32, t, *gk, *bk, tk, sk)
        frames.append(body + _CRC.pack(crc_of(body)))
    return frames


def decode_data(payload: bytes) -> DataFrame:
    seq, t_us, gx, gy, gz, bx, by, bz, temp, status = DATA_LAYOUT.unpack(payload)
    return DataFrame(seq, t_us, (gx * G_LSB_MS2, gy * G_LSB_MS2, gz * G_LSB_MS2),
                     (bx * B_LSB_UT, by * B_LSB_UT, bz * B_LSB_UT), temp * TEMP_LSB_C,
                     Status(status))


# --- replies -------------------------------------------------------------------------

def encode_state(reply: FrameType, token: int, streaming: bool, rate_hz: int,
                 next_seq: int) -> bytes:
    """PONG, STARTED, STOPPED or RATE_SET: the state after the command (``StateReply``)."""
    return encode_frame(reply, STATE_LAYOUT.pack(token & 0xFF, int(streaming), rate_hz,
                                                 next_seq % 2**32))


def decode_state(frame: Frame) -> StateReply:
    token, streaming, rate, next_seq = STATE_LAYOUT.unpack(frame.payload)
    return StateReply(FrameType(frame.type), token, bool(streaming), rate, next_seq)


@dataclass(frozen=True)
class Identity:
    """What IDENTIFY reports; fields are ASCII, NUL-padded to 16/12/8 bytes on the wire."""

    model: str = "MAGSUB-3X"
    serial: str = "SIM-000000"
    firmware: str = "2.0.0"  # "1.0.0" with protocol_version 1: a sub without calibration
    protocol_version: int = PROTOCOL_VERSION


def encode_identity(token: int, ident: Identity) -> bytes:
    return encode_frame(FrameType.IDENTITY, IDENTITY_LAYOUT.pack(
        token & 0xFF, ident.model.encode("ascii"), ident.serial.encode("ascii"),
        ident.firmware.encode("ascii"), ident.protocol_version))


def decode_identity(frame: Frame) -> tuple[int, Identity]:
    token, model, serial, firmware, version = IDENTITY_LAYOUT.unpack(frame.payload)

    def text(raw: bytes) -> str:
        return raw.rstrip(b"\0").decode("ascii")

    return token, Identity(text(model), text(serial), text(firmware), version)


def encode_error(token: int, command: int, code: ErrorCode) -> bytes:
    return encode_frame(FrameType.ERROR, ERROR_LAYOUT.pack(token & 0xFF, command & 0xFF, code))


def decode_error(frame: Frame) -> ErrorReply:
    token, command, code = ERROR_LAYOUT.unpack(frame.payload)
    return ErrorReply(token, command, ErrorCode(code))


def encode_cal_written(token: int, count: int, offset: int, crc32: int) -> bytes:
    return encode_frame(FrameType.CAL_WRITTEN, CAL_WRITTEN_LAYOUT.pack(token & 0xFF, count,
                                                                       offset, crc32))


def encode_cal_committed(token: int, length: int, crc32: int) -> bytes:
    return encode_frame(FrameType.CAL_COMMITTED,
                        CAL_COMMITTED_LAYOUT.pack(token & 0xFF, length, crc32))


def encode_cal_data(token: int, state: CalState, length: int, offset: int,
                    data: bytes) -> bytes:
    """CAL_DATA: ``data`` from ``offset`` (empty unless the block is valid)."""
    return encode_frame(FrameType.CAL_DATA, CAL_DATA_LAYOUT.pack(
        token & 0xFF, state, length, offset if data else 0, len(data), data))


def encode_output_set(token: int, mode: int, crc32: int) -> bytes:
    return encode_frame(FrameType.OUTPUT_SET, OUTPUT_SET_LAYOUT.pack(token & 0xFF, mode, crc32))


# --- stream parser -------------------------------------------------------------------

class FrameParser:
    """Incremental parser with resynchronisation: feed bytes, get frames whose CRC held.

    After a bad header or CRC it drops one byte and scans for the next sync, never the whole
    claimed length, because a corrupted length byte must not swallow the next good frame.
    After a good frame it scans on from the frame's second byte: a frame that overlaps it (a
    byte lost on the line) is still found; candidates inside a good frame are not counted as
    errors.  ``strict`` also rejects known types whose length is wrong before waiting for the
    CRC (what a host should do); the device parses leniently so it can answer BAD_LENGTH.
    ``lookahead`` (the device's mode): a candidate still waiting for the bytes its length
    claims is given up as soon as a complete frame whose CRC holds starts after it, so a
    false header cannot make the device sit on the next command until more bytes come.
    """

    def __init__(self, strict: bool = True, lookahead: bool = False) -> None:
        self._buf = bytearray()
        self._acc = 0  # bytes at the front of _buf that belong to a good frame already
        self.strict = strict
        self.lookahead = lookahead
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
                self._skip(len(buf) - keep)
                return frames
            self._skip(start)
            if len(buf) < HEADER_LEN:
                return frames
            length = self._header_ok(buf, 0)
            if length is None:
                self._reject()
                self.bad_headers += self._counted
                continue
            end = HEADER_LEN + length
            if len(buf) < end + CRC_LEN:
                if self.lookahead and self._complete_frame_after(buf):
                    self._reject()  # a false header: the real frame after it goes first
                    self.bad_headers += self._counted
                    continue
                return frames
            if crc16_modbus(buf[:end + CRC_LEN]):  # over a frame and its CRC the residue is 0
                self._reject()
                self.crc_errors += self._counted
                continue
            frames.append(Frame(buf[2], bytes(buf[HEADER_LEN:end])))
            self._acc = max(self._acc, end + CRC_LEN)
            self._skip(1)  # scan on inside it: a frame may overlap this one

    def _header_ok(self, buf: bytearray, at: int) -> int | None:
        """The payload length if the header at ``at`` is plausible, else None."""
        ftype, length = buf[at + 2], buf[at + 3]
        expected = PAYLOAD_LEN.get(ftype)
        if length > MAX_PAYLOAD or (self.strict and expected not in (None, length)):
            return None
        return length

    def _complete_frame_after(self, buf: bytearray) -> bool:
        """Whether a complete frame whose CRC holds starts after the first byte."""
        at = buf.find(SYNC, 1)
        while 0 < at <= len(buf) - HEADER_LEN:
            length = self._header_ok(buf, at)
            end = at + HEADER_LEN + (length or 0) + CRC_LEN
            if length is not None and end <= len(buf) and not crc16_modbus(buf[at:end]):
                return True
            at = buf.find(SYNC, at + 1)
        return False

    @property
    def _counted(self) -> int:
        """1 if the candidate at the front lies outside every good frame (an error), else 0."""
        return 1 if self._acc == 0 else 0

    def _skip(self, n: int) -> None:
        """Drop ``n`` bytes; those not in a good frame count as skipped."""
        self.bytes_skipped += max(n - self._acc, 0)
        self._acc = max(self._acc - n, 0)
        del self._buf[:n]

    def _reject(self) -> None:
        self._skip(1)
