"""The rule for bad CSV cells (issue 9, item 3, shared with the link-integrity issue):
non-numeric, non-finite or overflowing cells exit 2; finite out-of-range samples are
removed as outliers; exit 2 if fewer than the minimum samples remain; duplicate column
names exit 2 (the first used to win)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.app import cli
from bench.errors import UserInputError
from bench.reference.samples import load_csv, parse_cell, save_csv
from sim_drivers.datasets import full_attitude

HEADER = "t_s,gx,gy,gz,mx,my,mz"


@pytest.fixture(scope="module")
def data():
    return full_attitude(200, seed=5)


def lines_of(data) -> list[str]:
    rows = np.column_stack([data.samples.t_s, data.samples.g, data.samples.m])
    return [HEADER] + [",".join(repr(float(v)) for v in row) for row in rows]


def write(tmp_path, lines, name="s.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def set_cell(lines, row, column, text):
    lines = list(lines)
    cells = lines[row].split(",")
    cells[HEADER.split(",").index(column)] = text
    lines[row] = ",".join(cells)
    return lines


def exits_2(capsys, data, path, out_json):
    rc = cli.main(["calibrate", str(path), "--field", repr(data.field_uT), "--dip",
                   repr(data.dip_deg), "--json", str(out_json)])
    _, err = capsys.readouterr()
    assert rc == 2
    assert err.startswith("magbench: error:") and len(err.strip().splitlines()) == 1
    assert not out_json.exists()
    return err


@pytest.mark.parametrize(("cell", "says"), [
    ("abc", "is not a number"), ("12.5.1", "is not a number"), ("1_000", "is not a number"),
    ("٣٤", "is not a number"), ("0x1p3", "is not a number"), ("nan", "not a finite number"),
    ("-inf", "not a finite number"), ("Infinity", "not a finite number"),
    ("1e999", "overflows"), ("-4e400", "overflows"),
])
def test_bad_cells_exit_2(tmp_path, capsys, data, cell, says):
    path = write(tmp_path, set_cell(lines_of(data), 7, "my", cell))
    err = exits_2(capsys, data, path, tmp_path / "out.json")
    assert "line 8" in err and "column my" in err and says in err


@pytest.mark.parametrize("cell", ["12", "-0.5", "+3.", ".25", "1e-05", "6.02E+23", " 7 "])
def test_plain_numbers_are_numbers(cell):
    value, problem = parse_cell(cell.strip())
    assert problem is None and value == float(cell)


def test_finite_out_of_range_sample_is_an_outlier_not_an_error(tmp_path, capsys, data):
    path = write(tmp_path, set_cell(lines_of(data), 3, "mx", "1e300"))
    assert load_csv(path).m[2, 0] == 1e300
    out_json = tmp_path / "out.json"
    rc = cli.main(["calibrate", str(path), "--method", "lm", "--field", repr(data.field_uT),
                   "--dip", repr(data.dip_deg), "--json", str(out_json)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out_json.read_text())
    assert doc["outliers"] == {"count": 1, "t_s": [float(data.samples.t_s[2])],
                               "reason": ["range"]}
    assert doc["metrics"]["samples"] == 199
    assert doc["metrics"]["field_error_rms_uT"] < 0.1


def test_too_few_samples_left_after_outliers_exit_2(tmp_path, capsys, data):
    lines = lines_of(data)[:41]  # 40 samples
    for row in range(1, 16):
        lines = set_cell(lines, row, "mz", "-3000")
    err = exits_2(capsys, data, write(tmp_path, lines), tmp_path / "out.json")
    assert "remain after removing 15 outliers" in err


@pytest.mark.parametrize("header", ["t_s,gx,gy,gz,mx,my,mx", "t_s,gx,gy,gz,mx,my,mz,mz",
                                    "t_s,gx,gy,gz,mx,my,mz,temp_c,temp_c"])
def test_duplicate_column_names_exit_2(tmp_path, capsys, data, header):
    lines = lines_of(data)
    extra = len(header.split(",")) - 7
    body = [row + ",1.0" * extra for row in lines[1:]] if extra else lines[1:]
    if header.endswith("mx"):
        body = [",".join(row.split(",")[:6] + [row.split(",")[4]]) for row in lines[1:]]
    err = exits_2(capsys, data, write(tmp_path, [header, *body]), tmp_path / "out.json")
    assert "more than once" in err
    with pytest.raises(UserInputError, match="more than once"):
        load_csv(tmp_path / "s.csv")


def test_a_saved_set_reads_back(tmp_path, data):
    path = tmp_path / "round.csv"
    save_csv(data.samples, path)
    np.testing.assert_array_equal(load_csv(path).m, data.samples.m)
