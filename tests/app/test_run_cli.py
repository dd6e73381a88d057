"""`magbench run / runs / show / export / config check` as a technician types them.

In-process (``main([...])`` in the test's folder), except where a real process is the point:
kill -9 and Ctrl-C / SIGTERM mid-run (marked ``subprocess``)."""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.app.cli import main
from bench.reference.samples import load_csv
from bench.store import Store

REPO = Path(__file__).resolve().parents[2]  # not the working directory: pytest runs anywhere
MAGBENCH = [sys.executable, "-m", "bench.app.cli"]


def magbench(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """The CLI in-process, in ``cwd``: its exit code, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err):
        code = main(list(args))
    return subprocess.CompletedProcess(["magbench", *args], code, out.getvalue(),
                                       err.getvalue())


def one_error_line(out: subprocess.CompletedProcess) -> str:
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("magbench: error:"), out.stderr
    assert "Traceback" not in out.stderr
    return lines[0]


@pytest.mark.parametrize("args, words", [
    (("run", "azimuth-swep", "--sim"), "unknown procedure"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate=6"), "no parameter 'rate'"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=fast"), "must be a number"),
    (("run", "azimuth-sweep", "--sim", "--set", "rate_deg_s=600"), "must be ≤ 60"),
    (("run", "azimuth-sweep", "--scenario", "x.toml"), "need --sim"),
    (("show", "R-20990101-0001"), "no run"),
])
def test_mistakes_are_one_clear_line(tmp_path: Path, args, words) -> None:
    assert words in one_error_line(magbench(*args, cwd=tmp_path))


def test_a_bad_configuration_file_names_the_key(tmp_path: Path) -> None:
    (tmp_path / "bench.toml").write_text("[turntable]\nprot = 5020\n")
    line = one_error_line(magbench("run", "azimuth-sweep", "--sim", "--config", "bench.toml",
                                   cwd=tmp_path))
    assert "prot" in line and "port" in line
    line = one_error_line(magbench("config", "check", "--config", "missing.toml",
                                   cwd=tmp_path))
    assert "missing.toml" in line


def test_config_check_talks_to_the_simulated_bench(tmp_path: Path) -> None:
    out = magbench("config", "check", "--sim", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "turntable: connected" in out.stdout and "sensor sub: MAGSUB-3X" in out.stdout


def start_sweep(tmp_path: Path, *timing: str) -> subprocess.Popen:
    """A simulated sweep in its own process, as a technician starts it: slow and in real
    time (speed 5) unless ``timing`` says otherwise."""
    return subprocess.Popen([*MAGBENCH, "run", "azimuth-sweep", "--sim",
                             *(timing or ("--speed", "5")), "--set", "methods=lm"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(REPO)))


def wait_until_recording(db: Path, n: int, timeout_s: float = 60.0) -> int:
    """Samples of the first revolution in the store, once there are at least ``n``."""
    deadline = time.monotonic() + timeout_s
    stored = 0
    while stored < n and time.monotonic() < deadline:
        time.sleep(0.2)
        if db.exists():
            with sqlite3.connect(db) as conn, contextlib.suppress(sqlite3.OperationalError):
                stored = conn.execute("SELECT count(*) FROM samples WHERE segment = "
                                      "'rev 1'").fetchone()[0]
    assert stored >= n, "the run never started recording"
    return stored


@pytest.mark.realtime
@pytest.mark.subprocess
def test_kill_9_mid_run_leaves_an_interrupted_run_with_its_samples(tmp_path: Path) -> None:
    proc = start_sweep(tmp_path)
    db = tmp_path / "magbench-data" / "magbench.sqlite"
    try:
        stored = wait_until_recording(db, 100)
        time.sleep(1.0)  # let it record on: the store must keep all but the last second
        before_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = magbench("runs", cwd=tmp_path)
    assert out.returncode == 0
    assert "interrupted" in out.stdout
    with Store.open(db) as store:
        run = store.list_runs(1)[0]
        assert run.status == "interrupted"
        rows = store.sample_rows(run.ref, ["rev 1"])
        assert len(rows) >= stored
        # the last stored sample arrived within a second of the kill
        assert before_kill - rows[-1].host_time_s < 1.0
    export = magbench("export", run.uid, "--csv", "rev1.csv", "--segment", "rev 1",
                      cwd=tmp_path)
    assert export.returncode == 0, export.stderr
    assert len(load_csv(tmp_path / "rev1.csv")) == len(rows)
    show = magbench("show", run.uid, cwd=tmp_path)
    assert show.returncode == 0 and "interrupted" in show.stdout
    with Store.open(db) as store:  # every committed record verifies: unsealed, not tampered
        records = len(store.chain_records(run.ref))
    assert f"records unsealed (interrupted), chain verified up to record {records}\n" in \
        show.stdout


@pytest.mark.subprocess
@pytest.mark.parametrize("signum, code, words", [
    (signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_ctrl_c_or_sigterm_mid_run_stops_and_records_an_aborted_run(
        tmp_path: Path, signum: int, code: int, words: str) -> None:
    proc = start_sweep(tmp_path, "--lockstep")
    db = tmp_path / "magbench-data" / "magbench.sqlite"
    try:
        stored = wait_until_recording(db, 50)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err
    with Store.open(db) as store:
        run = store.list_runs(1)[0]
        assert run.status == "aborted" and words in run.outcome
        assert "stop not confirmed" not in run.outcome  # the table was stopped
        assert run.devices["turntable"]["map_version"] == 1
        assert len(store.sample_rows(run.ref, ["rev 1"])) >= stored


def test_no_turntable_at_the_configured_address_is_one_clear_line(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "bench.toml").write_text(f"[turntable]\nport = {port}\n")
    out = magbench("run", "azimuth-sweep", "--config", "bench.toml", cwd=tmp_path)
    assert out.returncode == 4, out.stderr  # a device unreachable before the run
    [line] = out.stderr.splitlines()
    assert line.startswith("magbench: device error: ") and "Traceback" not in out.stderr
    assert f"127.0.0.1:{port}" in line and "[turntable]" in line
    assert not (tmp_path / "magbench-data" / "magbench.sqlite").exists() or \
        "running" not in magbench("runs", cwd=tmp_path).stdout


@pytest.mark.slow  # a lock-step calibration and verification: about 5 CPU-s
def test_exit_codes_follow_the_status_and_the_verdict(tmp_path: Path) -> None:
    """0 for a finished run, 1 for a finished verification whose checks fail (stored as
    `finished FAIL`), 2 for bad input: the README's table, through ``main`` (which the
    console script exits with: tests/app/test_cli.py)."""
    lockstep = ("--sim", "--lockstep")
    fast_plan = ("--set", "tilts_deg=0,90", "--set", "reclamp_rolls_deg=90",
                 "--set", "reclamp_tilts_deg=45", "--set", "rate_deg_s=120")
    calib = magbench("run", "multi-position", *lockstep, *fast_plan, cwd=tmp_path)
    assert calib.returncode == 0, calib.stdout + calib.stderr
    uid = re.search(r"run (R-\d{8}-\d{4}): finished", calib.stdout).group(1)
    # limits far below the noise floor: a good calibration, a failed verification
    (tmp_path / "strict.toml").write_text("[tolerances]\nazimuth_deg = 0.0001\n")
    check = magbench("run", "verification", *lockstep, "--config", "strict.toml",
                     "--set", f"calibration={uid}", "--set", "tilts_deg=60",
                     "--set", "azimuths_deg=0,90", "--set", "samples_per_station=5",
                     cwd=tmp_path)
    assert check.returncode == 1, check.stdout + check.stderr
    assert "finished FAIL" in check.stdout and "verification FAIL" in check.stdout
    listing = magbench("runs", cwd=tmp_path).stdout
    assert "finished FAIL" in listing
    assert magbench("run", "verification", *lockstep, "--set", "calibration=R-19990101-0001",
                    cwd=tmp_path).returncode == 2
    assert magbench("run", "drilling-sim", "--lockstep", cwd=tmp_path).returncode == 2


def test_a_run_on_a_bench_with_a_key_is_sealed_and_a_wrong_passphrase_runs_nothing(
        tmp_path: Path) -> None:
    from bench.integrity.keys import KeyStore

    KeyStore(tmp_path / "magbench-data" / "keys").init_lab("ca-secret", "Lab", "bench-7",
                                                          "bench-secret")
    secret = tmp_path / "pass.txt"
    secret.write_text("wrong-one\n")
    refused = magbench("run", "noise-check", "--sim", "--lockstep", "--set", "samples=20",
                       "--passphrase-file", str(secret), cwd=tmp_path)
    assert "the bench key: wrong passphrase" in one_error_line(refused)
    assert "no runs yet" in magbench("runs", cwd=tmp_path).stdout
    secret.write_text("bench-secret\n")
    out = magbench("run", "noise-check", "--sim", "--lockstep", "--set", "samples=20",
                   "--passphrase-file", str(secret), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    sealed = re.search(r"records: (\d+) chained, sealed by bench-7", out.stdout)
    assert sealed, out.stdout
    uid = re.search(r"run (R-\d{8}-\d{4})", out.stdout).group(1)
    show = magbench("show", uid, cwd=tmp_path)
    assert "  records chain intact, sealed by bench-7\n" in show.stdout
