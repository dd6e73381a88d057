"""Protocol version 2, the calibration block: the document's examples and layout against the
shared definitions (``drivers/sensor_frames.py``, ``drivers/sensor_calblock.py``).

The document is parsed, not copied: its hex blocks are compared with frames the code
builds, and its block table with the block layout, so editing one without the other fails.
"""

from __future__ import annotations

import dataclasses
import re
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial

from bench.clock import LockstepClock
from bench.geomag import ReferenceField
from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf
from drivers import sensor_loader as loader
from drivers.sensor_sub import SensorCommandError, SensorSub
from sim_drivers import sensor_protocol as sp
from sim_drivers.sensor_physics import SensorPhysics
from sim_drivers.sensor_sub import SensorSubSimulator

DOC = (Path(__file__).resolve().parents[2] / "docs" / "sensor-sub-protocol.md").read_text(
    encoding="utf-8")
CAL_SECTION = DOC[DOC.index("## Calibration block (version 2)"):DOC.index("## Example frames")]
EXAMPLE = cb.CalBlock(K=(1.02, 0.01, -0.005, 0.0, 0.98, 0.002, 0.004, -0.003, 1.01),
                      b=(1.5, -2.25, 0.75), serial="SIM-000000", run_uid="R-20261222-0001")
RAW = EXAMPLE.encode()
REF = ReferenceField(total_uT=52.84, dip_deg=53.83, declination_deg=-5.44, source="test")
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


# --- the simulated sub over its pty --------------------------------------------------------

class ConstantRate:
    """A fake turntable: 6°/s about the outer axis, inner at 30° (a pure function of time)."""

    def angles_at(self, sim_t: float) -> tuple[float, float]:
        return (6.0 * sim_t) % 360.0, 30.0


class RawPort:
    """The host end of the pty with nothing of the driver: frames out, the first reply in.

    The test's thread is the lock-step clock's actor and blocks here in pyserial, not on the
    clock, so simulated time stands still during an exchange (the sub is not streaming)."""

    def __init__(self, path: str, clock: LockstepClock) -> None:
        self.ser = serial.Serial(path, 115200, timeout=0.05)
        self.rx, self.tx = clock.channel(f"{path}:to-host"), clock.channel(f"{path}:to-device")
        self.rx.reset()
        self.parser = sp.FrameParser()

    def exchange(self, frame: bytes) -> bytes:
        self.tx.sent(len(frame))
        self.ser.write(frame)
        deadline = time.monotonic() + 10.0  # wall: only a hang reaches it
        while time.monotonic() < deadline:
            data = self.ser.read(self.ser.in_waiting or 1)
            self.rx.received(len(data))
            for got in self.parser.feed(data):
                return sf.encode_frame(got.type, got.payload)
        raise AssertionError("no reply")

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Callable[..., tuple[SensorSubSimulator, Any]]]:
    """``bench(raw=False, **sim_kwargs)``: a simulated sub on a lock-step clock and the
    driver (or a ``RawPort``) on its pty; its state folder is ``tmp_path / "state"``."""
    clock = LockstepClock()
    made: list[tuple[SensorSubSimulator, Any]] = []

    def make(raw: bool = False, seed: int = 0, **kwargs: Any) -> tuple[SensorSubSimulator, Any]:
        kwargs.setdefault("state_dir", tmp_path / "state")
        sim = SensorSubSimulator(clock, ConstantRate(), SensorPhysics(reference=REF, seed=seed),
                                 seed=seed, **kwargs)
        path = sim.start()
        host = RawPort(path, clock) if raw else SensorSub(path, clock=clock)
        made.append((sim, host))
        return sim, host

    with clock.actor():
        yield make
        for sim, host in made:
            host.close()
            sim.stop()


def load_raw(port: RawPort, raw: bytes = RAW, skip: int | None = None) -> list[bytes]:
    """WRITE_CAL every chunk (tokens 5, 6, 7, 8; chunk ``skip`` left out): the replies."""
    return [port.exchange(sf.encode_write_cal(5 + k, at, data))
            for k, (at, data) in enumerate(cb.chunks(raw)) if k != skip]


def test_the_sub_answers_the_documented_frames_byte_for_byte(bench) -> None:
    _, port = bench(raw=True)
    assert port.exchange(doc_hex("READ_CAL command")) == doc_hex("CAL_DATA reply")  # none yet
    assert port.exchange(doc_hex("COMMIT_CAL command")) == doc_hex("ERROR reply")  # nothing
    replies = load_raw(port)
    assert replies[-1] == doc_hex("CAL_WRITTEN reply")
    assert port.exchange(doc_hex("COMMIT_CAL command")) == doc_hex("CAL_COMMITTED reply")
    assert port.exchange(doc_hex("SET_OUTPUT command")) == doc_hex("OUTPUT_SET reply")


def test_a_missing_chunk_is_cal_stage_and_the_old_block_stays(bench) -> None:
    sim, port = bench(raw=True)
    load_raw(port)
    assert port.exchange(sf.encode_commit_cal(1, 212, CRC))[2] == sf.CAL_COMMITTED
    newer = dataclasses.replace(EXAMPLE, run_uid="R-20261222-0002").encode()
    for skip in range(4):  # each chunk boundary: the block is incomplete
        load_raw(port, newer, skip=skip)
        reply = port.exchange(sf.encode_commit_cal(2, 212, cb.block_crc(newer)))
        assert reply == sf.encode_frame(sf.ERROR, bytes((2, sf.COMMIT_CAL, sf.ErrorCode.CAL_STAGE)))
        assert sim.cal.active_crc == CRC
        sim.power_cycle()  # what was staged is gone too


@pytest.mark.parametrize(("frame", "code"), [
    (sf.encode_write_cal(1, 0, bytes(1))[:4] + bytes(59), None),  # CRC fails: no reply at all
    (sf.encode_frame(sf.WRITE_CAL, bytes(59)), sf.ErrorCode.BAD_LENGTH),
    (sf.encode_frame(sf.WRITE_CAL, sf.WRITE_CAL_LAYOUT.pack(1, 0, 0, b"")),
     sf.ErrorCode.CAL_RANGE),  # count 0
    (sf.encode_frame(sf.WRITE_CAL, sf.WRITE_CAL_LAYOUT.pack(1, 0, 57, b"")),
     sf.ErrorCode.CAL_RANGE),  # count above 56
    (sf.encode_write_cal(1, 200, bytes(13)), sf.ErrorCode.CAL_RANGE),  # beyond 212
    (sf.encode_commit_cal(1, 100, CRC), sf.ErrorCode.CAL_STAGE),  # nothing staged
    (sf.encode_read_cal(1, 0, 57), sf.ErrorCode.CAL_RANGE),
    (sf.encode_read_cal(1, 200, 13), sf.ErrorCode.CAL_RANGE),  # beyond the block
    (sf.encode_set_output(1, 2), sf.ErrorCode.INVALID_MODE),
    (sf.encode_frame(sf.SET_OUTPUT, bytes(3)), sf.ErrorCode.BAD_LENGTH),
])
def test_every_malformed_command_is_refused_and_changes_nothing(bench, frame, code) -> None:
    sim, port = bench(raw=True)
    load_raw(port)
    port.exchange(sf.encode_commit_cal(9, 212, CRC))
    if code is None:
        port.tx.sent(len(frame))
        port.ser.write(frame)  # ignored: the next command's reply comes first
    else:
        reply = port.exchange(frame)
        assert reply == sf.encode_frame(sf.ERROR, bytes((frame[4], frame[2], code)))
    assert port.exchange(sf.encode_read_cal(3, 0, 0))[5] == sf.CalState.VALID
    assert sim.cal.active_crc == CRC and not sim.corrected


def staged_then_commit(port: RawPort, raw: bytes, crc: int | None = None) -> bytes:
    load_raw(port, raw)
    return port.exchange(sf.encode_commit_cal(4, len(raw), cb.block_crc(raw) if crc is None
                                              else crc))


def error(token: int, command: int, code: sf.ErrorCode) -> bytes:
    return sf.encode_frame(sf.ERROR, bytes((token, command, code)))


def test_commit_checks_crc_layout_and_serial_before_anything_is_active(bench) -> None:
    sim, port = bench(raw=True)
    assert staged_then_commit(port, RAW, CRC ^ 1) == error(4, sf.COMMIT_CAL, sf.ErrorCode.CAL_CRC)
    bad = bytearray(RAW)
    bad[10] ^= 0x01  # a value changed, its CRC not
    assert staged_then_commit(port, bytes(bad), CRC) == error(4, sf.COMMIT_CAL,
                                                              sf.ErrorCode.CAL_CRC)
    body = bytearray(RAW[:-4])
    body[0] = 7  # format 7, CRC right
    v7 = bytes(body) + struct.pack("<I", cb.crc32(body))
    assert staged_then_commit(port, v7) == error(4, sf.COMMIT_CAL, sf.ErrorCode.CAL_INVALID)
    other = dataclasses.replace(EXAMPLE, serial="SIM-000099").encode()
    assert staged_then_commit(port, other) == error(4, sf.COMMIT_CAL, sf.ErrorCode.CAL_SERIAL)
    assert sim.cal.state == sf.CalState.NONE
    assert port.exchange(sf.encode_set_output(5, 1)) == error(5, sf.SET_OUTPUT,
                                                               sf.ErrorCode.NO_CAL)


def test_every_command_is_idempotent(bench) -> None:
    _, port = bench(raw=True)
    first = load_raw(port)
    assert load_raw(port) == first  # a chunk written again replaces itself
    commit = sf.encode_commit_cal(9, 212, CRC)
    assert port.exchange(commit) == port.exchange(commit) == doc_hex("CAL_COMMITTED reply")
    read = sf.encode_read_cal(3, 56, 56)
    assert port.exchange(read) == port.exchange(read)
    mode = doc_hex("SET_OUTPUT command")
    assert port.exchange(mode) == port.exchange(mode) == doc_hex("OUTPUT_SET reply")


def test_a_version_1_sub_knows_none_of_the_new_commands(bench) -> None:
    sim, port = bench(raw=True, identity=sp.Identity(firmware="1.0.0", protocol_version=1))
    for frame in (sf.encode_write_cal(1, 0, bytes(4)), sf.encode_commit_cal(2, 212, CRC),
                  sf.encode_read_cal(3, 0, 0), sf.encode_set_output(4, 0)):
        assert port.exchange(frame) == error(frame[4], frame[2], sf.ErrorCode.UNKNOWN_COMMAND)
    reply = port.exchange(sf.encode_command(sf.IDENTIFY, 6))
    assert sf.FrameParser().feed(reply)[0].protocol == 1
    assert sim.cal.state == sf.CalState.NONE


# --- the driver's load sequence against the simulated sub ------------------------------------

def test_a_loaded_block_persists_per_serial_across_a_power_cycle_and_a_new_sub(
        bench, tmp_path: Path) -> None:
    sim, sub = bench()
    outcome = loader.load(sub, EXAMPLE)
    assert (outcome.written_crc, outcome.active_crc, outcome.rewrites) == (CRC, CRC, 0)
    assert outcome.read_back == EXAMPLE and not outcome.binary32
    sim.power_cycle()
    assert loader.read_active(sub) == loader.ActiveBlock(sf.CalState.VALID, EXAMPLE, CRC)
    assert (tmp_path / "state" / "SIM-000000.calblock").read_bytes() == RAW
    _, later = bench()  # the same serial, later (a --sim command after this one)
    assert loader.read_active(later).crc32 == CRC
    _, other = bench(seed=1)  # another serial: its own memory
    assert loader.read_active(other) == loader.ActiveBlock(sf.CalState.NONE)


def test_binary32_storage_reads_back_within_its_rounding(bench) -> None:
    _, sub = bench(cal_binary32=True)
    outcome = loader.load(sub, EXAMPLE)
    assert outcome.binary32 and outcome.read_back == EXAMPLE.as_binary32()
    assert outcome.active_crc == cb.block_crc(EXAMPLE.as_binary32().encode()) != CRC


@pytest.mark.parametrize("after_chunks", [1, 2, 3, 4])
def test_a_power_loss_during_the_load_leaves_the_old_block(bench, after_chunks: int) -> None:
    sim, sub = bench()
    loader.load(sub, EXAMPLE)
    newer = dataclasses.replace(EXAMPLE, run_uid="R-20261222-0002", b=(1.0, 2.0, 3.0))
    sim.power_loss(after_chunks=after_chunks)
    with pytest.raises(loader.CalLoadError, match=f"nothing was loaded.* still block {CRC:08X}"):
        loader.load(sub, newer)
    assert loader.read_active(sub).block == EXAMPLE
    assert loader.load(sub, newer).read_back == newer  # a second attempt loads it


def test_a_power_loss_before_the_commit_of_a_first_block_leaves_none(bench) -> None:
    sim, sub = bench()
    sim.power_loss(before_commit=True)
    with pytest.raises(loader.CalLoadError, match="still none"):
        loader.load(sub, EXAMPLE)
    assert loader.read_active(sub).state == sf.CalState.NONE


def test_a_chunk_stored_corrupted_is_seen_at_once_and_written_again(bench) -> None:
    sim, sub = bench()
    sim.corrupt_next_chunk()
    outcome = loader.load(sub, EXAMPLE)
    assert outcome.rewrites == 1 and outcome.read_back == EXAMPLE


def test_a_sub_without_the_chunk_check_still_never_activates_a_corrupted_block(bench) -> None:
    sim, sub = bench()
    sim.corrupt_next_chunk()
    for at, data in cb.chunks(RAW):
        sub.write_cal(at, data)  # the replies' CRCs not looked at
    with pytest.raises(SensorCommandError, match="CAL_CRC"):
        sub.commit_cal(len(RAW), CRC)
    assert loader.read_active(sub).state == sf.CalState.NONE


def test_another_sub_on_the_line_refuses_the_block(bench) -> None:
    sim, sub = bench()
    sim.swap_sub("SIM-000099")
    assert sub.identify().serial == "SIM-000099"
    with pytest.raises(SensorCommandError, match="CAL_SERIAL"):
        loader.load(sub, EXAMPLE)
    assert loader.read_active(sub).state == sf.CalState.NONE


def test_a_corrupted_stored_block_reads_invalid_after_power_up(bench) -> None:
    sim, sub = bench()
    loader.load(sub, EXAMPLE)
    sim.corrupt_stored_block()
    assert loader.read_active(sub).state == sf.CalState.VALID  # RAM still holds it
    sim.power_cycle()
    assert loader.read_active(sub) == loader.ActiveBlock(sf.CalState.INVALID)
    with pytest.raises(SensorCommandError, match="NO_CAL"):
        sub.set_output(True)


def bench_arithmetic(sub_raw: np.ndarray, block: cb.CalBlock) -> np.ndarray:
    return (sub_raw - np.asarray(block.b)) @ np.asarray(block.K).reshape(3, 3).T


@pytest.mark.parametrize("binary32", [False, True])
def test_corrected_output_is_the_bench_arithmetic_within_half_a_count(bench, binary32) -> None:
    sim, sub = bench(cal_binary32=binary32)
    loader.load(sub, EXAMPLE)
    sub.start_streaming()
    raw = sub.wait_samples(20, 60.0)
    assert sub.set_output(True).crc32 == sim.cal.active_crc
    corrected = sub.wait_samples(40, 60.0)[-20:]  # frames after OUTPUT_SET
    sub.stop_streaming()
    assert not any(s.status & sf.CORRECTED for s in raw)
    assert all(s.status & sf.CORRECTED for s in corrected)
    twin = twin_raw(corrected, seed=0, rate_hz=sim.rate_hz)
    stated = cb.BINARY32_REL * 1e3 if binary32 else 0.0  # |K||m| ≲ 1000 µT: ≤ 0.06 nT
    for s, m in zip(corrected, twin, strict=True):
        expected = bench_arithmetic(m, EXAMPLE)
        assert np.abs(np.asarray(s.m_uT) - expected).max() <= 0.5e-3 + stated + 1e-12
    sim.power_cycle()
    assert not sim.corrected  # raw after power-up


def twin_raw(samples: list, seed: int, rate_hz: int) -> list[np.ndarray]:
    """The raw readings of these frames (µT, as the frames would carry them), from a twin of
    the simulator's physics over the whole stream from seq 0 (its noise is drawn in order):
    deterministic from its seed, independent of batching."""
    period_us = 10**6 // rate_hz
    first = samples[0]
    t0_us = round(first.device_time_s * 1e6) - first.seq * period_us
    t_s = (t0_us + period_us * np.arange(samples[-1].seq + 1)) / 1e6
    table = ConstantRate()
    angles = np.array([table.angles_at(float(t)) for t in t_s])
    r = SensorPhysics(reference=REF, seed=seed).sample(t_s, angles[:, 0], angles[:, 1])
    m = np.rint(r.m_uT / 1e-3) * 1e-3
    return [m[s.seq] for s in samples]


# --- magbench tool load / read -----------------------------------------------------------------

def tool_config(folder: Path) -> Path:
    path = folder / "bench.toml"
    path.write_text(f'[store]\npath = "{folder / "store.sqlite"}"\n')
    return path


def test_a_power_loss_during_a_tool_load_is_a_failed_run_and_nothing_loaded(
        tmp_path: Path) -> None:
    from bench.app.bench_factory import open_bench
    from bench.app.runner import execute_on
    from bench.app.tool_commands import ToolLoad, _NoOperator
    from bench.config import load_config
    from bench.store import Store

    config = load_config(tool_config(tmp_path))
    with Store.open(config.store.path) as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        def load() -> Any:
            return execute_on(bench, ToolLoad(EXAMPLE, bench.sensor), {}, store,
                              config.reference_field(), _NoOperator(), "tester",
                              lambda m, f: None)
        bench.sim.sensor.power_loss(after_chunks=2)
        failed = load()
        assert (failed.status, failed.verdict) == ("failed", "none")
        assert "nothing was loaded" in failed.outcome and "still none" in failed.outcome
        assert loader.read_active(bench.sensor).state == sf.CalState.NONE
        loaded = load()  # loading again, as the operator is told to
        assert (loaded.status, loaded.verdict) == ("finished", "pass")
        assert loaded.results["block_crc"] == f"{CRC:08X}"
        assert store.get_run(failed.run.uid).status == "failed"


def test_tool_read_says_none_then_invalid_with_its_exit_codes(tmp_path: Path, capsys) -> None:
    from bench.app import cli

    config = tool_config(tmp_path)
    assert cli.main(["tool", "read", "--sim", "--config", str(config)]) == 0
    assert "no calibration block" in capsys.readouterr().out
    state = tmp_path / "sim-state" / "SIM-000000.calblock"
    state.parent.mkdir()
    bad = bytearray(RAW)
    bad[50] ^= 1
    state.write_bytes(bytes(bad))
    assert cli.main(["tool", "read", "--sim", "--config", str(config)]) == 1
    assert "INVALID" in capsys.readouterr().out
    state.write_bytes(RAW)
    assert cli.main(["tool", "read", "--sim", "--config", str(config)]) == 0
    out = capsys.readouterr().out
    assert f"CRC-32 {CRC:08X}" in out and "R-20261222-0001" in out


SHORT_CALIBRATION = ["--set", "tilts_deg=0,90", "--set", "reclamp_rolls_deg=90", "--set",
                     "reclamp_tilts_deg=45", "--set", "rate_deg_s=120"]


@pytest.mark.slow
def test_tool_load_refuses_before_writing_then_loads_and_reads_back(tmp_path: Path,
                                                                    capsys) -> None:
    from bench.app import cli

    config = str(tool_config(tmp_path))
    assert cli.main(["run", "multi-position", "--sim", "--lockstep", "--config", config,
                     "--operator", "t", *SHORT_CALIBRATION]) == 0
    calibration = re.search(r"run (R-\d{8}-\d{4}): finished", capsys.readouterr().out)[1]
    scenarios = {"v1": "[sensor]\nprotocol_version = 1\n", "other": "seed = 1\n",
                 "b32": '[sensor]\ncal_storage = "binary32"\n'}
    for name, text in scenarios.items():
        (tmp_path / f"{name}.toml").write_text(text)

    def tool(*args: str) -> tuple[int, str, str]:
        code = cli.main(["tool", *args, "--sim", "--config", config])
        out, err = capsys.readouterr()
        return code, out, err

    load = ("load", calibration, "--operator", "t")
    for scenario, words in (("v1", "speaks protocol 1"), ("other", "SIM-000001 is on the line")):
        code, _, err = tool(*load, "--scenario", str(tmp_path / f"{scenario}.toml"))
        assert code == 2 and words in err and len(err.splitlines()) == 1
    assert not (tmp_path / "sim-state" / "SIM-000000.calblock").exists()
    code, _, err = tool("load", "TCL-2026-0001", "--operator", "t")
    assert code == 2 and "no certificate" in err
    code, out, _ = tool(*load)
    assert code == 0 and "read back bit for bit" in out
    loaded = re.search(r"run (R-\d{8}-\d{4})", out)[1]
    code, _, err = tool("load", loaded, "--operator", "t")  # a tool-load run is no calibration
    assert code == 2 and "tool-load run" in err
    code, out, _ = tool("read")
    assert code == 0 and f"calibration run {calibration}" in out
    code, out, _ = tool(*load, "--scenario", str(tmp_path / "b32.toml"))
    assert code == 0 and "within binary32 rounding" in out
    code, out, _ = tool("read")
    assert "stored as binary32" in out
