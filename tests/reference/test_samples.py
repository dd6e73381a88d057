"""bench.reference.samples: the samples CSV of ``magbench calibrate`` — reading it back exactly,
and one
clear UserInputError (naming the problem and the fix) for every kind of bad file.

Bad files are written by hand from a small generated data set, so each case changes exactly
one thing in an otherwise valid file.  Line numbers count from 1 with the header on line 1.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from bench.errors import UserInputError
from bench.reference.samples import MIN_SAMPLES, REQUIRED, SampleSet, load_csv, save_csv
from sim_drivers.datasets import full_attitude, single_axis_sweep

N = 40  # comfortably above MIN_SAMPLES


def columns(n: int = N, seed: int = 0) -> dict[str, list[str]]:
    """The required columns of a valid data set, as the text cells of a CSV."""
    s = full_attitude(n=n, seed=seed).samples
    data = {"t_s": s.t_s, "gx": s.g[:, 0], "gy": s.g[:, 1], "gz": s.g[:, 2],
            "mx": s.m[:, 0], "my": s.m[:, 1], "mz": s.m[:, 2]}
    return {name: [repr(float(v)) for v in values] for name, values in data.items()}


def write(path: Path, cols: dict[str, list[str]], prefix: str = "") -> Path:
    """A CSV with the columns in the dict's order (the header is the keys)."""
    rows = zip(*cols.values(), strict=True)
    text = ",".join(cols) + "\n" + "".join(",".join(r) + "\n" for r in rows)
    path.write_text(prefix + text, encoding="utf-8")
    return path


def error_of(path: Path) -> str:
    with pytest.raises(UserInputError) as info:
        load_csv(path)
    message = str(info.value)
    assert "\n" not in message, "the CLI prints the message as one line"
    return message


# --- reading valid files ------------------------------------------------------------------


def assert_same(a: SampleSet, b: SampleSet) -> None:
    for name in ("t_s", "g", "m", "temp_c", "outer_deg", "inner_deg"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            assert y is None, name
        else:
            assert y is not None, name
            np.testing.assert_array_equal(y, x, err_msg=name)


def test_round_trip_required_columns_only(tmp_path):
    original = full_attitude(n=60, seed=1).samples
    path = tmp_path / "run.csv"
    save_csv(original, path)
    assert path.read_text().splitlines()[0] == ",".join(REQUIRED)
    assert not (tmp_path / "run.csv.part").exists()
    back = load_csv(path)
    assert len(back) == 60
    assert back.temp_c is None and back.outer_deg is None and back.inner_deg is None
    assert_same(original, back)


def test_round_trip_with_optional_columns(tmp_path):
    sweep = single_axis_sweep(n=50, seed=2).samples  # has outer_deg and inner_deg
    original = SampleSet(sweep.t_s, sweep.g, sweep.m, temp_c=np.linspace(20.0, 25.0, 50),
                         outer_deg=sweep.outer_deg, inner_deg=sweep.inner_deg)
    path = tmp_path / "sweep.csv"
    save_csv(original, path)
    assert path.read_text().splitlines()[0].endswith("temp_c,outer_deg,inner_deg")
    assert_same(original, load_csv(path))


def test_utf8_bom_is_accepted(tmp_path):
    cols = columns()
    back = load_csv(write(tmp_path / "bom.csv", cols, prefix="\ufeff"))
    assert back.t_s[0] == float(cols["t_s"][0])
    assert back.m[3, 1] == float(cols["my"][3])


def test_column_order_does_not_matter(tmp_path):
    cols = columns()
    shuffled = {name: cols[name] for name in ("mz", "gx", "t_s", "my", "gz", "mx", "gy")}
    back = load_csv(write(tmp_path / "shuffled.csv", shuffled))
    expected = np.array([[float(v) for v in cols[c]] for c in ("mx", "my", "mz")]).T
    np.testing.assert_array_equal(back.m, expected)
    np.testing.assert_array_equal(back.g[:, 0], [float(v) for v in cols["gx"]])
    np.testing.assert_array_equal(back.t_s, [float(v) for v in cols["t_s"]])


def test_unknown_columns_are_ignored(tmp_path):
    cols = columns()
    cols = {"operator": ["ann"] * N, **cols, "pressure_hpa": ["1013.2"] * N}
    back = load_csv(write(tmp_path / "extra.csv", cols))
    assert len(back) == N
    assert back.temp_c is None
    np.testing.assert_array_equal(back.g[:, 2], [float(v) for v in cols["gz"]])


def test_spaces_around_names_and_cells_and_blank_lines_are_accepted(tmp_path):
    cols = columns()
    path = tmp_path / "loose.csv"
    rows = [", ".join(r) for r in zip(*cols.values(), strict=True)]
    path.write_text(" , ".join(cols) + "\n\n" + "\n".join(rows[:10]) + "\n   \n"
                    + "\n".join(rows[10:]) + "\n\n")
    back = load_csv(path)
    assert len(back) == N
    assert back.m[-1, 2] == float(cols["mz"][-1])


def test_exactly_min_samples_is_enough(tmp_path):
    assert len(load_csv(write(tmp_path / "min.csv", columns(n=MIN_SAMPLES)))) == MIN_SAMPLES


# --- bad files ----------------------------------------------------------------------------


def test_no_such_file(tmp_path):
    message = error_of(tmp_path / "nope.csv")
    assert "nope.csv" in message and "no such file" in message


def test_not_utf8(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes("t_s,gx,gy,gz,mx,my,mz,b_\xb5T\n".encode("latin-1"))
    assert "UTF-8" in error_of(path)


@pytest.mark.parametrize("text", ["", "\n\n", "  \n", "\ufeff"], ids=repr)
def test_empty_file(tmp_path, text):
    path = tmp_path / "empty.csv"
    path.write_text(text, encoding="utf-8")
    message = error_of(path)
    assert "empty" in message and "t_s,gx,gy,gz,mx,my,mz" in message


def test_header_only(tmp_path):
    path = tmp_path / "header.csv"
    path.write_text(",".join(REQUIRED) + "\n")
    assert "no samples" in error_of(path)


def test_numbers_in_first_row_instead_of_a_header(tmp_path):
    cols = columns()
    path = tmp_path / "noheader.csv"
    rows = zip(*cols.values(), strict=True)
    path.write_text("".join(",".join(r) + "\n" for r in rows))
    message = error_of(path)
    assert "numbers, not a header" in message
    assert "t_s,gx,gy,gz,mx,my,mz" in message


def test_missing_column(tmp_path):
    cols = columns()
    del cols["mz"]
    message = error_of(write(tmp_path / "nomz.csv", cols))
    assert "missing column(s) mz; expected header t_s,gx,gy,gz,mx,my,mz" in message


def test_several_missing_columns_are_all_named(tmp_path):
    cols = columns()
    del cols["t_s"], cols["gy"]
    message = error_of(write(tmp_path / "two.csv", cols))
    assert "t_s" in message and "gy" in message


@pytest.mark.parametrize("wrong, right", [("Mx", "mx"), ("m_x", "mx"), ("g_z", "gz"),
                                          ("t_sec", "t_s")])
def test_misnamed_column_gets_a_rename_suggestion(tmp_path, wrong, right):
    cols = columns()
    cols = {(wrong if name == right else name): cells for name, cells in cols.items()}
    message = error_of(write(tmp_path / "renamed.csv", cols))
    assert f"missing column(s) {right}" in message
    assert f"rename '{wrong}' to '{right}'" in message


def test_all_magnetometer_columns_misnamed_get_one_suggestion_each(tmp_path):
    cols = columns()
    cols = {("m_" + name[1] if name.startswith("m") else name): c for name, c in cols.items()}
    message = error_of(write(tmp_path / "m_xyz.csv", cols))
    for axis in "xyz":
        assert f"rename 'm_{axis}' to 'm{axis}'" in message


def bad_cell(tmp_path: Path, column: str, row: int, value: str) -> str:
    cols = columns()
    cols[column][row] = value
    return error_of(write(tmp_path / "bad.csv", cols))


def test_non_numeric_cell_names_line_and_column(tmp_path):
    message = bad_cell(tmp_path, "my", 3, "12.5.1")
    assert "line 5" in message  # header is line 1, row index 3 is line 5
    assert "column my" in message
    assert "'12.5.1' is not a number" in message


def test_nan_cell(tmp_path):
    message = bad_cell(tmp_path, "gz", 10, "NaN")
    assert "line 12" in message and "column gz" in message and "NaN" in message


def test_infinite_cell(tmp_path):
    message = bad_cell(tmp_path, "t_s", 0, "inf")
    assert "line 2" in message and "column t_s" in message and "inf" in message


def test_empty_cell(tmp_path):
    message = bad_cell(tmp_path, "mx", 7, "  ")
    assert "line 9" in message and "column mx" in message and "empty" in message


def test_empty_optional_cell_is_also_an_error(tmp_path):
    cols = columns()
    cols["temp_c"] = ["21.5"] * N
    cols["temp_c"][4] = ""
    message = error_of(write(tmp_path / "temp.csv", cols))
    assert "line 6" in message and "column temp_c" in message and "empty" in message


def test_line_numbers_count_blank_lines(tmp_path):
    """The line named is the file's line, even after blank lines the loader skips."""
    cols = columns()
    cols["mx"][5] = "abc"
    path = write(tmp_path / "gaps.csv", cols)
    lines = path.read_text().splitlines()
    text = "\n".join([lines[0], "", "", *lines[1:4], "", *lines[4:]]) + "\n"
    path.write_text(text)
    bad_line = next(i for i, line in enumerate(text.splitlines(), 1) if "abc" in line)
    assert bad_line == 10
    message = error_of(path)
    assert re.search(r"\bline 10\b", message), message


@pytest.mark.parametrize("cells", [6, 8])
def test_ragged_row(tmp_path, cells):
    cols = columns()
    path = write(tmp_path / "ragged.csv", cols)
    lines = path.read_text().splitlines()
    if cells == 6:
        lines[6] = lines[6].rsplit(",", 1)[0]  # the row on line 7 loses its last cell
    else:
        lines[6] += ",0.0"  # or gains one
    path.write_text("\n".join(lines) + "\n")
    message = error_of(path)
    assert f"line 7 has {cells} cells, the header has 7" in message


def test_too_few_samples(tmp_path):
    message = error_of(write(tmp_path / "short.csv", columns(n=MIN_SAMPLES - 1)))
    assert f"only {MIN_SAMPLES - 1} samples" in message
    assert f"at least {MIN_SAMPLES}" in message


def scaled(tmp_path: Path, names: tuple[str, ...], factor: float) -> str:
    cols = columns()
    for name in names:
        cols[name] = [repr(float(v) * factor) for v in cols[name]]
    return error_of(write(tmp_path / "units.csv", cols))


def test_magnetometer_in_nT(tmp_path):
    message = scaled(tmp_path, ("mx", "my", "mz"), 1000.0)  # readings ~50 000
    assert "nT" in message and "µT" in message and "divide by 1000" in message


def test_gravity_in_g_units(tmp_path):
    message = scaled(tmp_path, ("gx", "gy", "gz"), 1 / 9.80665)  # magnitude ~1.0
    assert "g units" in message and "9.80665" in message and "m/s²" in message


def test_gravity_far_off_gets_no_g_unit_hint(tmp_path):
    message = scaled(tmp_path, ("gx", "gy", "gz"), 100.0)
    assert "m/s²" in message and "g units" not in message


def test_all_magnetometer_readings_identical(tmp_path):
    cols = columns()
    for name in ("mx", "my", "mz"):
        cols[name] = [cols[name][0]] * N
    message = error_of(write(tmp_path / "stuck.csv", cols))
    assert "all magnetometer readings are the same" in message


def test_two_dead_magnetometer_axes(tmp_path):
    cols = columns()
    cols["my"] = ["0.0"] * N
    cols["mz"] = ["0.0"] * N
    message = error_of(write(tmp_path / "dead.csv", cols))
    assert "my and mz" in message and "line" in message


def test_one_constant_magnetometer_axis_is_allowed(tmp_path):
    """A noise-free vertical axis in a turntable sweep may read one value throughout."""
    cols = columns()
    cols["mz"] = ["-40.0"] * N
    assert np.all(load_csv(write(tmp_path / "flat.csv", cols)).m[:, 2] == -40.0)
