"""Known answers for the protocol definitions the driver and the simulator share.

``drivers/sensor_frames.py`` (frame layout, CRC) and ``drivers/register_map.py`` with
``drivers/maps/magbench-v1.toml`` (register table) are used by both sides, so a mistake in
them would no longer show up as a disagreement between driver and simulator.  These tests
pin them to the documents instead: the CRC's published check value, the example frames and
layout tables of ``docs/sensor-sub-protocol.md``, and every table of
``docs/turntable-modbus.md`` that says where a register is or what its values mean.  The
documents are parsed, not copied, so editing a table without the code (or the reverse)
fails here.
"""

from __future__ import annotations

import asyncio
import random
import re
import struct
from collections.abc import Iterable
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.framer import FramerRTU

from drivers import sensor_frames as sf
from drivers.register_map import DEFAULT_MAP_PATH, Field, RegisterMap, load_map
from sim_drivers import sensor_protocol as sp
from sim_drivers.clock import SimClock
from sim_drivers.motion import MotionModel
from sim_drivers.turntable_server import TurntableSimulator

DOCS = Path(__file__).resolve().parents[2] / "docs"
SENSOR_DOC = (DOCS / "sensor-sub-protocol.md").read_text(encoding="utf-8")
TABLE_DOC = (DOCS / "turntable-modbus.md").read_text(encoding="utf-8")


# --- reading the documents ------------------------------------------------------------------


def section(doc: str, heading: str) -> str:
    """The text under a markdown heading that starts with ``heading``, up to the next one."""
    m = re.search(rf"^(#+) {re.escape(heading)}.*$", doc, re.M)
    assert m, f"no heading {heading!r}"
    level = len(m.group(1))
    end = re.compile(rf"^#{{1,{level}}} ", re.M).search(doc, m.end())
    return doc[m.end():end.start() if end else len(doc)]


def table_after(text: str, marker: str) -> list[list[str]]:
    """The body rows of the first table after the line containing ``marker``, cells stripped
    of spaces and backticks."""
    lines = text[text.index(marker):].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start + 2:]:  # after the header and the |---| line
        if not ln.startswith("|"):
            break
        cells = re.split(r"(?<!\\)\|", ln.strip()[1:-1])  # "\|" is a pipe inside a cell
        rows.append([c.strip().strip("`") for c in cells])
    assert rows, f"empty table after {marker!r}"
    return rows


def span(cell: str) -> tuple[int, int]:
    """``"5–6"`` → (5, 2), ``"8"`` → (8, 1): first address and register count."""
    lo, _, hi = cell.partition("–")
    return int(lo), int(hi or lo) - int(lo) + 1


# --- CRC-16/MODBUS ---------------------------------------------------------------------------


def test_crc_has_the_published_check_value_sent_low_byte_first() -> None:
    check = re.search(r"`123456789` = `0x([0-9A-F]{4})`, sent as `([0-9A-F ]+)`", SENSOR_DOC)
    assert check, "the check value sentence in docs/sensor-sub-protocol.md"
    assert sf.crc16_modbus(b"123456789") == int(check.group(1), 16) == 0x4B37
    assert struct.pack("<H", 0x4B37) == bytes.fromhex(check.group(2)) == b"\x37\x4b"


def test_crc_continues_from_a_state_over_odd_and_even_splits() -> None:
    data = b"123456789"
    for cut in range(len(data) + 1):
        assert sf.crc16_modbus(data[cut:], sf.crc16_modbus(data[:cut])) == 0x4B37
    frame = data + struct.pack("<H", 0x4B37)
    assert sf.crc16_modbus(frame) == 0  # the residue the parsers test
    assert sf.crc16_modbus(bytearray(data)) == sf.crc16_modbus(memoryview(data)) == 0x4B37


def test_crc_agrees_with_pymodbus_rtu_crc_an_independent_implementation() -> None:
    rng = random.Random(8)
    for n in (0, 1, 2, 3, 7, 44, 45, 64, 70, 257):
        data = rng.randbytes(n)
        # pymodbus returns the two bytes as sent, read big-endian
        assert struct.pack(">H", FramerRTU.compute_CRC(data)) == struct.pack(
            "<H", sf.crc16_modbus(data)), n


def test_the_simulator_has_no_crc_or_layout_of_its_own() -> None:
    assert sp.crc16_modbus is sf.crc16_modbus
    assert sp.encode_frame is sf.encode_frame
    assert (sp.FrameType, sp.Status, sp.ErrorCode) == (sf.FrameType, sf.Status, sf.ErrorCode)
    assert sp.PAYLOAD_LEN is sf.PAYLOAD_LEN and sp.DATA_FRAME_LEN == sf.DATA_FRAME_LEN


# --- the sensor-sub frame layout -------------------------------------------------------------


def test_frame_types_and_payload_lengths_are_the_documented_ones() -> None:
    rows = table_after(section(SENSOR_DOC, "Framing"), "| type ")
    documented = {int(code, 16): (name, int(length)) for code, _, name, length in rows}
    assert documented == {int(t): (t.name, sf.PAYLOAD_LEN[t]) for t in sf.FrameType}


def test_data_frame_offsets_sizes_and_types_are_the_documented_ones() -> None:
    rows = table_after(section(SENSOR_DOC, "Data frame"), "| offset ")
    fmt = {"u8": "B", "u16": "H", "i16": "h", "u32": "I", "i32": "i", "u64": "Q"}
    documented = [(int(off) - sf.HEADER_LEN, int(size), fmt[typ])
                  for off, size, typ, name, _ in rows if name not in ("sync", "type", "len", "crc")]
    layout = sf.DATA_LAYOUT.format.lstrip("<")  # one letter per field
    ours = [(struct.calcsize("<" + layout[:k]), struct.calcsize("<" + c), c)
            for k, c in enumerate(layout)]
    assert documented == ours
    assert rows[-1][:2] == [str(sf.DATA_FRAME_LEN - sf.CRC_LEN), str(sf.CRC_LEN)]
    heading = re.search(r"^## Data frame \(type `0x(\w\w)`, (\d+) bytes", SENSOR_DOC, re.M)
    assert heading
    assert (int(heading.group(1), 16), int(heading.group(2))) == (sf.DATA, sf.DATA_FRAME_LEN)


def test_status_bits_and_error_codes_are_the_documented_ones() -> None:
    bits = table_after(section(SENSOR_DOC, "Data frame"), "Status bits")
    assert {name: int(bit, 16) for bit, name, _ in bits} == {s.name: int(s) for s in sf.Status}
    errors = table_after(section(SENSOR_DOC, "Commands and replies"), "| code ")
    assert {name: int(code, 16) for code, name, _ in errors} == {
        c.name: int(c) for c in sf.ErrorCode}


def example(label: str) -> tuple[bytes, dict[str, int], dict[str, str]]:
    """A documented example frame: its bytes, raw field values and meanings, in order."""
    text = section(SENSOR_DOC, "Example frames")
    part = text[text.index(f"**{label}**"):]
    rows = table_after(part, "| field ")
    hexdump = re.search(r"```text\n(.*?)```", part, re.S)
    assert hexdump, f"no hex block for {label}"
    return (bytes.fromhex(hexdump.group(1)), {f: int(raw) for f, raw, _ in rows},
            {f: meaning for f, _, meaning in rows})


def test_the_documented_data_frame_decodes_to_its_listed_values_and_back() -> None:
    raw, fields, meaning = example("Data frame")
    assert len(raw) == sf.DATA_FRAME_LEN and raw[:4] == sf.DATA_HEADER
    assert sf.DATA_LAYOUT.unpack(raw[4:-2]) == tuple(fields.values())
    assert list(fields) == ["seq", "t_us", "Gx", "Gy", "Gz", "Bx", "By", "Bz", "temp", "status"]
    [frame] = sf.FrameParser().feed(raw)  # the driver's parser, CRC checked
    assert isinstance(frame, sf.DataFrame)

    def value(name: str) -> float:
        return float(meaning[name].split()[0])

    assert (frame.seq, frame.t_us, frame.status) == (1000, 50_000_000, sf.WARMING_UP)
    assert frame.t_us / 1e6 == value("t_us")
    assert frame.g_ms2 == pytest.approx([value(k) for k in ("Gx", "Gy", "Gz")], abs=1e-12)
    assert frame.m_uT == pytest.approx([value(k) for k in ("Bx", "By", "Bz")], abs=1e-12)
    assert frame.temp_c == pytest.approx(value("temp"), abs=1e-12)
    assert sf.Status(frame.status).name == meaning["status"]
    args = (frame.seq, frame.t_us, frame.g_ms2, frame.m_uT, frame.temp_c, frame.status)
    assert sf.encode_data(*args) == raw  # the host's encoder
    assert sp.encode_data(*args) == raw  # the simulator's, as it streams


def test_the_documented_set_rate_command_and_its_reply() -> None:
    command, fields, _ = example("SET_RATE command")
    assert sf.encode_command(sf.SET_RATE, fields["token"], fields["rate_hz"]) == command
    [frame] = sp.FrameParser(strict=False).feed(command)  # what the device receives
    assert frame.type == sf.FrameType.SET_RATE
    assert sf.SET_RATE_LAYOUT.unpack(frame.payload) == (fields["token"], fields["rate_hz"])
    assert command[:7].hex(" ").upper() in SENSOR_DOC  # the inline example agrees

    reply, fields, _ = example("RATE_SET reply")
    state = (fields["token"], bool(fields["streaming"]), fields["rate_hz"], fields["next_seq"])
    assert sp.encode_state(sp.FrameType.RATE_SET, *state) == reply
    assert sf.FrameParser().feed(reply) == [sf.StateReply(sf.RATE_SET, *state)]


# --- the turntable register table -------------------------------------------------------------


MAP = load_map()
DOC_TYPES = {"u16": "u16", "i16": "i16", "u32": "u32", "i32": "i32", "float32": "f32"}


def map_name(doc_name: str, names: Iterable[str]) -> str:
    """The map's name for a documented register: lower case, without the ``AX_`` the doc
    uses to tell axis registers from system ones, or without the ``_MS`` of a time the map
    reads in seconds (``UPTIME_MS`` → ``uptime``)."""
    names = set(names)
    low = doc_name.lower()
    for candidate in (low, low.removeprefix("ax_"), low.removesuffix("_ms")):
        if candidate in names:
            return candidate
    raise AssertionError(f"{doc_name} (docs/turntable-modbus.md) is not in {MAP.path.name}")


def expected_scale(doc_name: str, name: str) -> float:
    """The doc's units are the driver's (deg, deg/s, deg/s², ms), except a time the map
    names without ``_ms``: read in seconds, so 1 count = 0.001."""
    return 0.001 if doc_name.endswith("_MS") and not name.endswith("_ms") else 1.0


def check_row(field: Field, doc_name: str, first: int, count: int, typ: str) -> None:
    name = field.name.split(".")[-1]
    where = f"{doc_name} in docs/turntable-modbus.md vs {field.name} in {MAP.path.name}"
    assert (field.addr, field.size, field.type) == (first, count, DOC_TYPES[typ]), where
    assert field.scale == expected_scale(doc_name, name), where
    assert field.word_order == "big", where  # "high word first" (Conventions)


def test_conventions_match_the_map() -> None:
    rows = {item: value for item, value in table_after(TABLE_DOC, "| item ")}
    assert rows["device id (unit id)"] == f"**{MAP.device_id}**"
    readable = re.match(r"(\d+)–(\d+)", rows["readable range"])
    assert readable
    assert (int(readable.group(1)), int(readable.group(2))) == (
        MAP.snapshot_start, MAP.snapshot_start + MAP.snapshot_count - 1)
    assert f"one read of {MAP.snapshot_count} registers" in rows["readable range"]


def test_every_system_register_in_the_doc_is_in_the_map_and_the_reverse() -> None:
    seen = set()
    for addr, doc_name, typ, _, meaning in table_after(section(TABLE_DOC, "System block"),
                                                       "| addr "):
        first, count = span(addr)
        if doc_name == "reserved":
            assert MAP.names_in(first, count) == "no mapped register", addr
            continue
        name = map_name(doc_name, MAP.system)
        check_row(MAP.system[name], doc_name, first, count, typ)
        seen.add(name)
        if name == "map_version":
            assert meaning.startswith(f"**{MAP.version}**")
    assert seen == set(MAP.system), "map registers missing from the doc"


def test_every_axis_register_in_the_doc_is_in_the_map_and_the_reverse() -> None:
    text = section(TABLE_DOC, "Axis blocks")
    heading = re.search(r"^## Axis blocks: outer at base (\d+), inner at base (\d+) "
                        r"\(stride (\d+)\)", TABLE_DOC, re.M)
    assert heading
    blocks = {axis.value: am for axis, am in MAP.axes.items()}
    assert (blocks["outer"].base, blocks["inner"].base) == (int(heading.group(1)),
                                                            int(heading.group(2)))
    assert blocks["inner"].base - blocks["outer"].base == int(heading.group(3))
    seen: dict[str, set[str]] = {"outer": set(), "inner": set()}
    for off, at_outer, at_inner, doc_name, typ, _, _ in table_after(text, "| off "):
        offset, count = span(off)
        for axis, cell in (("outer", at_outer), ("inner", at_inner)):
            am = blocks[axis]
            if doc_name == "reserved" or cell == "—":  # the doc says: nothing mapped there
                assert MAP.names_in(am.base + offset, count) == "no mapped register", \
                    f"{axis} offset {off}"
                continue
            assert int(cell) == am.base + offset, f"{doc_name}: {axis} address column"
            name = map_name(doc_name, am.fields)
            check_row(am[name], doc_name, am.base + offset, count, typ)
            seen[axis].add(name)
    for axis, am in blocks.items():
        assert seen[axis] == set(am.fields), f"{axis} registers missing from the doc"


def bit_table(marker: str) -> dict[str, int]:
    return {name.lower(): 1 << int(bit) for bit, name, _ in table_after(TABLE_DOC, marker)}


def test_status_and_control_bits_match_the_map() -> None:
    assert bit_table("`SYS_STATUS` bits:") == MAP.system_bits
    assert bit_table("`SYS_CONTROL` bits.") == MAP.system_control
    assert bit_table("`AX_STATUS` bits:") == MAP.axis_bits


def code_table(marker: str) -> dict[str, int]:
    return {name: int(code) for code, name, *_ in table_after(TABLE_DOC, marker)
            if name != "none"}


def test_reject_reasons_and_fault_codes_match_the_map() -> None:
    rejects = code_table("`REJECT_REASON` values.")
    assert {name: MAP.reject_code(name) for name in rejects} == rejects
    assert set(rejects.values()) == set(MAP.reject_text)
    faults = code_table("`FAULT_CODE` and the per-axis")
    assert {name: MAP.fault_code(name) for name in faults} == faults
    assert set(faults.values()) == set(MAP.fault_text)


def meaning_of(doc_name: str) -> str:
    for row in table_after(section(TABLE_DOC, "Axis blocks"), "| off "):
        if row[3] == doc_name:
            return row[6]
    for row in table_after(section(TABLE_DOC, "System block"), "| addr "):
        if row[1] == doc_name:
            return row[4]
    raise AssertionError(doc_name)


def test_the_values_of_code_registers_match_the_map() -> None:
    def values(doc_name: str, pattern: str) -> dict[str, int]:
        return {name.lower(): int(v) for v, name in re.findall(pattern, meaning_of(doc_name))}

    assert values("AX_CONTROL", r"(\d+) `(\w+)`") == MAP.axis_control
    assert values("MODE", r"(\d+) ([a-z]+)") == MAP.modes
    assert values("DIRECTION", r"(\d+) ([a-z]+)") == MAP.directions
    fault_axis = values("FAULT_AXIS", r"(\d+) ([a-z]+)")
    assert fault_axis.pop("none") == 0
    assert fault_axis == {axis.value: code for code, axis in MAP.fault_axis.items()}
    watchdog = re.search(r"0 = off, or (\d+)–(\d+) ms", meaning_of("WATCHDOG_MS"))
    assert watchdog
    assert MAP.watchdog_range_ms == (int(watchdog.group(1)), int(watchdog.group(2)))


# --- the simulator serves whatever the map file says ------------------------------------------


def vendor_map(tmp_path: Path) -> RegisterMap:
    """v1 with the low word first, axes at 40 + 40·i, positions as i32 millidegrees, the
    uptime in 10 ms counts, READY on bit 12 and the keep-alive moved: nothing the
    simulator's code spells out."""
    text = DEFAULT_MAP_PATH.read_text(encoding="utf-8")
    for old, new in [('word_order = "big"', 'word_order = "little"'),
                     ("snapshot_count = 100", "snapshot_count = 120"),
                     ("base = 20", "base = 40"),
                     ('act_pos = { offset = 20, type = "f32" }',
                      'act_pos = { offset = 20, type = "i32", scale = 0.001 }'),
                     ("scale = 0.001 }  # UPTIME_MS", "scale = 0.01 }  # UPTIME_MS"),
                     ('keepalive = { addr = 9, type = "u16" }',
                      'keepalive = { addr = 12, type = "u16" }'),
                     ("ready = 0", "ready = 12")]:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "vendor.toml"
    path.write_text(text, encoding="utf-8")
    return load_map(path)


def test_the_simulator_serves_a_changed_map_file(tmp_path: Path) -> None:
    m = vendor_map(tmp_path)
    outer = next(am for axis, am in m.axes.items() if axis.value == "outer")
    clock = SimClock(50.0)
    motion = MotionModel(clock, start_deg=(37.0, 12.0))

    async def run() -> None:
        sim = TurntableSimulator(clock, motion, register_map=m)
        port = await sim.start_tcp()
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=1)
        await client.connect()

        async def read(f: Field) -> float | int:
            r = await client.read_holding_registers(f.addr, count=f.size, device_id=1)
            assert not r.isError(), (f.name, r)
            return f.decode(r.registers)

        async def write(f: Field, value: float) -> None:
            r = await client.write_registers(f.addr, f.encode(value), device_id=1)
            assert not r.isError(), (f.name, r)

        async def wait_status(bit: str) -> None:
            for _ in range(500):
                if int(await read(outer["status"])) & m.axis_bits[bit]:
                    return
                await asyncio.sleep(0.01)
            raise AssertionError(f"outer never reported {bit}")

        try:
            assert await read(m.system["map_version"]) == m.version
            assert (int(await read(m.system["sys_status"])) & m.system_bits["ready"]) == 1 << 12
            assert await read(outer["max_rate"]) == 1200.0  # little word order
            await write(m.system["keepalive"], 7)
            assert await read(m.system["keepalive"]) == 7
            await write(outer["control"], m.axis_control["enable"])
            await wait_status("enabled")
            await write(outer["mode"], m.modes["homing"])
            await write(outer["cmd_seq"], 1)
            await wait_status("homed")
            beat, up = m.system["heartbeat"], m.system["uptime"]
            r = await client.read_holding_registers(beat.addr, count=3, device_id=1)
            ticks = up.unpack(r.registers[1:])  # one snapshot: the same instant
            assert ticks > 500 and r.registers[0] == ticks % 65536  # both count 10 ms
            assert up.decode(r.registers[1:]) == ticks / 100
            await write(outer["target_pos"], 123.25)
            await write(outer["mode"], m.modes["absolute"])
            await write(outer["cmd_seq"], 2)
            await wait_status("in_position")
            assert await read(outer["act_pos"]) == 123.25  # i32 millidegrees
            assert motion.snapshot().outer.position_deg == pytest.approx(123.25)
            assert await read(outer["cmd_ack"]) == 2
        finally:
            client.close()
            await sim.stop()

    asyncio.run(run())


# --- the plausibility gate's limits -----------------------------------------------------------


def test_the_gate_limits_on_the_page_are_the_drivers() -> None:
    """``docs/sensor-sub-protocol.md`` names every ``GateLimits`` field with its value, and
    the driver uses that one set (``drivers/sensor_sub.py``: ``LIMITS``)."""
    from dataclasses import fields

    from drivers import sensor_gate, sensor_sub

    text = section(SENSOR_DOC, "The plausibility gate")
    rows = {name: value for name, value, _, _ in table_after(text, "| limit ")}
    limits = sensor_gate.LIMITS
    assert set(rows) == {f.name for f in fields(limits)}
    for name, cell in rows.items():
        numbers = [float(v) for v in cell.split(",")]
        ours = getattr(limits, name)
        assert numbers == pytest.approx(list(ours) if isinstance(ours, tuple) else [ours],
                                        abs=1e-4), name
    assert sensor_sub.LIMITS is limits
    assert limits.periods_us == tuple(10**6 // r for r in sf.ALLOWED_RATES_HZ)
    reasons = table_after(text, "| reason ")
    assert [r[0] for r in reasons] == list(sensor_gate.REASONS)
    assert {r[1] for r in reasons} <= set(sensor_sub.LinkStats.__dataclass_fields__)
