"""The campaign's machine-readable output: ``junit.xml`` for CI and ``nightly.json`` with
every figure.  Both are written atomically (a temporary file renamed), so a killed night
leaves either tonight's file or none, never half of one."""

from __future__ import annotations

import json
import math
import os
import secrets
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1


def write_atomic(path: Path, text: str) -> None:
    """``text`` into ``path`` by a rename (with the permissions the umask gives, like any
    file the user writes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def junit_xml(doc: dict[str, Any]) -> str:
    """One testcase per check of every case: classname ``nightly.<scenario>.<procedure>``,
    name ``seed <N>: <check>``; a failure carries the measured value and the limit.  A case
    that could not run is one testcase with an error; a regression is a failure of its
    own (``seed <N>: regression <metric>``)."""
    cases = doc["cases"]
    suite = ET.Element("testsuite", name="nightly", timestamp=doc["started_at"],
                       time=f"{doc['wall_s']:.3f}")
    props = ET.SubElement(suite, "properties")
    for key in ("software_version", "git_sha", "night", "campaign", "seeds"):
        ET.SubElement(props, "property", name=key, value=str(doc.get(key) or "unknown"))
    tests = failures = errors = 0
    for case in cases:
        classname = f"nightly.{case['scenario']}.{case['procedure']}"
        prefix = f"seed {case['seed']}: "
        if case.get("error"):
            tests += 1
            errors += 1
            tc = ET.SubElement(suite, "testcase", classname=classname, name=prefix + "run",
                               time=f"{case.get('wall_s', 0.0):.3f}")
            ET.SubElement(tc, "error", message=case["error"], type="infrastructure")
            continue
        for check in case["checks"]:
            tests += 1
            tc = ET.SubElement(suite, "testcase", classname=classname,
                               name=prefix + check["name"], time="0")
            if not check["passed"]:
                failures += 1
                message = (f"measured {_fmt(check['value'])}, limit {check['op']} "
                           f"{_fmt(check['limit'])}")
                ET.SubElement(tc, "failure", message=message, type="check").text = (
                    f"{check['metric']}: {message}\ncase kept in: "
                    + ", ".join(case.get("kept", [])))
        for reg in case.get("regressions", []):
            tests += 1
            failures += 1
            tc = ET.SubElement(suite, "testcase", classname=classname,
                               name=f"{prefix}regression {reg['metric']}", time="0")
            message = (f"measured {_fmt(reg['value'])}, median of {reg['nights']} nights "
                       f"{_fmt(reg['median'])}, allowed move {_fmt(reg['threshold'])}")
            ET.SubElement(tc, "failure", message=message, type="regression")
    suite.set("tests", str(tests))
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    ET.indent(suite)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(suite, "unicode") + "\n"


def _clean(value: Any) -> Any:
    """NaN and infinities as null (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def nightly_json(doc: dict[str, Any]) -> str:
    return json.dumps(_clean({"schema_version": SCHEMA_VERSION, **doc}), indent=2,
                      sort_keys=False) + "\n"
