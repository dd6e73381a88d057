"""The sensor sub's calibration block (``docs/sensor-sub-protocol.md``, protocol version 2).

The block is what WRITE_CAL moves into the sub in chunks and READ_CAL reads back: a fixed
layout of binary64 coefficients, the serial it is for, the calibration run and certificate
it comes from, and its CRC-32.  It is a protocol definition, shared by the host (which
builds and checks blocks) and the simulated sub (which checks, stores and applies them), so
neither can read the layout differently from the other.

CRC-32 is CRC-32/ISO-HDLC (``zlib.crc32``: reflected 0xEDB88320, init and final XOR
0xFFFFFFFF); the check value of ASCII ``123456789`` is ``0xCBF43926``.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from dataclasses import dataclass, replace
from enum import IntFlag

from drivers.sensor_frames import CAL_CHUNK

FORMAT_VERSION = 1  # the block layout below
THERMAL_TERMS = 3 + 3 + 1  # db/dT, dk/dT, t_ref
BINARY32_REL = 2.0**-24  # a binary64 value rounded to binary32 moves by at most this, relative

# format, flags, length, K (9), b (3), t_ref, db/dT (3), dk/dT (3), serial, run, certificate
BODY_LAYOUT = struct.Struct("<BBH9d3dd3d3d12s16s24s")
CRC_LAYOUT = struct.Struct("<I")
BLOCK_LEN = BODY_LAYOUT.size + CRC_LAYOUT.size  # 212
TEXT_FIELDS = {"serial": 12, "run_uid": 16, "certificate": 24}  # ASCII, NUL-padded


class BlockFlag(IntFlag):
    THERMAL = 0x01  # the thermal terms apply (else they are 0 and ignored)
    BINARY32 = 0x02  # set by the sub: it stores the values as binary32 (these are widened)


class CalBlockError(ValueError):
    """Bytes that are not a valid calibration block (the reason in one line)."""


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32/ISO-HDLC; ``b"123456789"`` → 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


@dataclass(frozen=True)
class CalBlock:
    """One calibration as the sub holds it: B = K diag(1 + k_T dT)(m − b − b_T dT)."""

    K: tuple[float, ...]  # 9 values, row-major (K_ij: output axis i, raw axis j)
    b: tuple[float, float, float]  # µT
    serial: str
    run_uid: str
    certificate: str = ""  # "" when loaded from a calibration run without a certificate
    t_ref_c: float | None = None  # None: no thermal terms
    db_dT_uT_per_c: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dk_dT_per_c: tuple[float, float, float] = (0.0, 0.0, 0.0)
    binary32: bool = False  # the sub stored it as binary32

    @property
    def thermal(self) -> bool:
        return self.t_ref_c is not None

    def values(self) -> tuple[float, ...]:
        """Every coefficient in block order (K, b, t_ref, db/dT, dk/dT)."""
        return (*self.K, *self.b, self.t_ref_c or 0.0, *self.db_dT_uT_per_c,
                *self.dk_dT_per_c)

    def encode(self) -> bytes:
        """The block's bytes, its CRC-32 last."""
        if len(self.K) != 9 or len(self.b) != 3:
            raise CalBlockError("a block needs 9 values of K and 3 of b")
        if not all(math.isfinite(v) for v in self.values()):
            raise CalBlockError("a coefficient is not finite")
        flags = (BlockFlag.THERMAL if self.thermal else 0) | \
            (BlockFlag.BINARY32 if self.binary32 else 0)
        texts = [_ascii(_block_text(name, getattr(self, name), size), size, name)
                 for name, size in TEXT_FIELDS.items()]
        body = BODY_LAYOUT.pack(FORMAT_VERSION, int(flags), BLOCK_LEN, *self.values(), *texts)
        return body + CRC_LAYOUT.pack(crc32(body))

    def as_binary32(self) -> CalBlock:
        """The block as a sub with binary32 storage keeps it: every value rounded."""
        def r(values: tuple[float, ...]) -> tuple[float, ...]:
            return struct.unpack(f"<{len(values)}f", struct.pack(f"<{len(values)}f", *values))
        return replace(self, K=r(self.K), b=r(self.b),  # type: ignore[arg-type]
                       t_ref_c=None if self.t_ref_c is None else r((self.t_ref_c,))[0],
                       db_dT_uT_per_c=r(self.db_dT_uT_per_c),  # type: ignore[arg-type]
                       dk_dT_per_c=r(self.dk_dT_per_c), binary32=True)  # type: ignore[arg-type]

    def matches(self, other: CalBlock) -> bool:
        """``other`` (read back) is this block: bit for bit, or, when the sub stores binary32,
        every value within binary32 rounding of this one and the texts equal."""
        if (self.serial, self.run_uid, self.certificate, self.thermal) != \
                (other.serial, other.run_uid, other.certificate, other.thermal):
            return False
        if not other.binary32:
            return self.encode() == other.encode()
        return all(abs(a - c) <= BINARY32_REL * abs(a) for a, c in
                   zip(self.values(), other.values(), strict=True))


def block_crc(block: bytes) -> int:
    """The CRC-32 a block carries (its last 4 bytes)."""
    return CRC_LAYOUT.unpack_from(block, len(block) - CRC_LAYOUT.size)[0]


def decode(block: bytes) -> CalBlock:
    """The block in ``block``, checked: length, format version, CRC-32, finite values."""
    if len(block) != BLOCK_LEN:
        raise CalBlockError(f"a block is {BLOCK_LEN} bytes, not {len(block)}")
    body = block[:BODY_LAYOUT.size]
    if crc32(body) != block_crc(block):
        raise CalBlockError(f"CRC-32 {crc32(body):08X} ≠ {block_crc(block):08X} stored")
    fields = BODY_LAYOUT.unpack(body)
    version, flags, length = fields[:3]
    if version != FORMAT_VERSION or length != BLOCK_LEN:
        raise CalBlockError(f"format {version}, length {length}: this is format "
                            f"{FORMAT_VERSION}, {BLOCK_LEN} bytes")
    v = fields[3:3 + 9 + 3 + THERMAL_TERMS]
    if not all(math.isfinite(x) for x in v):
        raise CalBlockError("a coefficient is not finite")
    serial, run_uid, certificate = (_text(t) for t in fields[-3:])
    if _SHORT_RUN.match(run_uid):
        run_uid = "R-" + run_uid
    thermal = bool(flags & BlockFlag.THERMAL)
    return CalBlock(K=v[:9], b=v[9:12], serial=serial, run_uid=run_uid,  # type: ignore[arg-type]
                    certificate=certificate, t_ref_c=v[12] if thermal else None,
                    db_dT_uT_per_c=v[13:16], dk_dT_per_c=v[16:19],  # type: ignore[arg-type]
                    binary32=bool(flags & BlockFlag.BINARY32))


def chunks(block: bytes, size: int = CAL_CHUNK) -> list[tuple[int, bytes]]:
    """(offset, data) pieces of at most ``size`` bytes, in order: what WRITE_CAL sends."""
    return [(at, block[at:at + size]) for at in range(0, len(block), size)]


def _ascii(text: str, size: int, what: str) -> bytes:
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError:
        raise CalBlockError(f"{what} {text!r} is not ASCII") from None
    if len(raw) > size:
        raise CalBlockError(f"{what} {text!r} is longer than {size} characters")
    return raw


# A run uid with a station code (R-20261222-B2-0001, 18 characters) does not fit the 16 of
# the block: it is stored without its "R-" (20261222-B2-0001) and read back with it.  A
# code of 3 to 6 characters still does not fit and is refused when the block is built.
_SHORT_RUN = re.compile(r"^[0-9]{8}-[A-Z0-9]{1,6}-[0-9]{4,}$")


def _block_text(name: str, text: str, size: int) -> str:
    if name == "run_uid" and len(text) > size and text.startswith("R-"):
        return text[2:]
    return text


def _text(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("ascii", errors="replace")
