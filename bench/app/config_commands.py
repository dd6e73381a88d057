"""``magbench config check``: the configuration validated, then each device asked once, each
on its own (one unreachable device does not hide the state of the other)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from bench.app import arguments as a
from bench.app.bench_factory import connected_sensor, connected_turntable, maybe_simulated
from bench.config import BenchConfig, load_config
from bench.errors import DeviceUnavailable, LabUnreachable, UserInputError
from bench.ports import DeviceError

EXIT_DEVICE = 4
LAB_ENV_URL = "MAGBENCH_LAB_URL"  # bench.lab.connection.ENV_URL (not imported: psycopg)
CHECK_SCHEMA_VERSION = 1


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench config check``."""
    config = sub.add_parser("config", help="bench configuration")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser("check", help="validate it and test the connections")
    check.add_argument("--config", type=Path, metavar="FILE")
    check.add_argument("--sim", action="store_true", help="test against the simulated bench")
    check.add_argument("--json", action="store_true",
                       help="print the checks as JSON (schema in the README)")
    check.set_defaults(func=cmd_config_check)


def cmd_config_check(args: argparse.Namespace) -> int:
    return check_config(args.config, args.sim, args.json)


def check_config(path: Path | None, sim: bool, as_json: bool = False) -> int:
    """Validate the configuration, then talk to each device once, each on its own: one
    unreachable device does not hide the state of the other.  Exit 4 if any failed."""
    config = load_config(path)
    ref = config.reference_field()
    report: dict[str, Any] = {
        "schema_version": CHECK_SCHEMA_VERSION,
        "configuration": {"source": config.source, "valid": True},
        "reference": {"total_uT": ref.total_uT, "dip_deg": ref.dip_deg,
                      "declination_deg": ref.declination_deg, "source": ref.source},
    }
    lines = [f"configuration: {config.source} — valid",
             f"reference field: {ref.total_uT:.3f} µT, dip {ref.dip_deg:.2f}°, declination "
             f"{ref.declination_deg:.2f}° ({ref.source})"]
    with maybe_simulated(config, sim) as (config, _):
        report["turntable"], line = _check_turntable(config)
        lines.append(line)
        report["sensor"], line = _check_sensor(config)
        lines.append(line)
    checked = ["turntable", "sensor"]
    if config.lab.url or os.environ.get(LAB_ENV_URL):
        report["lab"], line = _check_lab(config)
        lines.append(line)
        checked.append("lab")
    report["ok"] = all(report[k]["ok"] for k in checked)
    lines.append("all checks passed" if report["ok"] else "some checks FAILED")
    print(json.dumps(report, indent=2) if as_json else "\n".join(lines))
    return 0 if report["ok"] else EXIT_DEVICE


def _check_turntable(config: BenchConfig) -> tuple[dict[str, Any], str]:
    try:
        with connected_turntable(config) as turntable:
            st = turntable.status()
            ident = turntable.identity()
    except (DeviceUnavailable, DeviceError) as exc:
        return {"ok": False, "error": str(exc)}, f"turntable: FAILED — {exc}"
    doc = {"ok": True, "error": None, "ready": st.ready, "homed": st.all_homed,
           "estop_open": st.estop_open, "identity": dataclasses.asdict(ident)}
    return doc, (f"turntable: connected ({'ready' if st.ready else 'not ready'}, "
                 f"{'homed' if st.all_homed else 'not homed'}, e-stop "
                 f"{'open' if st.estop_open else 'closed'})")


def _check_sensor(config: BenchConfig) -> tuple[dict[str, Any], str]:
    try:
        with connected_sensor(config) as sensor:
            ident = sensor.identify()
    except (DeviceUnavailable, DeviceError) as exc:
        return {"ok": False, "error": str(exc)}, f"sensor sub: FAILED — {exc}"
    return ({"ok": True, "error": None, "model": ident.model, "serial": ident.serial,
             "firmware": ident.firmware},
            f"sensor sub: {ident.model} serial {ident.serial} firmware {ident.firmware}")


def _check_lab(config: BenchConfig) -> tuple[dict[str, Any], str]:
    """The lab store reached with this bench's URL: its schema, the login, and the
    connection's TLS version.  A URL with a password is refused (exit 2) before any of it."""
    from bench.lab.connection import connect, lab_errors, lab_url, redacted, tls_version
    from bench.lab.schema import check_version

    url = lab_url(config)
    try:
        with lab_errors(url), connect(url, config.lab.timeout_s) as conn:
            version = check_version(conn)
            [(login,)] = conn.execute("SELECT current_user").fetchall()
            tls = tls_version(conn)
    except (LabUnreachable, UserInputError) as exc:
        return ({"ok": False, "error": str(exc), "url": redacted(url)},
                f"lab store: FAILED — {exc}")
    doc = {"ok": True, "error": None, "url": redacted(url), "schema_version": version,
           "login": login, "tls": tls}
    how = f"TLS {tls} (verify-full)" if tls else "local socket, no TLS"
    return doc, f"lab store: {redacted(url)} — schema v{version}, login {login}, {how}"
