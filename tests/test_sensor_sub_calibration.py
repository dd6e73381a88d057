"""Protocol version 2, the calibration block: the document's examples and layout against the
shared definitions (``drivers/sensor_frames.py``, ``drivers/sensor_calblock.py``).

The document is parsed, not copied: its hex blocks are compared with frames the code
builds, and its block table with the block layout, so editing one without the other fails.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest

from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf

DOC = (Path(__file__).resolve().parents[1] / "docs" / "sensor-sub-protocol.md").read_text(
    encoding="utf-8")
CAL_SECTION = DOC[DOC.index("## Calibration block (version 2)"):DOC.index("## Example frames")]
EXAMPLE = cb.CalBlock(K=(1.02, 0.01, -0.005, 0.0, 0.98, 0.002, 0.004, -0.003, 1.01),
                      b=(1.5, -2.25, 0.75), serial="SIM-000000", run_uid="R-20261222-0001")
RAW = EXAMPLE.encode()
CRC = cb.block_crc(RAW)


def doc_hex(label: str) -> bytes:
    """The hex block after the bold ``label`` in the calibration section."""
    part = CAL_SECTION[CAL_SECTION.index(f"**{label}**"):]
    found = re.search(r"```text\n(.*?)```", part, re.S)
    assert found, f"no hex block for {label}"
    return bytes.fromhex(found.group(1))


def test_crc32_has_the_documented_check_value() -> None:
    check = re.search(r"`123456789` = `0x([0-9A-F]{8})`", CAL_SECTION)
    assert check and cb.crc32(b"123456789") == int(check.group(1), 16) == 0xCBF43926


def test_the_documented_block_is_the_example_block_and_its_crc() -> None:
    assert doc_hex("Calibration block") == RAW
    assert len(RAW) == cb.BLOCK_LEN == 212
    assert f"`0x{CRC:08X}`" in CAL_SECTION
    assert cb.decode(RAW) == EXAMPLE


def test_the_block_table_is_the_layout() -> None:
    table = CAL_SECTION[CAL_SECTION.index("### The block"):CAL_SECTION.index("### Commands")]
    rows = [ln.split("|")[1:4] for ln in table.splitlines() if re.match(r"\| \d", ln)]
    documented = [(int(off), int(size)) for off, size, _ in rows]
    sizes = [1, 1, 2, 72, 24, 8, 24, 24, 12, 16, 24, 4]
    offsets = [sum(sizes[:k]) for k in range(len(sizes))]
    assert documented == list(zip(offsets, sizes, strict=True))
    assert sum(sizes) == cb.BLOCK_LEN and cb.BODY_LAYOUT.size == offsets[-1]


@pytest.mark.parametrize(("label", "frame"), [
    ("WRITE_CAL command", sf.encode_write_cal(8, 168, RAW[168:])),
    ("CAL_WRITTEN reply", sf.encode_frame(sf.CAL_WRITTEN, sf.CAL_WRITTEN_LAYOUT.pack(
        8, 44, 168, cb.crc32(RAW[168:])))),
    ("COMMIT_CAL command", sf.encode_commit_cal(9, 212, CRC)),
    ("CAL_COMMITTED reply", sf.encode_frame(sf.CAL_COMMITTED,
                                            sf.CAL_COMMITTED_LAYOUT.pack(9, 212, CRC))),
    ("ERROR reply", sf.encode_frame(sf.ERROR, sf.ERROR_LAYOUT.pack(
        9, sf.COMMIT_CAL, sf.ErrorCode.CAL_STAGE))),
    ("READ_CAL command", sf.encode_read_cal(10, 0, 56)),
    ("CAL_DATA reply", sf.encode_frame(sf.CAL_DATA, sf.CAL_DATA_LAYOUT.pack(
        10, sf.CalState.NONE, 0, 0, 0, b""))),
    ("SET_OUTPUT command", sf.encode_set_output(11, sf.OutputMode.CORRECTED)),
    ("OUTPUT_SET reply", sf.encode_frame(sf.OUTPUT_SET, sf.OUTPUT_SET_LAYOUT.pack(11, 1, CRC))),
])
def test_the_documented_frames_are_the_codes(label: str, frame: bytes) -> None:
    assert doc_hex(label) == frame


def test_the_host_parser_decodes_the_documented_replies() -> None:
    replies = sf.FrameParser().feed(b"".join(doc_hex(label) for label in (
        "CAL_WRITTEN reply", "CAL_COMMITTED reply", "ERROR reply", "CAL_DATA reply",
        "OUTPUT_SET reply")))
    assert replies == [sf.CalWrittenReply(8, 44, 168, cb.crc32(RAW[168:])),
                       sf.CalCommittedReply(9, 212, CRC),
                       sf.ErrorReply(9, sf.COMMIT_CAL, sf.ErrorCode.CAL_STAGE),
                       sf.CalDataReply(10, sf.CalState.NONE, 0, 0, b""),
                       sf.OutputSetReply(11, 1, CRC)]


def test_a_block_round_trips_and_every_corruption_is_caught() -> None:
    thermal = cb.CalBlock(K=EXAMPLE.K, b=EXAMPLE.b, serial="S1", run_uid="R-1",
                          certificate="MB-2026-0001", t_ref_c=25.0,
                          db_dT_uT_per_c=(0.01, -0.02, 0.0), dk_dT_per_c=(1e-5, 0.0, -2e-5))
    assert cb.decode(thermal.encode()) == thermal
    for at in (0, 4, 100, 190, 208):
        bad = bytearray(RAW)
        bad[at] ^= 0x10
        with pytest.raises(cb.CalBlockError):
            cb.decode(bytes(bad))
    with pytest.raises(cb.CalBlockError, match="not finite"):
        cb.CalBlock(K=(float("nan"),) * 9, b=(0.0,) * 3, serial="S", run_uid="R").encode()
    with pytest.raises(cb.CalBlockError, match="longer"):
        cb.CalBlock(K=EXAMPLE.K, b=EXAMPLE.b, serial="S" * 13, run_uid="R").encode()


def test_binary32_storage_moves_each_value_within_the_stated_bound() -> None:
    stored = EXAMPLE.as_binary32()
    assert stored.binary32 and cb.decode(stored.encode()) == stored
    assert EXAMPLE.matches(stored) and EXAMPLE.matches(cb.decode(RAW))
    for a, c in zip(EXAMPLE.values(), stored.values(), strict=True):
        assert abs(a - c) <= cb.BINARY32_REL * abs(a)
        assert struct.unpack("<f", struct.pack("<f", a))[0] == c
    other = cb.CalBlock(K=EXAMPLE.K, b=(1.5, -2.25, 0.7500001), serial=EXAMPLE.serial,
                        run_uid=EXAMPLE.run_uid)
    assert not EXAMPLE.matches(other) and not EXAMPLE.matches(other.as_binary32())


def test_chunks_cover_the_block_at_the_documented_boundaries() -> None:
    pieces = cb.chunks(RAW)
    assert [(at, len(data)) for at, data in pieces] == [(0, 56), (56, 56), (112, 56), (168, 44)]
    assert b"".join(data for _, data in pieces) == RAW
