"""Every class of bad input, as a new user would try it: exit 2 (or 4 for a device not
there), exactly one stderr line, no traceback, no run stored, no file left behind, and the
simulated turntable never enabled.

The CLI runs in-process (``cli.main``) so that a spy on the real driver's ``enable`` can
see whether the table was ever switched on; the drivers and the simulated bench are real.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import pytest

from bench.app import cli
from drivers.modbus_turntable import ModbusTurntable

CONFIGS = {
    "tolerance-inf": "[tolerances]\nazimuth_deg = inf\n",
    "tolerance-nan": "[tolerances]\ntotal_field_nT = nan\n",
    "rate-negative": "[sensor]\nrate_hz = -5\n",
    "rate-unsupported": "[sensor]\nrate_hz = 7\n",
    "retries-negative": "[turntable]\nretries = -3\n",
    "device-id-300": "[turntable]\ndevice_id = 300\n",
    "baudrate-0": "[turntable]\nbaudrate = 0\n",
    "timeout-negative": "[turntable]\ntimeout_s = -1\n",
    "timeout-nan": "[turntable]\ntimeout_s = nan\n",
    "quoted-number": "[sensor]\nrate_hz = \"20\"\n",
    "unknown-section": "[sensr]\nrate_hz = 20\n",
    "unknown-key": "[sensor]\nrat_hz = 20\n",
    "latitude-100": "[location]\nlat_deg = 100\n",
    "prefix-lower": "[laboratory]\ncertificate_prefix = \"mbl\"\n",
    "decision-rule": "[decision]\nrule = \"lenient\"\n",
    "scenario-nan": "[sensor]\nmag_noise_uT = nan\n",
    "scenario-missing-key": "[[magnets]]\nposition_m = [0.3, 0, 0]\nmoment_Am2 = [0, 0, 1]\n"
                            "[[magnet_moves]]\nt_s = 3.0\n",
}

# (arguments, words the one line must contain); "{cfg:NAME}" is replaced by that file
CASES: list[tuple[tuple[str, ...], str]] = [
    *[(("run", "noise-check", "--sim", "--config", f"{{cfg:{name}}}"), key)
      for name, key in [("tolerance-inf", "azimuth_deg"), ("tolerance-nan", "total_field_nT"),
                        ("rate-negative", "rate_hz"), ("rate-unsupported", "1, 5, 10"),
                        ("retries-negative", "retries"), ("device-id-300", "device_id"),
                        ("baudrate-0", "baudrate"), ("timeout-negative", "timeout_s"),
                        ("timeout-nan", "timeout_s"), ("quoted-number", "rate_hz"),
                        ("unknown-section", "did you mean 'sensor'"),
                        ("unknown-key", "did you mean 'rate_hz'"),
                        ("latitude-100", "lat_deg"), ("prefix-lower", "certificate_prefix"),
                        ("decision-rule", "simple or guard-band")]],
    (("config", "check", "--config", "{cfg:tolerance-inf}"), "finite"),
    (("run", "noise-check", "--sim", "--scenario", "{cfg:scenario-nan}"), "mag_noise_uT"),
    (("run", "noise-check", "--sim", "--scenario", "{cfg:scenario-missing-key}"),
     "missing key 'magnet'"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=nan"), "rate_deg_s=nan"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=inf"), "finite"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=1e999"), "finite"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=600"), "≤ 60"),
    (("run", "azimuth-sweep", "--sim", "--set", "methods=foo"), "choose one of pso"),
    (("run", "azimuth-sweep", "--sim", "--set", "methods="), "at least 1"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate=6"), "did you mean 'rate_deg_s'"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s"), "key=value"),
    (("run", "azimuth-sweep", "--sim", "--set", "seed=-1"), "≥ 0"),
    (("run", "azimuth-sweep", "--sim", "--set", "magnet_positions=2.5"), "integer"),
    (("run", "multi-position", "--sim", "--set", "tilts_deg=0,nan"), "finite"),
    (("run", "verification", "--sim", "--set", "calibration=latest"), "wrong form"),
    (("run", "no-such-procedure", "--sim"), "unknown procedure"),
    *[(("run", "noise-check", "--sim", "--speed", speed), "--speed")
      for speed in ("nan", "inf", "1e9", "0", "-3", "fast")],
    (("run", "noise-check", "--lockstep"), "need --sim"),
    (("sim", "--seed", "-1"), "--seed"),
    (("sim", "--speed", "nan"), "--speed"),
    (("sim", "--modbus-port", "70000"), "--modbus-port"),
    (("calibrate", "x.csv", "--seed", "-1"), "--seed"),
    (("calibrate", "x.csv", "--field", "nan"), "--field"),
    (("calibrate", "x.csv", "--population", "2"), "--population"),
    (("calibrate", "x.csv", "--iterations", "0"), "--iterations"),
    (("runs", "--limit", "-1"), "--limit"),
    (("show", "99999999999999999999999"), "99999999999999999999999"),
    (("show", "R-20990101-0001"), "no run"),
]


@pytest.fixture
def enables(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts calls of the real driver's enable (it still runs)."""
    calls: list[int] = []
    real = ModbusTurntable.enable

    def spy(self: ModbusTurntable, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ModbusTurntable, "enable", spy)
    return calls


def runs_stored(folder: Path) -> int:
    db = folder / "magbench-data" / "magbench.sqlite"
    if not db.exists():
        return 0
    with sqlite3.connect(db) as conn:
        return conn.execute("SELECT count(*) FROM runs").fetchone()[0]


def files_in(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def magbench_in(folder: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any,
                *args: str) -> tuple[int, str, str]:
    monkeypatch.chdir(folder)
    code = cli.main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("args, words", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_is_one_line_before_anything_moves(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any, enables: list[int],
        args: tuple[str, ...], words: str) -> None:
    for name, text in CONFIGS.items():
        (tmp_path / f"{name}.toml").write_text(text)
    args = tuple(a.replace("{cfg:", "").replace("}", ".toml") if a.startswith("{cfg:") else a
                 for a in args)
    before = files_in(tmp_path)
    code, _, err = magbench_in(tmp_path, monkeypatch, capsys, *args)
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("magbench: error: "), err
    assert "Traceback" not in err
    assert words in lines[0], lines[0]
    assert runs_stored(tmp_path) == 0
    store = "magbench-data/magbench.sqlite"
    assert files_in(tmp_path) <= before | {store, f"{store}-wal", f"{store}-shm"}
    assert enables == []


def test_a_verification_with_no_calibration_is_refused_before_motion(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any,
        enables: list[int]) -> None:
    """The sub is identified (its serial finds its calibration), but nothing moves."""
    code, _, err = magbench_in(tmp_path, monkeypatch, capsys,
                               "run", "verification", "--sim", "--lockstep")
    assert code == 2, err
    [line] = err.splitlines()
    assert "no finished multi-position run of sub" in line and "calibration=" in line
    assert runs_stored(tmp_path) == 0
    assert enables == []


def test_a_device_not_there_is_exit_4_and_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any,
        enables: list[int]) -> None:
    (tmp_path / "bench.toml").write_text('[turntable]\nport = 1\n'
                                         '[sensor]\nport = "/dev/no-such-sub"\n')
    for args in (("run", "noise-check", "--config", "bench.toml"),
                 ("config", "check", "--config", "bench.toml")):
        code, out, err = magbench_in(tmp_path, monkeypatch, capsys, *args)
        assert code == 4, err
        assert "Traceback" not in err
        if args[0] == "run":
            [line] = err.splitlines()
            assert line.startswith("magbench: device error: turntable at tcp://127.0.0.1:1")
        else:  # config check tries both devices and names each
            assert "turntable: FAILED" in out and "sensor sub: FAILED" in out
            assert "/dev/no-such-sub" in out
    assert runs_stored(tmp_path) == 0
    assert enables == []


def test_the_configuration_offers_the_rates_the_sub_accepts() -> None:
    from bench.config import SENSOR_RATES_HZ
    from drivers.sensor_frames import ALLOWED_RATES_HZ

    assert SENSOR_RATES_HZ == ALLOWED_RATES_HZ


@pytest.mark.parametrize("cell", ["nan", "inf", "1e999", "n/a"])
def test_a_bad_csv_cell_is_one_line_and_no_output(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any, cell: str) -> None:
    rows = ["t_s,gx,gy,gz,mx,my,mz"] + [f"{i},0,0,9.81,{20 + i},5,40" for i in range(40)]
    rows[7] = f"6,0,0,9.81,{cell},5,40"
    (tmp_path / "s.csv").write_text("\n".join(rows) + "\n")
    code, _, err = magbench_in(tmp_path, monkeypatch, capsys, "calibrate", "s.csv",
                               "--json", "out.json")
    assert code == 2
    [line] = err.splitlines()
    assert "line 8" in line and "mx" in line, line
    assert not (tmp_path / "out.json").exists() and not (tmp_path / "out.json.part").exists()


@pytest.mark.subprocess  # the pipe is a real process's stdout
def test_a_reader_that_goes_away_ends_the_command_quietly() -> None:
    """`magbench procedures | head -1`: the pipe closes before magbench writes."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "bench.app.cli", "procedures"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert err == b""
