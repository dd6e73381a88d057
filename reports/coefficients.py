"""The coefficients for the tool's firmware loader: JSON and CSV, read from the certificate.

Both carry the certificate's number, so the loaded coefficients can be traced to the
certificate that states them, and both state their numeric format and then keep to it:

* every value is decimal text in C's ``%.8e`` notation, exactly 9 significant digits
  (``PRECISION``: 9 digits bring any binary32 value back exactly, and the binary64 value
  to within 5e-9 relative);
* for a binary loader, every value is also given as its IEEE-754 binary64 bytes,
  little-endian (``BYTE_ORDER``), in hex: the exact value, not the rounded text.

Coefficients that were not fitted (no thermal model) are explicit: ``null`` in JSON, an
empty cell in CSV, never left out.  ``COEFFICIENTS_SCHEMA_VERSION``: later versions add
fields, never rename or remove one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import struct
from collections.abc import Sequence
from typing import Any

from bench.certification.model import Certificate, Coefficients

COEFFICIENTS_SCHEMA_VERSION = 1
PRECISION = "IEEE-754 binary64 values written with 9 significant digits (round-trips binary32)"
NOTATION = "decimal text, C printf %.8e (d.dddddddde+XX): exactly 9 significant digits"
BYTE_ORDER = "little-endian"
BINARY = ("binary64_le: each value's IEEE-754 binary64 bytes, little-endian, as hex "
          "(16 digits a value, in the order of the values)")
K_LAYOUT = "row-major: K11 K12 K13 K21 K22 K23 K31 K32 K33 (K_ij: output axis i, raw axis j)"
UNITS = {"K": "1", "b": "uT", "t_ref_c": "degC", "db_dT_uT_per_c": "uT/degC",
         "dk_dT_per_c": "1/degC"}


def coefficients_json(cert: Certificate) -> bytes:
    """The coefficient file as JSON (ASCII), numbers in the stated notation."""
    co = cert.coefficients
    thermal = _thermal(co)
    values: dict[str, list[float] | None] = {
        "K": _k(co), "b": _vector(co.b, 3, "b"),
        "t_ref_c": None if thermal is None else [thermal[0]],
        "db_dT_uT_per_c": None if thermal is None else thermal[1],
        "dk_dT_per_c": None if thermal is None else thermal[2]}
    document: dict[str, Any] = {
        "schema_version": COEFFICIENTS_SCHEMA_VERSION,
        "certificate_number": cert.number,
        "serial": cert.item.serial,
        "sensor_model": cert.item.model,
        "firmware": cert.item.firmware,
        "model": co.model,
        "method": co.method,
        "handedness": co.handedness,
        "equation": _equation(thermal is not None),
        "thermal_model": co.thermal_model,
        "K": values["K"],
        "K_layout": K_LAYOUT,
        "b": values["b"],
        "t_ref_c": None if thermal is None else thermal[0],
        "db_dT_uT_per_c": values["db_dT_uT_per_c"],
        "dk_dT_per_c": values["dk_dT_per_c"],
        "units": UNITS,
        "format": {"precision": PRECISION, "notation": NOTATION, "byte_order": BYTE_ORDER,
                   "binary": BINARY},
        "binary64_le": {name: None if v is None else _hex(v) for name, v in values.items()},
    }
    return (_json(document, 0) + "\n").encode("ascii")


def coefficients_csv(cert: Certificate) -> bytes:
    """The coefficient file as CSV: a ``#`` comment block (number, serial, format), then
    one row per coefficient: name, value, unit, binary64_le_hex."""
    co = cert.coefficients
    thermal = _thermal(co)
    header = [
        "magbench calibration coefficients",
        f"schema_version: {COEFFICIENTS_SCHEMA_VERSION}",
        f"certificate number: {cert.number}",
        f"serial: {cert.item.serial}",
        f"sensor model: {cert.item.model}",
        f"firmware: {cert.item.firmware}",
        f"model: {co.model}",
        f"method: {co.method}",
        f"handedness: {co.handedness}",
        f"thermal model: {co.thermal_model}",
        f"equation: {_equation(thermal is not None)}",
        f"K layout: {K_LAYOUT}",
        f"precision: {PRECISION}",
        f"notation: {NOTATION}",
        f"byte order: {BYTE_ORDER} (column binary64_le_hex: each value's IEEE-754 "
        "binary64 bytes, little-endian, as hex)",
        "an empty value: not fitted",
    ]
    rows: list[tuple[str, float | None, str]] = []
    for i, x in enumerate(_k(co)):
        rows.append((f"K{i // 3 + 1}{i % 3 + 1}", x, UNITS["K"]))
    rows += [(f"b{i + 1}", x, UNITS["b"]) for i, x in enumerate(_vector(co.b, 3, "b"))]
    rows.append(("t_ref_c", None if thermal is None else thermal[0], UNITS["t_ref_c"]))
    for name, index in (("db_dT", 1), ("dk_dT", 2)):
        unit = UNITS["db_dT_uT_per_c" if index == 1 else "dk_dT_per_c"]
        rows += [(f"{name}{i + 1}", None if thermal is None else thermal[index][i], unit)
                 for i in range(3)]

    out = io.StringIO()
    for line in header:
        out.write(f"# {_one_line(line)}\n")
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["name", "value", "unit", "binary64_le_hex"])
    for name, value, unit in rows:
        writer.writerow([name, "" if value is None else _num(value), unit,
                         "" if value is None else _hex([value])])
    return out.getvalue().encode("utf-8")


def _k(co: Coefficients) -> list[float]:
    rows = [_vector(row, 3, "a row of K") for row in co.K]
    if len(rows) != 3:
        raise ValueError(f"K has {len(rows)} rows, not 3")
    return [x for row in rows for x in row]


def _thermal(co: Coefficients) -> tuple[float, list[float], list[float]] | None:
    """(t_ref, b_T, k_T) where a thermal model was fitted, None where not ("off")."""
    if co.thermal_model == "off":
        return None
    if co.thermal_model != "linear":
        raise ValueError(f"unknown thermal model {co.thermal_model!r} (off or linear)")
    if co.t_ref_c is None or co.db_dT_uT_per_c is None or co.dk_dT_per_c is None:
        raise ValueError("thermal model linear without its t_ref_c, db_dT and dk_dT")
    return (_finite(co.t_ref_c, "t_ref_c"), _vector(co.db_dT_uT_per_c, 3, "db_dT_uT_per_c"),
            _vector(co.dk_dT_per_c, 3, "dk_dT_per_c"))


def _vector(values: Sequence[float], n: int, what: str) -> list[float]:
    if len(values) != n:
        raise ValueError(f"{what} has {len(values)} values, not {n}")
    return [_finite(x, what) for x in values]


def _finite(x: float, what: str) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{what}: {x!r} is not a coefficient a firmware can load")
    return x


def _equation(thermal: bool) -> str:
    return ("B = K diag(1 + k_T dT) (m - b - b_T dT), dT = T - t_ref" if thermal
            else "B = K (m - b)")


def _num(x: float) -> str:
    """The stated notation: exactly 9 significant digits (also a valid JSON number)."""
    return format(x, ".8e")


def _hex(values: Sequence[float]) -> str:
    return struct.pack(f"<{len(values)}d", *values).hex()


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _json(value: Any, level: int) -> str:
    """JSON text with the floats in the stated notation (``json`` writes ``repr``)."""
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(str(k))}: {_json(v, level + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_json(v, level + 1) for v in value) + "]"
    if isinstance(value, float):
        return _num(value)
    return json.dumps(value)  # str (ASCII-escaped), int, bool, None
