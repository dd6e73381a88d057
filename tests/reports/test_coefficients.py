"""The coefficient files for the firmware loader: they carry the certificate's number, serial
and fit, keep to the numeric format they state (9 significant digits as text, binary64
little-endian as hex), round-trip K and b at that precision, and say null where no thermal
model was fitted."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
import struct

import pytest
from helpers.certificates import make_certificate

from reports.coefficients import (
    BYTE_ORDER,
    COEFFICIENTS_SCHEMA_VERSION,
    PRECISION,
    coefficients_csv,
    coefficients_json,
)

NINE_DIGITS = re.compile(r"-?\d\.\d{8}e[+-]\d\d")  # exactly 9 significant digits
REL = 5e-9 * (1 + 1e-6)  # half a unit in the 9th digit, relative


def _flat_K(cert) -> list[float]:
    return [x for row in cert.coefficients.K for x in row]


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _csv(data: bytes) -> tuple[dict[str, str], dict[str, dict[str, str]]]:
    """The comment block as key: value, and the rows by name."""
    text = data.decode("utf-8")
    comments = [line[2:] for line in text.splitlines() if line.startswith("# ")]
    header = dict(line.split(": ", 1) for line in comments if ": " in line)
    body = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    rows = {row["name"]: row for row in csv.DictReader(io.StringIO(body))}
    return header, rows


def test_json_carries_the_identification_and_the_fit() -> None:
    cert = make_certificate()
    doc = json.loads(coefficients_json(cert))
    assert doc["schema_version"] == COEFFICIENTS_SCHEMA_VERSION
    assert doc["certificate_number"] == cert.number
    assert doc["serial"] == cert.item.serial
    assert doc["sensor_model"] == cert.item.model
    assert (doc["model"], doc["method"], doc["handedness"]) == ("full", "auto", "right")
    assert doc["thermal_model"] == "linear"
    assert doc["format"]["precision"] == PRECISION
    assert doc["format"]["byte_order"] == BYTE_ORDER == "little-endian"
    assert len(doc["K"]) == 9 and len(doc["b"]) == 3


def test_json_round_trips_K_and_b_at_the_stated_precision() -> None:
    cert = make_certificate()
    data = coefficients_json(cert)
    doc = json.loads(data)
    for got, want in [*zip(doc["K"], _flat_K(cert), strict=True),
                      *zip(doc["b"], cert.coefficients.b, strict=True),
                      (doc["t_ref_c"], cert.coefficients.t_ref_c),
                      *zip(doc["db_dT_uT_per_c"], cert.coefficients.db_dT_uT_per_c, strict=True),
                      *zip(doc["dk_dT_per_c"], cert.coefficients.dk_dT_per_c, strict=True)]:
        assert math.isclose(got, want, rel_tol=REL), (got, want)
    # what it states: every number in the text has exactly 9 significant digits ...
    numbers: list[str] = []
    json.loads(data, parse_float=lambda text: numbers.append(text) or float(text))
    assert len(numbers) == 9 + 3 + 1 + 3 + 3
    assert all(NINE_DIGITS.fullmatch(n) for n in numbers), numbers
    # ... and the binary64 bytes, little-endian, are the exact values
    assert list(struct.unpack("<9d", bytes.fromhex(doc["binary64_le"]["K"]))) == _flat_K(cert)
    assert struct.unpack("<3d", bytes.fromhex(doc["binary64_le"]["b"])) \
        == cert.coefficients.b


def test_binary32_values_come_back_exactly() -> None:
    """9 significant digits are enough for any binary32: a firmware holding floats loads
    exactly the float it would have got from the binary64 value."""
    cert = make_certificate()
    K = tuple(tuple(_f32(x) for x in row) for row in cert.coefficients.K)
    b = tuple(_f32(x) for x in cert.coefficients.b)
    cert = dataclasses.replace(cert, coefficients=dataclasses.replace(
        cert.coefficients, K=K, b=b))
    doc = json.loads(coefficients_json(cert))
    assert [_f32(x) for x in doc["K"]] == _flat_K(cert)
    assert [_f32(x) for x in doc["b"]] == list(b)
    _header, rows = _csv(coefficients_csv(cert))
    assert [_f32(float(rows[f"K{i}{j}"]["value"])) for i in (1, 2, 3) for j in (1, 2, 3)] \
        == _flat_K(cert)


def test_csv_round_trips_with_a_header_block() -> None:
    cert = make_certificate()
    data = coefficients_csv(cert)
    assert data.startswith(b"# ")
    header, rows = _csv(data)
    assert header["certificate number"] == cert.number
    assert header["serial"] == cert.item.serial
    assert header["model"] == "full" and header["method"] == "auto"
    assert header["handedness"] == "right"
    assert header["precision"] == PRECISION
    assert header["byte order"].startswith("little-endian")
    assert header["schema_version"] == str(COEFFICIENTS_SCHEMA_VERSION)
    names = [f"K{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)] + ["b1", "b2", "b3"]
    assert list(rows)[:12] == names
    values = [float(rows[n]["value"]) for n in names]
    for got, want in zip(values, [*_flat_K(cert), *cert.coefficients.b], strict=True):
        assert math.isclose(got, want, rel_tol=REL)
    assert all(NINE_DIGITS.fullmatch(row["value"]) for row in rows.values())
    assert [struct.unpack("<d", bytes.fromhex(rows[n]["binary64_le_hex"]))[0]
            for n in names] == [*_flat_K(cert), *cert.coefficients.b]
    assert {rows[n]["unit"] for n in names[:9]} == {"1"}
    assert {rows[n]["unit"] for n in names[9:]} == {"uT"}
    assert float(rows["t_ref_c"]["value"]) == cert.coefficients.t_ref_c
    assert math.isclose(float(rows["dk_dT2"]["value"]), cert.coefficients.dk_dT_per_c[1],
                        rel_tol=REL)


def test_no_thermal_model_gives_explicit_nulls_and_empty_cells() -> None:
    cert = make_certificate(thermal=False)
    doc = json.loads(coefficients_json(cert))
    assert doc["thermal_model"] == "off"
    for key in ("t_ref_c", "db_dT_uT_per_c", "dk_dT_per_c"):
        assert key in doc and doc[key] is None
        assert key in doc["binary64_le"] and doc["binary64_le"][key] is None
    _header, rows = _csv(coefficients_csv(cert))
    for name in ("t_ref_c", "db_dT1", "db_dT2", "db_dT3", "dk_dT1", "dk_dT2", "dk_dT3"):
        assert rows[name]["value"] == "" and rows[name]["binary64_le_hex"] == ""


def test_coefficients_a_firmware_cannot_load_are_refused() -> None:
    cert = make_certificate()
    bad = dataclasses.replace(cert, coefficients=dataclasses.replace(
        cert.coefficients, b=(0.0, float("inf"), 0.0)))
    with pytest.raises(ValueError, match="not a coefficient"):
        coefficients_json(bad)
    with pytest.raises(ValueError, match="not a coefficient"):
        coefficients_csv(bad)
    bad = dataclasses.replace(cert, coefficients=dataclasses.replace(
        cert.coefficients, dk_dT_per_c=None))
    with pytest.raises(ValueError, match="linear"):
        coefficients_json(bad)


def test_a_newline_in_a_field_cannot_break_the_comment_block() -> None:
    cert = make_certificate()
    cert = dataclasses.replace(cert, item=dataclasses.replace(cert.item, serial="SN-1\nK11,9"))
    header, rows = _csv(coefficients_csv(cert))
    assert header["serial"] == "SN-1 K11,9"
    assert rows["K11"]["value"] != "9"
