"""`magbench sim` as a user runs it: a real process, read by independent clients.

The turntable is read with a plain pymodbus client and with mbpoll (libmodbus, when it is
installed); the sensor sub with raw pyserial and a CRC written here from the protocol
document.  Scenario files are checked for the mistakes a user makes.  The tests that start
``magbench sim`` are marked ``subprocess`` (and ``realtime`` where signals, an outside peer
or the wall-clock watchdog are the point); the in-process scenario benches run on the
lock-step clock.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from helpers.oracle import crc16, sensor_frame
from pymodbus.client import ModbusTcpClient

from bench.clock import LockstepClock
from bench.errors import UserInputError
from drivers.sensor_sub import SensorSub
from sim_drivers.bench import SimulatedBench
from sim_drivers.scenario import load_scenario

MAGBENCH = [sys.executable, "-m", "bench.app.cli"]


frame = sensor_frame  # the document's frame, from the independent oracle


class SimProcess:
    def __init__(self, *args: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([*MAGBENCH, "sim", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []
        deadline = time.monotonic() + 20
        while not any("running until Ctrl-C" in ln for ln in self.lines):
            line = self.proc.stdout.readline()
            if not line or time.monotonic() > deadline:
                raise AssertionError(f"sim did not start: {self.lines} {self.proc.stderr.read()}")
            self.lines.append(line)
        text = "".join(self.lines)
        m = re.search(r"Modbus TCP ([\d.]+):(\d+)", text)
        self.host, self.port = m.group(1), int(m.group(2))
        self.sensor_path = re.search(r"sensor sub: (\S+)", text).group(1)

    def interrupt(self, signum: int = signal.SIGINT) -> tuple[int, str, str]:
        self.proc.send_signal(signum)
        out, err = self.proc.communicate(timeout=10)
        return self.proc.returncode, out, err


@pytest.fixture
def sim() -> Iterator[SimProcess]:
    p = SimProcess("--modbus-port", "0", "--speed", "20", "--seed", "3")
    yield p
    if p.proc.poll() is None:
        p.proc.kill()
        p.proc.wait()


@pytest.mark.realtime
@pytest.mark.subprocess
def test_sim_prints_where_its_devices_are_and_stops_cleanly_on_ctrl_c(sim: SimProcess) -> None:
    assert sim.port > 0 and Path(sim.sensor_path).exists()
    code, out, err = sim.interrupt()
    assert code == 0
    assert "stopping" in out
    assert "Traceback" not in err


@pytest.mark.realtime
@pytest.mark.subprocess
def test_sim_stops_cleanly_on_sigterm(sim: SimProcess) -> None:
    code, out, err = sim.interrupt(signal.SIGTERM)
    assert code == 143
    assert "stopping" in out
    assert "Traceback" not in err
    assert not Path(sim.sensor_path).exists()  # its pty closed


@pytest.mark.subprocess
def test_a_plain_modbus_client_reads_the_map_version(sim: SimProcess) -> None:
    client = ModbusTcpClient(sim.host, port=sim.port, timeout=2, retries=1)
    assert client.connect()
    try:
        reply = client.read_holding_registers(0, count=1, device_id=1)
        assert not reply.isError()
        assert reply.registers == [1]
    finally:
        client.close()


@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="mbpoll (Debian) not installed")
@pytest.mark.realtime
@pytest.mark.subprocess
def test_mbpoll_reads_register_0_from_magbench_sim(sim: SimProcess) -> None:
    out = subprocess.run(["mbpoll", "-m", "tcp", "-a", "1", "-0", "-r", "0", "-c", "1",
                          "-t", "4", "-1", "-p", str(sim.port), sim.host],
                         capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.search(r"\[0\]:\s+1\b", out.stdout), out.stdout


@pytest.mark.subprocess
def test_the_sensor_sub_streams_checked_frames_on_its_serial_path(sim: SimProcess) -> None:
    with serial.Serial(sim.sensor_path, 115200, timeout=0.2) as port:
        port.write(frame(0x12, b"\x07"))  # START, token 7
        buf = b""
        deadline = time.monotonic() + 10
        data_frames = []
        while len(data_frames) < 5 and time.monotonic() < deadline:
            buf += port.read(4096)
            while (i := buf.find(b"\xa5\x5a")) >= 0 and len(buf) >= i + 4:
                n = buf[i + 3]
                if len(buf) < i + 6 + n:
                    break
                raw = buf[i:i + 6 + n]
                assert crc16(raw[:-2]) == struct.unpack("<H", raw[-2:])[0]
                if raw[2] == 0x01:
                    data_frames.append(raw)
                buf = buf[i + 6 + n:]
    assert len(data_frames) >= 5
    seqs = [struct.unpack_from("<I", f, 4)[0] for f in data_frames[:5]]
    assert seqs == list(range(seqs[0], seqs[0] + 5))
    gz = struct.unpack_from("<i", data_frames[0], 24)[0] * 1e-6
    assert 9.7 < gz < 9.9  # the sub stands vertical at power-up


@pytest.mark.subprocess
def test_an_unknown_scenario_key_is_one_clear_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nrate_hzz = 20\n")
    out = subprocess.run([*MAGBENCH, "sim", "--scenario", str(bad), "--modbus-port", "0"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "rate_hzz" in lines[0] and "rate_hz" in lines[0]


@pytest.mark.parametrize("text, words", [
    ("speed = = 3", "TOML"),
    ("[[magnets]]\nframe = 'room'\nposition_m = [0.3, 0, 0]\nmoment_Am2 = [0, 0, 1]\n"
     "[[magnet_moves]]\nt_s = 1.0\nmagnet = 2\nposition_m = [0, 0.3, 0]\n", "magnet 2"),
    ("[faults]\nserial_drop_probability = 1.5\n", "serial_drop_probability"),
    ("[sensor]\nK = [[1, 0], [0, 1]]\n", "K"),
    ("[faults]\nstuck_axis = 'w'\n", "stuck_axis"),
])
def test_scenario_mistakes_name_the_problem(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(UserInputError, match=words):
        load_scenario(path)


def test_a_scenario_sets_magnets_faults_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        "speed = 30\nseed = 4\n"
        "[lab]\nfield_uT = 50.0\ndip_deg = 60.0\ndeclination_deg = 0.0\n"
        "[sensor]\nb = [1.0, 2.0, 3.0]\nmag_noise_uT = 0.0\n"
        "[[magnets]]\nframe = 'platform'\nposition_m = [0.2, 0, 0]\nmoment_Am2 = [0, 0, 0.1]\n"
        "[faults]\nserial_drop_probability = 0.5\n")
    sc = load_scenario(path)
    assert sc.speed == 30 and sc.seed == 4 and sc.drop_probability == 0.5
    assert sc.reference.total_uT == 50.0 and sc.reference.dip_deg == 60.0
    clock = LockstepClock()
    with clock.actor(), SimulatedBench(sc, clock=clock) as bench:
        assert len(bench.physics.magnets) == 1
        sub = SensorSub(bench.addresses.sensor_port, clock=clock)
        try:
            sub.start_streaming()
            sub.wait_samples(100, 60.0)
        finally:
            sub.close()
        c = bench.sensor.counters()
        assert c.frames_sampled >= 200
        assert 0.35 < c.frames_dropped / c.frames_sampled < 0.65


def test_a_scenario_schedules_turntable_faults_in_simulated_time(tmp_path: Path) -> None:
    path = tmp_path / "faults.toml"
    path.write_text("[[turntable_faults]]\nt_s = 2.0\nfault = 'estop'\n")
    sc = load_scenario(path)
    assert [(f.t_s, f.fault) for f in sc.turntable_faults] == [(2.0, "estop")]
    clock = LockstepClock()
    with clock.actor(), SimulatedBench(sc, clock=clock) as bench:
        client = ModbusTcpClient(bench.addresses.modbus_host, port=bench.addresses.modbus_port,
                                 timeout=2, retries=1)
        assert client.connect()
        try:
            seen = []  # (simulated time, ESTOP_OPEN: bit 3) every 10 ms
            while not (seen and seen[-1][1]) and clock.now() < 5.0:
                status = client.read_holding_registers(1, count=1, device_id=1).registers[0]
                seen.append((clock.now(), bool(status & 0b1000)))
                clock.sleep(0.01)
            assert seen[-1][1] and seen[-1][0] == pytest.approx(2.0)  # at 2 s, not before
            assert not any(pressed for _, pressed in seen[:-1])
        finally:
            client.close()


def test_a_turntable_fault_needs_a_known_name_and_an_axis(tmp_path: Path) -> None:
    path = tmp_path / "faults.toml"
    path.write_text("[[turntable_faults]]\nt_s = 1.0\nfault = 'stall'\n")
    with pytest.raises(UserInputError, match="needs axis"):
        load_scenario(path)
    path.write_text("[[turntable_faults]]\nt_s = 1.0\nfault = 'melt'\n")
    with pytest.raises(UserInputError, match="fault must be one of"):
        load_scenario(path)


@pytest.mark.realtime
@pytest.mark.subprocess
def test_an_accelerated_standalone_sim_serves_a_configured_drilling_run(tmp_path: Path) -> None:
    """`magbench sim --speed 10` in one process, `magbench run --config` in another: the
    simulator's command watchdog measures the host's keep-alives in wall time, so a host
    that keeps its own (wall) time does not trip it, whatever the simulator's speed."""
    sim = SimProcess("--modbus-port", "0", "--speed", "10", "--seed", "5")
    try:
        (tmp_path / "bench.toml").write_text(
            f'[turntable]\nhost = "{sim.host}"\nport = {sim.port}\n'
            f'[sensor]\nport = "{sim.sensor_path}"\n'
            '[store]\npath = "store.sqlite"\n')
        out = subprocess.run([*MAGBENCH, "run", "drilling-sim", "--config", "bench.toml",
                              "--set", "duration_s=20", "--set", "methods=lm"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=120,
                             input="\n" * 4)  # the technician presses Enter at each prompt
        assert out.returncode == 0, out.stdout + out.stderr
        assert "finished" in out.stdout and "watchdog" not in out.stdout
    finally:
        if sim.proc.poll() is None:
            sim.interrupt()


def test_the_thermal_drift_scenario_drifts_each_axis_by_its_own_coefficients() -> None:
    """The shipped scenario: offset and scale per axis move with temperature as stated."""
    import numpy as np

    path = Path(__file__).resolve().parents[2] / "sim_drivers/scenarios/thermal-drift.toml"
    sc = load_scenario(path)
    assert sc.thermal.scale_tc_per_c == (-6e-4, 4e-4, 5e-4)
    physics = sc.physics()
    quiet = dataclasses.replace(sc.thermal, noise_c=0.0)
    physics.thermal = quiet
    physics.errors = dataclasses.replace(physics.errors, mag_noise_uT=0.0)
    t = np.array([0.0, 3000.0])  # 22 °C at power-up, settled near 40 °C
    r = physics.sample(t, np.zeros(2), np.zeros(2))
    dT = quiet.true_temp_c(t) - quiet.ref_c
    L_B = (r.m_uT - physics.errors.b - np.outer(dT, quiet.offset_tc_uT_per_c)) \
        / (1.0 + np.outer(dT, quiet.scale_tc_per_c))
    np.testing.assert_allclose(L_B[0], L_B[1], atol=0.02)  # the same field once undone
    assert not np.allclose(r.m_uT[0], r.m_uT[1], atol=0.1)  # and it did drift
