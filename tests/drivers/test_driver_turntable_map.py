"""The register map file: the shipped v1 matches the document, and every kind of bad file
gives one ``UserInputError`` line that names the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.errors import UserInputError
from bench.ports import Axis
from drivers.register_map import DEFAULT_MAP_PATH, Field, load_map


def test_the_shipped_map_is_the_documented_v1() -> None:
    m = load_map()
    assert (m.name, m.version, m.device_id) == ("magbench-v1", 1, 1)
    assert (m.snapshot_start, m.snapshot_count, m.watchdog_range_ms) == (0, 100, (50, 60000))
    assert m.axes[Axis.OUTER].base == 20 and m.axes[Axis.INNER].base == 60
    assert m.axes[Axis.OUTER]["act_pos"].addr == 40 and m.axes[Axis.INNER]["soft_max"].addr == 92
    assert not m.axes[Axis.OUTER].has("soft_min") and m.axes[Axis.INNER].has("soft_min")
    assert m.system["uptime"].addr == 5 and m.system["keepalive"].addr == 9
    assert m.system_bits["moving"] == 1 << 9 and m.axis_bits["homing"] == 1 << 10
    assert m.axis_control == {"enable": 1, "disable": 2, "stop": 4}
    assert m.system_control == {"all_stop": 1, "fault_reset": 2, "estop_reset": 4}
    assert m.fault_axis == {1: Axis.OUTER, 2: Axis.INNER}
    assert m.reject_text[7].startswith("NOT_HOMED") and m.fault_text[2].startswith("STALL")
    assert m.names_in(21, 13) == "outer.mode … outer.cmd_seq"
    assert m.names_in(12, 1) == "no mapped register"


def test_fields_encode_and_decode_every_type_and_word_order() -> None:
    big = Field("x", 0, "f32")
    assert big.encode(1200.0) == [0x4496, 0x0000] and big.decode([0x4496, 0]) == 1200.0
    little = Field("x", 0, "f32", word_order="little")
    assert little.encode(1200.0) == [0x0000, 0x4496] and little.decode([0, 0x4496]) == 1200.0
    mdeg = Field("pos", 0, "i32", scale=0.001)
    assert mdeg.encode(-12.5) == [0xFFFF, 0xCF2C] and mdeg.decode([0xFFFF, 0xCF2C]) == -12.5
    assert Field("t", 0, "u32", scale=0.001).decode([0x0001, 0xE240]) == 123.456
    assert Field("s", 0, "i16").decode([0xFFFE]) == -2
    with pytest.raises(ValueError, match="does not fit"):
        Field("seq", 0, "u16").encode(65536)
    with pytest.raises(ValueError, match="not finite"):
        Field("cd", 0, "i16", scale=0.01).encode(float("nan"))


BAD_EDITS = [
    ("missing register", 'keepalive = { addr = 9, type = "u16" }\n', "",
     "system_registers.keepalive: missing"),
    ("typo in a key", "heartbeat = {", "heartbeet = {",
     "system_registers.heartbeet: unknown key"),
    ("unknown type", 'act_rate = { offset = 22, type = "f32" }',
     'act_rate = { offset = 22, type = "f64" }', "axis_registers.act_rate.type: must be one of"),
    ("overlap", 'act_pos = { offset = 20,', 'act_pos = { offset = 21,',
     "axis_registers.act_rate: outer.act_rate at 42 overlaps outer.act_pos"),
    ("outside the snapshot", "snapshot_count = 100", "snapshot_count = 90",
     "inner.soft_min at 90 lies outside the snapshot 0–89"),
    ("snapshot too long for one read", "snapshot_count = 100", "snapshot_count = 126",
     "map.snapshot_count: must be an integer 1–125"),
    ("bit out of range", "moving = 9", "moving = 16",
     "system_status_bits.moving: must be an integer 0–15"),
    ("bit used twice", "moving = 9", "moving = 8", "system_status_bits.moving: bit 8 is already"),
    ("status bits as a float", 'status = { offset = 16, type = "u16" }',
     'status = { offset = 16, type = "f32" }', "axis_registers.status.type: status holds a code"),
    ("command not contiguous", "cmd_seq = { offset = 13,", "cmd_seq = { offset = 19,",
     "map.command_one_write: outer.cmd_seq is not right after"),
    ("axis order", 'order = ["outer", "inner"]', 'order = ["outer"]', "axes.order: must list"),
    ("travel axis without soft limits",
     'soft_min = { offset = 30, type = "f32", axes = ["inner"] }', "",
     "axis_registers.soft_min: the inner axis has travel limits"),
    ("negative scale", 'scale = 0.001 }', 'scale = -1 }',
     "system_registers.uptime.scale: must be a finite number > 0"),
    ("word order", 'word_order = "big"', 'word_order = "middle"',
     "map.word_order: must be one of big, little"),
    ("reason code", '1 = "NOT_REMOTE', 'one = "NOT_REMOTE', "reject_reasons.one: keys are codes"),
    ("a table where a value belongs", "[axes.outer]", "[axes.outer.x]",
     "axes.outer.x: unknown key"),
    ("not TOML", "[map]", "[map", "not valid TOML"),
]


@pytest.mark.parametrize(("old", "new", "message"), [c[1:] for c in BAD_EDITS],
                         ids=[c[0] for c in BAD_EDITS])
def test_bad_map_files_name_the_key(tmp_path: Path, old: str, new: str, message: str) -> None:
    text = DEFAULT_MAP_PATH.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(UserInputError) as info:
        load_map(path)
    msg = str(info.value)
    assert message in msg and str(path) in msg
    assert "\n" not in msg


def test_a_missing_map_file(tmp_path: Path) -> None:
    with pytest.raises(UserInputError, match="file not found"):
        load_map(tmp_path / "nope.toml")


def test_a_split_command_map_loads(tmp_path: Path) -> None:
    path = tmp_path / "split.toml"
    path.write_text(DEFAULT_MAP_PATH.read_text()
                    .replace("command_one_write = true", "command_one_write = false")
                    .replace("cmd_seq = { offset = 13,", "cmd_seq = { offset = 19,"))
    m = load_map(path)
    assert not m.command_one_write and m.axes[Axis.INNER]["cmd_seq"].addr == 79
