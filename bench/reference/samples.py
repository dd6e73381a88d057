"""Sample sets: the calibration input, and its CSV format (the ``magbench calibrate`` contract).

CSV: a header row; required columns ``t_s,gx,gy,gz,mx,my,mz``; optional
``temp_c,outer_deg,inner_deg,pair_bound_s``.  g is the gravity vector in sensor axes (m/s²),
m the raw magnetometer reading (µT); ``pair_bound_s`` bounds the error of the time at which
the table angles were taken for the sample (the bench's export carries it).
"""

from __future__ import annotations

import csv
import difflib
import math
import re
import warnings
from array import array
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bench.errors import UserInputError

REQUIRED = ("t_s", "gx", "gy", "gz", "mx", "my", "mz")
OPTIONAL = ("temp_c", "outer_deg", "inner_deg", "pair_bound_s")
MIN_SAMPLES = 30
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NON_FINITE = {"nan", "inf", "infinity"}
FORMAT_HINT = "expected header t_s,gx,gy,gz,mx,my,mz[,temp_c,outer_deg,inner_deg,pair_bound_s]"


@dataclass
class SampleSet:
    """Time-stamped gravity (m/s²) and raw magnetometer (µT) vectors in sensor axes."""

    t_s: NDArray[np.float64]
    g: NDArray[np.float64]
    m: NDArray[np.float64]
    temp_c: NDArray[np.float64] | None = None
    outer_deg: NDArray[np.float64] | None = None
    inner_deg: NDArray[np.float64] | None = None
    pair_bound_s: NDArray[np.float64] | None = None  # bound on the angles' time error, s

    def __len__(self) -> int:
        return len(self.t_s)

    def subset(self, mask: NDArray[np.bool_]) -> SampleSet:
        def pick(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
            return None if a is None else a[mask]

        return SampleSet(self.t_s[mask], self.g[mask], self.m[mask], pick(self.temp_c),
                         pick(self.outer_deg), pick(self.inner_deg), pick(self.pair_bound_s))


def check_units(samples: SampleSet, source: str = "samples") -> None:
    """Catch the usual unit mistakes: nT for µT, g for m/s²."""
    if len(samples) < MIN_SAMPLES:
        raise UserInputError(
            f"{source}: only {len(samples)} samples; a calibration needs at least "
            f"{MIN_SAMPLES} (12 parameters), record a longer run")
    fixed = [name for name, spread in zip(("mx", "my", "mz"), np.ptp(samples.m, axis=0),
                                          strict=True) if spread == 0]
    if len(fixed) == 3:
        raise UserInputError(
            f"{source}: all magnetometer readings are the same ({_triple(samples.m[0])}); "
            "the sensor must turn through many attitudes while recording — check that it is "
            "connected and that mx,my,mz hold its readings")
    if len(fixed) == 2:
        raise UserInputError(
            f"{source}: {fixed[0]} and {fixed[1]} have the same value in every row, so the "
            "magnetometer readings lie on a line; check those sensor axes and columns")
    with np.errstate(over="ignore"):  # a finite 1e300 outlier squares to inf: harmless here
        m_med = float(np.median(np.linalg.norm(samples.m, axis=1)))
    if m_med < 5.0:
        hint = (" — that looks like gauss; multiply by 100" if 0.1 < m_med < 1.0 else
                " — that looks like tesla; multiply by 1e6" if 1e-5 < m_med < 1e-4 else "")
        raise UserInputError(
            f"{source}: magnetometer readings are about {m_med:.3g}{hint}; give mx,my,mz in "
            "µT (Earth's field is 20–70 µT)")
    if m_med > 2000.0:
        raise UserInputError(
            f"{source}: magnetometer readings are about {m_med:.0f} — that looks like nT; "
            "give mx,my,mz in µT (divide by 1000)")
    with np.errstate(over="ignore"):
        g_med = float(np.median(np.linalg.norm(samples.g, axis=1)))
    if not 5.0 < g_med < 15.0:
        hint = " — that looks like g units; multiply by 9.80665" if 0.5 < g_med < 1.5 else ""
        raise UserInputError(
            f"{source}: gravity readings have magnitude about {g_med:.3g}{hint}; "
            "give gx,gy,gz in m/s² (about 9.81)")


def _triple(v: NDArray[np.float64]) -> str:
    return ", ".join(f"{x:g}" for x in v)


def load_csv(path: str | Path) -> SampleSet:
    """Read and validate a samples CSV; every problem raises one clear UserInputError."""
    path = Path(path)
    header, header_line = _read_header(path)
    _check_header(path, header)
    wanted = [c for c in REQUIRED + OPTIONAL if c in header]
    columns = [header.index(c) for c in wanted]
    values = _fast_values(path, header_line, len(header), columns)
    if values is None:  # something to report, or a form the fast reader does not take
        values = _exact_values(path, header, wanted, columns)
    if len(values) == 0:
        raise UserInputError(f"{path}: a header but no samples; record some data first")
    col = {name: values[:, c] for c, name in enumerate(wanted)}
    samples = SampleSet(
        t_s=col["t_s"],
        g=np.column_stack([col["gx"], col["gy"], col["gz"]]),
        m=np.column_stack([col["mx"], col["my"], col["mz"]]),
        temp_c=col.get("temp_c"), outer_deg=col.get("outer_deg"), inner_deg=col.get("inner_deg"),
        pair_bound_s=col.get("pair_bound_s"))
    check_units(samples, str(path))
    return samples


def _open(path: Path):
    return path.open(encoding="utf-8-sig", newline="")


def _rows(fh) -> Iterator[tuple[int, list[str]]]:
    """(line number, cells) of each non-blank row: blank lines are skipped, but each row
    keeps its line number in the file, so that an error points at the right line."""
    reader = csv.reader(fh)
    for row in reader:
        if "".join(row).strip() or len(row) > 1:
            yield reader.line_num, row


def _read_header(path: Path) -> tuple[list[str], int]:
    """The header's cells and its line number."""
    try:
        with _open(path) as fh:
            for line, row in _rows(fh):
                return [h.strip() for h in row], line
    except FileNotFoundError:
        raise UserInputError(f"{path}: no such file; give the path of a samples CSV") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path}: cannot read it ({exc}); give a UTF-8 CSV file") from None
    raise UserInputError(f"{path}: the file is empty; {FORMAT_HINT}")


def _fast_values(path: Path, header_line: int, width: int, columns: list[int]
                 ) -> NDArray[np.float64] | None:
    """numpy's C reader over the whole file: ~1.5 s and ~50 MB for 600 000 rows, where a
    cell-by-cell parse took 7 s and 700 MB.  None when the file has anything to report
    (or a form numpy does not read, such as a whitespace-only line): the exact reader then
    finds it and names the line."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below
            values = np.loadtxt(path, delimiter=",", skiprows=header_line, comments=None,
                                quotechar='"', ndmin=2, encoding="utf-8-sig",
                                dtype=np.float64)
    except (ValueError, UnicodeDecodeError, OSError):
        return None
    if values.size == 0:
        return np.empty((0, len(columns)))
    if values.shape[1] != width:
        return None
    if columns != list(range(width)):
        values = values[:, columns]
    if not np.all(np.isfinite(values)):  # nan, inf, an overflow: the exact reader says which
        return None
    return values


def _exact_values(path: Path, header: list[str], wanted: list[str], columns: list[int]
                  ) -> NDArray[np.float64]:
    """Cell by cell, streaming: every problem raises one clear UserInputError."""
    out = array("d")
    try:
        with _open(path) as fh:
            rows = _rows(fh)
            next(rows)  # the header
            for line, row in rows:
                if len(row) != len(header):
                    raise UserInputError(
                        f"{path}: line {line} has {len(row)} cells, the header has "
                        f"{len(header)}; fix or remove that row")
                for name, c in zip(wanted, columns, strict=True):
                    cell = row[c].strip()
                    if not cell:
                        raise UserInputError(
                            f"{path}: line {line}, column {name} is empty; "
                            "remove the row or fill in the value")
                    v, problem = parse_cell(cell)
                    if problem:
                        raise UserInputError(f"{path}: line {line}, column {name}: {problem}")
                    out.append(v)
    except (OSError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path}: cannot read it ({exc}); give a UTF-8 CSV file") from None
    return np.frombuffer(out, dtype=np.float64).reshape(-1, len(wanted)).copy()


def parse_cell(cell: str) -> tuple[float, str | None]:
    """One CSV cell as a number, or the reason it is not one.

    The rule for bad cells (shared with the link-integrity checks): a cell that is not a
    plain decimal number, is not finite, or overflows a float is an error of the file
    (exit 2).  A finite value outside the sensor's range is a sample, and the calibration
    removes it as an outlier (``bench.calibration.screening``).  Python's ``float`` alone
    is too lenient: it reads "1_000", "٣" and "infinity".
    """
    if _NUMBER.fullmatch(cell):
        v = float(cell)
        if math.isfinite(v):
            return v, None
        return v, (f"{cell} overflows (beyond ±1.8e308); "
                   "fix the cell or remove the row")
    if cell.lower().lstrip("+-") in _NON_FINITE:
        return math.nan, f"{cell} is not a finite number; remove the row or fill in the value"
    return math.nan, f"{cell!r} is not a number; fix the cell or remove the row"


def _check_header(path: Path, header: list[str]) -> None:
    twice = sorted(name for name, n in Counter(header).items() if name and n > 1)
    if twice:
        raise UserInputError(
            f"{path}: column(s) {', '.join(twice)} appear more than once in the header; "
            "keep one column of each name")
    missing = [c for c in REQUIRED if c not in header]
    if not missing:
        return
    try:
        [float(h) for h in header]
        raise UserInputError(f"{path}: the first row is numbers, not a header; {FORMAT_HINT}")
    except ValueError:
        pass
    hints = []
    unknown = [h for h in header if h not in REQUIRED + OPTIONAL]
    for name in missing:
        close = difflib.get_close_matches(name, unknown, n=1, cutoff=0.5)
        if close:
            hints.append(f"rename {close[0]!r} to {name!r}")
    hint = ("; " + ", ".join(hints)) if hints else f"; {FORMAT_HINT}"
    raise UserInputError(f"{path}: missing column(s) {', '.join(missing)}{hint}")


def save_csv(samples: SampleSet, path: str | Path) -> None:
    """Write the calibrate input format; written to a temporary name first, then renamed."""
    path = Path(path)
    cols = list(REQUIRED)
    data = [samples.t_s, *samples.g.T, *samples.m.T]
    for name in OPTIONAL:
        extra = getattr(samples, name)
        if extra is not None:
            cols.append(name)
            data.append(extra)
    tmp = path.with_name(path.name + ".part")
    with tmp.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(cols)
        writer.writerows(np.column_stack(data).tolist())
    tmp.replace(path)
