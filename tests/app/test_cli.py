"""``magbench calibrate``: the command-line contract other tools depend on.

Runs ``bench.app.cli.main`` in-process (output captured with capsys) on generated data with
known truth, plus one real process through the installed console script.  Every bad input
must give exit code 2, one line on stderr starting ``magbench: error:``, no traceback, and
no --json file.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from bench.app import cli
from bench.calibration import lm as classical
from bench.reference.samples import SampleSet, save_csv
from sim_drivers.datasets import full_attitude, single_axis_sweep, thermal_drift

METRIC_KEYS = ("field_error_rms_uT", "field_error_max_uT", "dip_error_rms_deg")


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    data = full_attitude(n=300, seed=3)
    path = tmp_path_factory.mktemp("full") / "full.csv"
    save_csv(data.samples, path)
    return data, path


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    data = single_axis_sweep(n=400, seed=1)
    path = tmp_path_factory.mktemp("sweep") / "sweep.csv"
    save_csv(data.samples, path)
    return data, path


def reference(data) -> list[str]:
    return ["--field", repr(data.field_uT), "--dip", repr(data.dip_deg)]


def run(capsys, *args) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def strict_json(path: Path) -> dict:
    """Parse as a strict JSON reader would: NaN and Infinity are not JSON."""
    def refuse(token):
        raise AssertionError(f"{path} holds {token}, which is not valid JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


# --- happy paths --------------------------------------------------------------------------


def test_lm_full_attitude_json_contract(full, tmp_path, capsys):
    data, path = full
    out_json = tmp_path / "out.json"
    rc, out, err = run(capsys, "calibrate", path, "--method", "lm", *reference(data),
                       "--seed", 7, "--json", out_json)
    assert rc == 0, err
    assert err == ""
    doc = strict_json(out_json)
    assert list(tmp_path.iterdir()) == [out_json], "no temporary file left behind"

    assert doc["method"] == "lm"
    K, b = doc["K"], doc["b"]
    assert isinstance(K, list) and len(K) == 3
    assert all(isinstance(row, list) and len(row) == 3 and all(map(is_number, row))
               for row in K)
    assert isinstance(b, list) and len(b) == 3 and all(map(is_number, b))
    np.testing.assert_allclose(np.array(K), data.truth.K, rtol=0, atol=0.005)
    np.testing.assert_allclose(np.array(b), data.truth.b, rtol=0, atol=0.1)

    assert is_number(doc["field_ref_uT"]) and doc["field_ref_uT"] == pytest.approx(data.field_uT)
    assert is_number(doc["dip_ref_deg"]) and doc["dip_ref_deg"] == pytest.approx(data.dip_deg)

    metrics = doc["metrics"]
    assert isinstance(metrics, dict)
    for key in METRIC_KEYS:
        assert is_number(metrics[key]), key
        assert metrics[key] >= 0, key
    assert metrics["field_error_rms_uT"] < 0.1  # the generator's noise is 0.05 µT
    assert metrics["field_error_rms_uT"] <= metrics["field_error_max_uT"]
    assert metrics["dip_error_rms_deg"] < 0.2

    obs = doc["observability"]
    assert obs["identifiable"] is True
    assert isinstance(obs["rank"], int) and obs["rank"] == 12
    assert is_number(obs["condition"]) and obs["condition"] >= 1.0
    assert obs["unobservable"] == []

    assert is_number(doc["runtime_s"]) and doc["runtime_s"] >= 0
    assert isinstance(doc["evaluations"], int) and not isinstance(doc["evaluations"], bool)
    assert doc["evaluations"] > 0
    assert doc["seed"] == 7

    assert "method lm" in out
    assert "identified" in out and "NOT identifiable" not in out
    assert "300 samples" in out
    assert f"wrote {out_json}" in out


def test_json_replaces_an_older_result(full, tmp_path, capsys):
    data, path = full
    out_json = tmp_path / "out.json"
    out_json.write_text("stale")
    rc, _, err = run(capsys, "calibrate", path, "--method", "lm", *reference(data),
                     "--json", out_json)
    assert rc == 0, err
    assert strict_json(out_json)["method"] == "lm"


def test_single_axis_auto_is_reported_unidentifiable(sweep, tmp_path, capsys):
    data, path = sweep
    out_json = tmp_path / "sweep.json"
    rc, out, err = run(capsys, "calibrate", path, "--method", "auto", *reference(data),
                       "--json", out_json)
    assert rc == 0, err
    obs = strict_json(out_json)["observability"]
    assert obs["identifiable"] is False
    assert obs["rank"] < 12
    assert isinstance(obs["unobservable"], list)
    assert all(isinstance(msg, str) for msg in obs["unobservable"])
    assert any("one axis" in msg for msg in obs["unobservable"]), obs["unobservable"]
    # what the sub-model does identify, and that the full model is not (issue 20)
    assert obs["identified"] == "heading-plane"
    assert ("heading identified in the rotation plane (sub-model); full model not "
            "identifiable:") in out and "one axis" in out


def iso_K(capsys, path, data, seed: int) -> list[list[float]]:
    out_json = path.parent / f"iso-{seed}.json"
    out_json.unlink(missing_ok=True)
    rc, _, err = run(capsys, "calibrate", path, "--method", "iso", *reference(data),
                     "--seed", seed, "--population", 10, "--iterations", 30,
                     "--json", out_json)
    assert rc == 0, err
    doc = strict_json(out_json)
    assert doc["seed"] == seed and doc["method"] == "iso"
    return doc["K"]


def test_same_seed_gives_the_same_result(full, capsys):
    data, path = full
    first = iso_K(capsys, path, data, 5)
    again = iso_K(capsys, path, data, 5)
    assert first == again  # bit for bit
    assert iso_K(capsys, path, data, 6) != first  # the seed does reach the optimiser


# --- bad input ----------------------------------------------------------------------------


def fails_cleanly(capsys, args, out_json: Path, *keywords: str, stdout_empty=True) -> str:
    """Exit 2, one 'magbench: error:' line naming the problem, no traceback, no JSON."""
    assert not out_json.exists()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # the real CLI would print these on stderr
        rc, out, err = run(capsys, *args, "--json", out_json)
    assert rc == 2, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("magbench: error: ")
    assert len(lines[0]) > len("magbench: error: ") + 10
    assert "Traceback" not in err
    for word in keywords:
        assert word in lines[0], (word, lines[0])
    assert [str(w.message) for w in caught] == []
    if stdout_empty:
        assert out == ""
    assert not out_json.exists()
    assert not out_json.with_name(out_json.name + ".part").exists()
    return lines[0]


def write_cells(path: Path, source: Path, edit) -> Path:
    """A copy of a good CSV with its lines (header first) changed by ``edit``."""
    lines = source.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    return path


def set_cell(lines: list[str], line_no: int, column: int, value: str) -> list[str]:
    cells = lines[line_no - 1].split(",")
    cells[column] = value
    lines[line_no - 1] = ",".join(cells)
    return lines


def test_missing_file(full, tmp_path, capsys):
    data, _ = full
    fails_cleanly(capsys, ["calibrate", tmp_path / "nope.csv", *reference(data)],
                  tmp_path / "out.json", "nope.csv", "no such file")


def test_missing_column(full, tmp_path, capsys):
    data, good = full

    def drop_mz(lines):
        return [line.rsplit(",", 1)[0] for line in lines]

    bad = write_cells(tmp_path / "nomz.csv", good, drop_mz)
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "missing column", "mz")


def test_misnamed_column(full, tmp_path, capsys):
    data, good = full
    bad = write_cells(tmp_path / "Mx.csv", good,
                      lambda lines: [lines[0].replace("mx", "Mx"), *lines[1:]])
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "rename 'Mx' to 'mx'")


def test_non_numeric_cell(full, tmp_path, capsys):
    data, good = full
    bad = write_cells(tmp_path / "text.csv", good, lambda lines: set_cell(lines, 42, 5, "n/a"))
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "line 42", "column my", "'n/a'", "not a number")


def test_nan_row(full, tmp_path, capsys):
    data, good = full

    def nan_row(lines):
        lines[99] = ",".join(["nan"] * 7)
        return lines

    bad = write_cells(tmp_path / "nan.csv", good, nan_row)
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "line 100", "nan")


def test_too_few_samples(full, tmp_path, capsys):
    data, good = full
    bad = write_cells(tmp_path / "short.csv", good, lambda lines: lines[:21])
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "only 20 samples", "30")


def test_empty_file(full, tmp_path, capsys):
    data, _ = full
    bad = tmp_path / "empty.csv"
    bad.write_text("")
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "empty")


def test_magnetometer_in_nT(full, tmp_path, capsys):
    data, _ = full
    s = data.samples
    bad = tmp_path / "nT.csv"
    save_csv(SampleSet(s.t_s, s.g, s.m * 1000.0), bad)
    fails_cleanly(capsys, ["calibrate", bad, *reference(data)], tmp_path / "out.json",
                  "nT", "divide by 1000")


def test_field_given_in_nT(full, tmp_path, capsys):
    data, path = full
    fails_cleanly(capsys, ["calibrate", path, "--field", 52840, "--dip", data.dip_deg],
                  tmp_path / "out.json", "--field 52840", "nT", "52.84")


def test_field_out_of_range(full, tmp_path, capsys):
    data, path = full
    fails_cleanly(capsys, ["calibrate", path, "--field", 5, "--dip", data.dip_deg],
                  tmp_path / "out.json", "--field 5", "outside", "µT")


def test_json_into_a_missing_folder(full, tmp_path, capsys):
    data, path = full
    out_json = tmp_path / "no" / "such" / "out.json"
    fails_cleanly(capsys, ["calibrate", path, "--method", "lm", *reference(data)], out_json,
                  "does not exist", str(out_json.parent))
    assert not (tmp_path / "no").exists()


def test_json_path_is_a_folder(full, tmp_path, capsys):
    data, path = full
    folder = tmp_path / "results"
    folder.mkdir()
    rc, out, err = run(capsys, "calibrate", path, "--method", "lm", *reference(data),
                       "--json", folder)
    assert rc == 2 and out == ""
    assert err.splitlines() == [f"magbench: error: --json {folder} is a folder; give a file "
                                f"name, e.g. {folder / 'result.json'}"]
    assert folder.is_dir() and list(folder.iterdir()) == []
    assert list(tmp_path.iterdir()) == [folder], "no results.part left behind"


def test_json_write_failure(full, tmp_path, capsys, monkeypatch):
    data, path = full

    def disk_full(self, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "replace", disk_full)
    line = fails_cleanly(capsys, ["calibrate", path, "--method", "lm", *reference(data)],
                         tmp_path / "out.json", "cannot write", "No space left",
                         stdout_empty=False)
    assert "out.json" in line


def test_date_outside_the_model(full, tmp_path, capsys):
    _, path = full
    fails_cleanly(capsys, ["calibrate", path, "--date", "2040-01-01"], tmp_path / "out.json",
                  "2040-01-01", "WMM2025", "--field and --dip")


def test_bad_optimiser_settings(full, tmp_path, capsys):
    data, path = full
    fails_cleanly(capsys, ["calibrate", path, "--method", "pso", *reference(data),
                           "--population", 2], tmp_path / "out.json", "--population")


def test_identical_magnetometer_readings(full, tmp_path, capsys):
    """Readings that cannot determine K: caught as bad input before any solver runs."""
    data, _ = full
    s = data.samples
    bad = tmp_path / "stuck.csv"
    save_csv(SampleSet(s.t_s, s.g, np.tile(s.m[0], (len(s), 1))), bad)
    for method in ("lm", "auto"):
        fails_cleanly(capsys, ["calibrate", bad, "--method", method, *reference(data)],
                      tmp_path / "out.json", "all magnetometer readings are the same")


def test_readings_on_a_line(full, tmp_path, capsys):
    """Two dead axes: the planar solver used to crash with LinAlgError on these."""
    data, _ = full
    s = data.samples
    bad = tmp_path / "line.csv"
    save_csv(SampleSet(s.t_s, s.g, s.m * [1.0, 0.0, 0.0]), bad)
    fails_cleanly(capsys, ["calibrate", bad, "--method", "auto", *reference(data)],
                  tmp_path / "out.json", "my and mz", "line")


def test_singular_K(full, tmp_path, capsys, monkeypatch):
    """A solver that returns a singular K is reported as bad data, not written."""
    data, path = full

    def singular(g, m, field_uT, dip_deg, loss="linear"):
        theta = np.zeros(12)
        theta[0] = 1.0  # K = diag(1, 0, 0)
        return classical.LMFit(theta, True, 1, "ellipsoid", "stub")

    monkeypatch.setattr(classical, "calibrate_lm", singular)
    fails_cleanly(capsys, ["calibrate", path, "--method", "lm", *reference(data)],
                  tmp_path / "out.json", "lm:", "cannot be inverted")


def test_solver_breakdown(full, tmp_path, capsys, monkeypatch):
    """A numerical breakdown inside a solver is one clean line too, not a traceback."""
    data, path = full

    def breaks(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(classical, "calibrate_lm", breaks)
    fails_cleanly(capsys, ["calibrate", path, "--method", "lm", *reference(data)],
                  tmp_path / "out.json", "SVD did not converge", "record more attitudes")


def test_unknown_method_is_an_argparse_error(full, tmp_path, capsys):
    _, path = full
    out_json = tmp_path / "out.json"
    assert cli.main(["calibrate", str(path), "--method", "magic", "--json", str(out_json)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "Traceback" not in err
    assert err.splitlines() == [err.strip()]  # one line, like every other mistake
    assert err.startswith("magbench: error: magbench calibrate: argument --method")
    assert "invalid choice: 'magic'" in err
    assert not out_json.exists()


@pytest.mark.subprocess
def test_console_script_exit_code_and_stderr(full, tmp_path):
    """One real process: the installed entry point runs, and exit code 2 reaches the shell."""
    data, path = full
    script = Path(sys.executable).with_name("magbench")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "bench.app.cli"]
    out_json = tmp_path / "out.json"
    proc = subprocess.run(
        [*command, "calibrate", str(path), "--method", "lm", "--field", "52840",
         "--dip", str(data.dip_deg), "--json", str(out_json)],
        capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    assert proc.stderr.splitlines() == [
        "magbench: error: --field 52840 looks like nT; give the total field in µT (e.g. 52.84)"]
    assert not out_json.exists()


def test_thermal_flag_chooses_the_temperature_model(tmp_path, capsys):
    data = thermal_drift(n=600, seed=2)
    path = tmp_path / "warm.csv"
    save_csv(data.samples, path)
    models = {}
    for choice in ("linear", "off"):
        out_json = tmp_path / f"{choice}.json"
        rc, out, err = run(capsys, "calibrate", path, "--method", "lm", "--thermal", choice,
                           *reference(data), "--json", out_json)
        assert rc == 0, err
        models[choice] = strict_json(out_json)["thermal"]
    assert models["linear"]["model"] == "linear" and len(models["linear"]["dk_dT_per_c"]) == 3
    assert models["off"]["model"] == "off"
    rc, _, err = run(capsys, "calibrate", path, "--thermal", "warm")
    assert rc == 2 and "--thermal" in err
