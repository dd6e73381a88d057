"""The ``magbench`` command line.  User mistakes become one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import json
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from bench import __version__
from bench.app import report_commands, store_commands, tool_commands
from bench.app.key_commands import add_bench_key_options
from bench.app.key_commands import add_parsers as add_key_parsers
from bench.errors import DeviceUnavailable, StoreWriteError, Terminated, UserInputError
from bench.ports import DeviceError
from bench.run.procedure import SEED_MAX

EXIT_USAGE, EXIT_DEVICE, EXIT_INTERRUPTED, EXIT_TERMINATED = 2, 4, 130, 143
MAX_SPEED = 1000.0  # simulated seconds per wall second; beyond it the host cannot keep up


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a mistake is one stderr line (and exit 2) like every other mistake."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"magbench: error: {self.prog}: {message}; see "
                              f"`{self.prog} --help`\n")


def _date(text: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date; use YYYY-MM-DD") from None


def _number(low: float | None = None, high: float | None = None, *, open_low: bool = False,
            integer: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number (or integer) within the limits."""
    def parse(text: str) -> float:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r}: give a finite number")
        if low is not None and (value <= low if open_low else value < low) \
                or high is not None and value > high:
            lo = "" if low is None else f"{'>' if open_low else '≥'} {low:g}"
            hi = "" if high is None else f"≤ {high:g}"
            bounds = " and ".join(filter(None, (lo, hi)))
            raise argparse.ArgumentTypeError(f"{text}: must be {bounds}")
        return value
    return parse


_SPEED = _number(0.0, MAX_SPEED, open_low=True)
_SEED = _number(0, SEED_MAX, integer=True)
_ITERATIONS = _number(1, 100_000, integer=True)
_POPULATION = _number(4, 500, integer=True)
_PORT = _number(0, 65535, integer=True)
_FINITE = _number()  # the place and the field: resolve_reference words their ranges
_SEEDS = _number(1, 1000, integer=True)
_WORKERS = _number(1, 256, integer=True)
_TIMEOUT = _number(0.0, 86_400.0, open_low=True)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="magbench", description=__doc__)
    parser.add_argument("--version", action="version", version=f"magbench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    cal = sub.add_parser("calibrate", help="solve K and b from a samples CSV")
    cal.add_argument("samples", metavar="SAMPLES.csv", type=Path)
    cal.add_argument("--method", choices=("pso", "so", "iso", "lm", "auto"), default="auto")
    cal.add_argument("--field", type=_FINITE, metavar="UT", help="site survey total field (µT)")
    cal.add_argument("--dip", type=_FINITE, metavar="DEG", help="site survey dip (deg)")
    cal.add_argument("--lat", type=_FINITE, metavar="DEG", help="latitude for the field model")
    cal.add_argument("--lon", type=_FINITE, metavar="DEG", help="longitude for the field model")
    cal.add_argument("--alt", type=_FINITE, metavar="M", default=0.0, help="altitude (m)")
    cal.add_argument("--date", type=_date, metavar="YYYY-MM-DD", help="date for the model")
    cal.add_argument("--seed", type=_SEED, metavar="N")
    cal.add_argument("--population", type=_POPULATION, default=20, metavar="N")
    cal.add_argument("--iterations", type=_ITERATIONS, default=600, metavar="N")
    cal.add_argument("--search", choices=("data", "paper"), default="data",
                     help="how pso, so and iso search: coordinates and box from the data "
                          "(data) or the paper's eq. 12 box, plain coordinates and ISO's "
                          "literal eq. 17 (paper)")
    cal.add_argument("--robust", choices=("soft_l1", "huber", "cauchy"),
                     help="robust loss for --method lm")
    cal.add_argument("--thermal", choices=("auto", "off", "linear"), default="auto",
                     help="temperature model: fitted when the data span enough temperature "
                          "(auto), never (off) or always (linear; needs temp_c)")
    cal.add_argument("--json", type=Path, metavar="OUT", help="write the result as JSON")
    cal.set_defaults(func=cmd_calibrate)

    sim = sub.add_parser("sim", help="run the simulated bench (Modbus turntable + serial sub)")
    sim.add_argument("--modbus-port", type=_PORT, default=None, metavar="N",
                     help="TCP port of the turntable (default 5020; 0 picks a free one)")
    sim.add_argument("--speed", type=_SPEED, default=None, metavar="X",
                     help="simulated seconds per wall second (default 1, or the scenario's)")
    sim.add_argument("--seed", type=_SEED, default=None, metavar="N")
    sim.add_argument("--scenario", type=Path, metavar="FILE.toml",
                     help="true sensor errors, magnets, noise, mounting and faults")
    sim.add_argument("--rtu", action="store_true",
                     help="also serve the turntable over Modbus RTU on a serial device")
    sim.set_defaults(func=cmd_sim)

    run = sub.add_parser("run", help="run a bench procedure")
    run.add_argument("procedure", metavar="PROCEDURE",
                     help="azimuth-sweep, drilling-sim, multi-position, verification or "
                          "noise-check")
    run.add_argument("--sim", action="store_true", help="on the simulated bench, in-process")
    run.add_argument("--config", type=Path, metavar="FILE", help="bench configuration (TOML)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="a procedure parameter (repeatable)")
    run.add_argument("--speed", type=_SPEED, default=None, metavar="X",
                     help="with --sim: simulated seconds per wall second (default 50)")
    run.add_argument("--lockstep", action="store_true",
                     help="with --sim: host and simulation share one stepped clock, so the "
                          "run is the same for the same scenario whatever the machine's load "
                          "(as fast as the machine allows)")
    run.add_argument("--scenario", type=Path, metavar="FILE.toml", help="with --sim")
    run.add_argument("--operator", default=None, help="operator name for the record")
    run.add_argument("--interactive", action="store_true",
                     help="with --sim: answer the prompts at the terminal yourself")
    add_bench_key_options(run, "the run")
    run.set_defaults(func=cmd_run)

    procs = sub.add_parser("procedures", help="the procedures and their parameters")
    procs.add_argument("procedure", nargs="?", metavar="PROCEDURE", help="only this one")
    procs.set_defaults(func=cmd_procedures)

    runs = sub.add_parser("runs", help="list the stored runs")
    runs.add_argument("--config", type=Path, metavar="FILE")
    runs.add_argument("--limit", type=int, default=20)
    runs.add_argument("--json", action="store_true",
                      help="print the runs as JSON (schema in the README)")
    runs.set_defaults(func=store_commands.cmd_runs)

    show = sub.add_parser("show", help="show one run: record, results, checks, events")
    show.add_argument("run", metavar="RUN", help="run id or uid (R-YYYYMMDD-NNNN)")
    show.add_argument("--config", type=Path, metavar="FILE")
    show.add_argument("--json", action="store_true",
                      help="print run, results, measurements and events as JSON")
    show.add_argument("--keys", type=Path, metavar="DIR",
                      help="the keys folder whose lab CA checks the run's seal (default: "
                           "keys/ beside the store)")
    show.set_defaults(func=store_commands.cmd_show)

    export = sub.add_parser("export", help="export a run's samples")
    export.add_argument("run", metavar="RUN")
    export.add_argument("--csv", type=Path, required=True, metavar="FILE",
                        help="the magbench calibrate input format")
    export.add_argument("--segment", action="append", default=None, metavar="NAME")
    export.add_argument("--config", type=Path, metavar="FILE")
    export.set_defaults(func=store_commands.cmd_export)

    report = sub.add_parser("report", help="one run as a self-contained HTML report")
    report.add_argument("run", metavar="RUN", help="run id or uid (R-YYYYMMDD-NNNN)")
    report.add_argument("--out", type=Path, metavar="FILE",
                        help="where to write it (default ./RUN.html, RUN the run's uid)")
    report.add_argument("--force", action="store_true", help="overwrite an existing --out")
    report.add_argument("--config", type=Path, metavar="FILE")
    report.set_defaults(func=report_commands.cmd_report)

    cert = sub.add_parser("certificate", help="calibration certificates")
    cert_sub = cert.add_subparsers(dest="certificate_command", required=True,
                                   metavar="ACTION")
    issue = cert_sub.add_parser("issue", help="issue the certificate of an as-left "
                                              "verification (PDF with its DCC, coefficients)")
    issue.add_argument("run", metavar="RUN", help="the as-left verification run (id or uid)")
    issue.add_argument("--customer", required=True, metavar="TEXT",
                       help="the customer's name and address")
    issue.add_argument("--received", required=True, type=_date, metavar="YYYY-MM-DD",
                       help="the date the item was received")
    issue.add_argument("--as-found", metavar="RUN",
                       help="the as-found verification (default: the sub's latest one before "
                            "the as-left run that did not apply its calibration)")
    issue.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                       help="folder for the files (default: the current folder)")
    issue.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    issue.set_defaults(func=cmd_certificate_issue)
    add_certificate_parsers(cert_sub)

    config = sub.add_parser("config", help="bench configuration")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser("check", help="validate it and test the connections")
    check.add_argument("--config", type=Path, metavar="FILE")
    check.add_argument("--sim", action="store_true", help="test against the simulated bench")
    check.add_argument("--json", action="store_true",
                       help="print the checks as JSON (schema in the README)")
    check.set_defaults(func=cmd_config_check)

    console = sub.add_parser("console", help="the technician's console (Textual)")
    console.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    console.add_argument("--speed", type=_SPEED, default=50.0, metavar="X",
                         help="speed of the simulated bench")
    console.add_argument("--hardware", action="store_true",
                         help="start with the configured hardware instead of the simulator")
    add_bench_key_options(console, "the runs")
    console.set_defaults(func=cmd_console)

    demo = sub.add_parser("demo", help="the simulated bench: sweep, multi-position, verification")
    demo.add_argument("--offline", action="store_true",
                      help="only compare the methods on generated data, in memory")
    demo.add_argument("--seed", type=_SEED, default=0, metavar="N", help="with --offline")
    demo.add_argument("--iterations", type=_ITERATIONS, default=600, metavar="N",
                      help="with --offline")
    demo.add_argument("--speed", type=_SPEED, default=50.0, metavar="X",
                      help="simulated seconds per wall second")
    demo.set_defaults(func=cmd_demo)
    nightly = sub.add_parser("nightly", help="the nightly simulated bench campaign")
    nightly.add_argument("--out", type=Path, metavar="DIR",
                         help="where junit.xml, nightly.json, report.html and kept cases go")
    nightly.add_argument("--seeds", type=_SEEDS, default=3, metavar="N",
                         help="seeds per scenario (default 3)")
    nightly.add_argument("--workers", type=_WORKERS, default=None, metavar="N",
                         help="local worker processes (default: the number of cores)")
    nightly.add_argument("--scheduler", metavar="ADDRESS",
                         help="a Dask scheduler, tls://HOST:PORT (runs our code: trusted "
                              "networks only)")
    nightly.add_argument("--history", type=Path, metavar="FILE",
                         help="the trend store (default: the configured store)")
    nightly.add_argument("--only", metavar="SCENARIO", help="one scenario, by file name")
    nightly.add_argument("--resume", type=Path, metavar="DIR",
                         help="continue a night that was killed, in its DIR")
    nightly.add_argument("--scenarios", type=Path, metavar="DIR",
                         help="another folder of nightly scenario files")
    nightly.add_argument("--timeout", type=_TIMEOUT, default=600.0, metavar="S",
                         help="per-case timeout, seconds (default 600)")
    nightly.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    nightly.set_defaults(func=cmd_nightly)
    add_key_parsers(sub)
    tool_commands.add_parsers(sub)
    return parser


def cmd_calibrate(args: argparse.Namespace) -> int:
    from bench.calibration import calibrate
    from bench.geomag import resolve_reference
    from bench.reference.samples import load_csv

    if args.json is not None and not args.json.parent.is_dir():
        raise UserInputError(f"--json {args.json}: folder {args.json.parent} does not exist; "
                             "create it or choose another path")
    if args.json is not None and args.json.is_dir():
        raise UserInputError(f"--json {args.json} is a folder; give a file name, e.g. "
                             f"{args.json / 'result.json'}")
    samples = load_csv(args.samples)
    ref = resolve_reference(field_uT=args.field, dip_deg=args.dip, lat_deg=args.lat,
                            lon_deg=args.lon, alt_m=args.alt, when=args.date)
    try:
        result = calibrate(samples, args.method, field_uT=ref.total_uT, dip_deg=ref.dip_deg,
                           seed=args.seed, population=args.population,
                           iterations=args.iterations, robust_loss=args.robust,
                           thermal=args.thermal, search=args.search)
    except np.linalg.LinAlgError as exc:
        raise UserInputError(
            f"{args.method}: the solver broke down on these data ({exc}); the readings do not "
            "determine the model — record more attitudes or check the mx,my,mz columns"
        ) from None
    print(format_summary(args.samples, len(samples), ref.source, result))
    if args.json is not None:
        doc = result.to_json()
        doc["reference_source"] = ref.source
        doc["declination_deg"] = ref.declination_deg
        write_json_atomic(args.json, doc)
        print(f"wrote {args.json}")
    return 0


def format_summary(path: Path, n: int, source: str, result) -> str:
    m = result.metrics
    obs = result.observability
    rank = f"rank {obs.rank}/12, condition {obs.condition:.3g}"
    if obs.identified == "full":
        verdict = f"all 12 parameters identified ({rank})"
    elif obs.identified == "heading-plane":
        verdict = ("heading identified in the rotation plane (sub-model); full model not "
                   f"identifiable: {rank}, because")
    else:
        verdict = f"NOT identifiable ({rank})"
    K = np.array2string(result.K, precision=6, suppress_small=True, prefix="  K = ")
    lines = [
        f"{path}: {n} samples, method {result.method} ({result.model} model)",
        f"reference: {result.field_ref_uT:.3f} µT, dip {result.dip_ref_deg:.3f}° — {source}",
        f"  K = {K}",
        "  b = " + np.array2string(result.b, precision=4, suppress_small=True) + " µT",
        f"field error: rms {m['field_error_rms_uT']:.4f} µT, max {m['field_error_max_uT']:.4f}"
        f" µT; dip error rms {m['dip_error_rms_deg']:.4f}°",
        f"observability: {verdict}",
    ]
    lines += [f"  - {msg}" for msg in obs.unobservable]
    lines += [f"note: {note}" for note in result.notes]
    lines += [f"WARNING: {warning}" for warning in result.warnings]
    lines.append(f"solver time {result.runtime_s * 1e3:.1f} ms, {result.evaluations} evaluations")
    return "\n".join(lines)


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write to a temporary name, then rename: a reader never sees half a file."""
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserInputError(f"--json {path}: cannot write it ({exc.strerror or exc}); "
                             "choose another path") from None


def cmd_sim(args: argparse.Namespace) -> int:
    import dataclasses
    import threading

    from sim_drivers.bench import DEFAULT_MODBUS_PORT, SimulatedBench
    from sim_drivers.scenario import Scenario, load_scenario

    scenario = load_scenario(args.scenario) if args.scenario else Scenario()
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    if args.speed is not None and args.speed <= 0:
        raise UserInputError(f"--speed {args.speed}: give a positive factor (1 = real time)")
    port = DEFAULT_MODBUS_PORT if args.modbus_port is None else args.modbus_port
    if not 0 <= port <= 65535:
        raise UserInputError(f"--modbus-port {port}: give a TCP port 0–65535 (0: any free)")
    bench = SimulatedBench(scenario, speed=args.speed, modbus_port=port, rtu=args.rtu)
    addr = bench.start()
    terminated = False
    try:
        ref = bench.physics.reference
        print(f"turntable: Modbus TCP {addr.modbus_host}:{addr.modbus_port} (device id 1)")
        if addr.rtu_port:
            print(f"turntable: Modbus RTU {addr.rtu_port} (19200 8N1, device id 1)")
        print(f"sensor sub: {addr.sensor_port} (115200 8N1)")
        print(f"speed ×{bench.clock.speed:g}, seed {scenario.seed}; field {ref.total_uT:.3f} µT, "
              f"dip {ref.dip_deg:.2f}° ({ref.source})")
        print("running until Ctrl-C", flush=True)
        threading.Event().wait()
    except KeyboardInterrupt as exc:  # Ctrl-C is how it stops (0); SIGTERM too (143)
        print("stopping", flush=True)
        terminated = isinstance(exc, Terminated)
    finally:
        bench.close()
    return EXIT_TERMINATED if terminated else 0


def cmd_procedures(args: argparse.Namespace) -> int:
    """Each procedure's summary and parameters, read from its parameter model."""
    from procedures import get_procedure, registry

    names = [args.procedure] if args.procedure else sorted(registry())
    for name in names:
        procedure = get_procedure(name)
        print(f"{procedure.name} {procedure.version}: {procedure.summary}")
        for info in procedure.parameter_info():
            limits = f"; {info.limits}" if info.limits else ""
            print(f"  {info.name}={info.default}  {info.help}{limits}")
    print("set them with `magbench run PROCEDURE --set KEY=VALUE`")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from bench.app.runner import run_from_cli

    return run_from_cli(args)


def add_certificate_parsers(cert_sub: Any) -> None:
    """``approve``, ``amend``, ``withdraw`` and ``verify`` under ``magbench certificate`` (the
    modules that do them load only when one runs: they import ReportLab and pyhanko)."""
    approve_p = cert_sub.add_parser("approve", help="approve a certificate: sign its PDF with "
                                                    "a registered approver's key")
    approve_p.add_argument("number", metavar="NUMBER", help="the certificate number")
    approve_p.add_argument("--approver", required=True, metavar="NAME",
                           help="a registered approver (`magbench approvers list`)")
    approve_p.add_argument("--passphrase-file", type=Path, metavar="FILE",
                           help="the approver key's passphrase (or "
                                "MAGBENCH_KEY_PASSPHRASE; default: a prompt)")
    approve_p.add_argument("--keys", type=Path, metavar="DIR",
                           help="the keys folder (default: keys/ beside the store)")
    approve_p.add_argument("--timestamp-url", metavar="URL",
                           help="an RFC 3161 time-stamping authority: PAdES B-T instead of "
                                "B-B (docs/integrity.md)")
    approve_p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                           help="folder for the signed PDF and its DCC (default: the current "
                                "folder; a draft there of the same name is replaced)")
    approve_p.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    approve_p.set_defaults(func=_lazy("certificate_commands", "cmd_approve"))

    amend_p = cert_sub.add_parser("amend", help="issue a new certificate that replaces one")
    amend_p.add_argument("number", metavar="NUMBER", help="the certificate it replaces")
    amend_p.add_argument("--reason", required=True, metavar="TEXT", help="why, as printed")
    amend_p.add_argument("--customer", metavar="TEXT", help="a corrected customer")
    amend_p.add_argument("--received", type=_date, metavar="YYYY-MM-DD",
                         help="a corrected date of receipt")
    amend_p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                         help="folder for the files (default: the current folder)")
    amend_p.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    amend_p.set_defaults(func=_lazy("certificate_commands", "cmd_amend"))

    withdraw_p = cert_sub.add_parser("withdraw", help="record that a certificate is withdrawn")
    withdraw_p.add_argument("number", metavar="NUMBER")
    withdraw_p.add_argument("--reason", required=True, metavar="TEXT", help="why, as recorded")
    withdraw_p.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    withdraw_p.set_defaults(func=_lazy("certificate_commands", "cmd_withdraw"))

    verify_p = cert_sub.add_parser("verify", help="check a certificate PDF: signature, DCC, "
                                                  "the runs' seals, not withdrawn")
    verify_p.add_argument("pdf", type=Path, metavar="FILE.pdf")
    verify_p.add_argument("--config", type=Path, metavar="FILE",
                          help="bench configuration: the store to check the runs against")
    verify_p.add_argument("--keys", type=Path, metavar="DIR",
                          help="the keys folder with the lab CA's certificate and CRL "
                               "(default: keys/ beside the store)")
    verify_p.add_argument("--json", action="store_true", help="print the checks as JSON")
    verify_p.set_defaults(func=_lazy("certificate_verify", "cmd_verify"))



def _lazy(module: str, name: str) -> Any:
    """A command function of ``bench.app.<module>``, imported when the command runs."""
    def command(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(f"bench.app.{module}"), name)(args)
    return command


def cmd_certificate_issue(args: argparse.Namespace) -> int:
    from bench.app.certificate_commands import cmd_issue

    return cmd_issue(args)


def cmd_config_check(args: argparse.Namespace) -> int:
    from bench.app.runner import check_config

    return check_config(args.config, args.sim, args.json)


def cmd_console(args: argparse.Namespace) -> int:
    from bench.app.console.app import MagbenchConsole
    from bench.app.key_commands import bench_sealer
    from bench.config import load_config

    config = load_config(args.config)
    sealer = bench_sealer(args, config)  # asked now, on the terminal, before the screen
    console = MagbenchConsole(config, sim=not args.hardware, speed=args.speed, sealer=sealer)
    console.run()
    return EXIT_TERMINATED if console.terminated else 0


def cmd_demo(args: argparse.Namespace) -> int:
    from bench.app.demo import run_demo, run_offline_demo

    if args.offline:
        print(run_offline_demo(seed=args.seed, iterations=args.iterations))
    else:
        print(run_demo(speed=args.speed))
    return 0


def cmd_nightly(args: argparse.Namespace) -> int:
    from bench.app.nightly.campaign import run_nightly

    return run_nightly(args)


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated("SIGTERM")


def main(argv: Sequence[str] | None = None) -> int:
    # The drivers report link trouble as exceptions with the device's reason; pymodbus's
    # own log lines about the same event would only be a second, rawer message.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a mistake argparse caught (one line)
        return int(exc.code or 0)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_terminated)  # a stop is a Ctrl-C
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's last flush
        return code
    except StoreWriteError as exc:  # the store stopped taking a run: it failed (exit 1)
        print(f"magbench: error: {exc}", file=sys.stderr)
        return 1
    except UserInputError as exc:
        print(f"magbench: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Terminated:
        print("magbench: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("magbench: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (DeviceUnavailable, DeviceError) as exc:
        # a device that fails before or outside a run (a run records its own failures)
        print(f"magbench: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except BrokenPipeError:
        # the reader went away (`magbench runs | head`): what it wanted it has; say nothing
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
