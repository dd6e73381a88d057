"""``magbench run`` and ``magbench config check``: configuration, drivers, engine, output.

Everything that can be checked before the table moves is checked first: the procedure,
its parameters, the configuration, the scenario.  The engine then guarantees the stop.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from bench.app.answerers import TerminalOperator
from bench.app.bench_factory import (
    SIM_SPEED,
    BenchHandles,
    connected_sensor,
    connected_turntable,
    maybe_simulated,
    open_bench,
    sim_operator,
)
from bench.app.key_commands import bench_sealer, keys_folder
from bench.config import load_config
from bench.errors import DeviceUnavailable, Terminated, UserInputError
from bench.integrity.chain import Sealer
from bench.outcomes import RunStatus, Verdict
from bench.ports import DeviceError, Turntable
from bench.run import records as rec
from bench.run.engine import RunSummary, StopRequest, run_procedure
from bench.store import Store
from procedures import get_procedure

EXIT_FAILED, EXIT_ABORTED, EXIT_DEVICE = 1, 3, 4


class ProgressPrinter:
    """One line per step, with the fraction done when the procedure knows it."""

    def __init__(self, out: Any = None) -> None:
        self.out = out or sys.stdout
        self.start = time.monotonic()

    def __call__(self, message: str, fraction: float | None) -> None:
        done = f"{100 * fraction:3.0f}%" if fraction is not None else "    "
        self.out.write(f"[{time.monotonic() - self.start:6.1f} s {done}] {message}\n")
        self.out.flush()


def progress_lines(progress: Callable[[str, float | None], None]) -> rec.Subscriber:
    """A record subscriber that shows steps, log lines and progress as (message, fraction)."""
    def on_record(record: rec.Record) -> None:
        if isinstance(record, rec.Progress) and record.method is not None and \
                record.method_fraction != 0.0:
            return  # a solver's iterations: one line as each method starts is enough
        match record:
            case rec.StepStarted(name=message, fraction=fraction) | \
                    rec.LogLine(message=message, fraction=fraction) | \
                    rec.Progress(message=message, fraction=fraction):
                progress(message, fraction)
    return on_record


def run_from_cli(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    procedure = get_procedure(args.procedure)
    params = procedure.resolve(args.set)
    if not args.sim and (args.scenario or args.speed or args.interactive or args.lockstep):
        raise UserInputError("--scenario, --speed, --lockstep and --interactive need --sim")
    if args.lockstep and args.speed is not None:
        raise UserInputError("--lockstep runs as fast as the machine allows: drop --speed")
    scenario = None
    if args.scenario:
        from sim_drivers.scenario import load_scenario
        scenario = load_scenario(args.scenario)
    reference = config.reference_field()
    sealer = bench_sealer(args, config)
    with Store.open(config.store.path) as store:
        for run in store.mark_interrupted():
            print(f"note: run {run.uid} was left running by a process that ended; marked "
                  "interrupted (its samples are kept)")
        summary = execute(procedure, params, store, config, reference, args.sim,
                          args.speed or SIM_SPEED, scenario, args.operator, args.interactive,
                          lockstep=args.lockstep, sealer=sealer)
        print(format_summary(summary, store.path, args.config))
        print(seal_line(store, summary.run, sealer, keys_folder(args, config)))
    if summary.status == RunStatus.ABORTED:
        return EXIT_ABORTED
    if summary.status != RunStatus.FINISHED or summary.verdict == Verdict.FAIL:
        return EXIT_FAILED
    return 0


def execute(procedure: Any, params: dict[str, Any], store: Store, config: Any, reference: Any,
            sim: bool, speed: float, scenario: Any = None, operator_name: str | None = None,
            interactive: bool = False, progress: Any = None, operator: Any = None,
            lockstep: bool = False, sealer: Sealer | None = None) -> RunSummary:
    """One run on the configured (or simulated) bench, recorded in ``store``."""
    with open_bench(config, sim=sim, speed=speed, scenario=scenario,
                    lockstep=lockstep) as bench:
        if operator is None:
            operator = sim_operator(bench.sim) if sim and not interactive \
                else TerminalOperator()
        return execute_on(bench, procedure, params, store, reference, operator,
                          operator_name, progress, sealer=sealer)


def execute_on(bench: BenchHandles, procedure: Any, params: dict[str, Any], store: Store,
               reference: Any, operator: Any, operator_name: str | None = None,
               progress: Any = None, stop: Any = None,
               subscribers: Sequence[rec.Subscriber] = (),
               sealer: Sealer | None = None) -> RunSummary:
    """One run on an open bench (several runs may share one); ``subscribers`` get the run's
    records besides the store and the progress lines; ``sealer`` seals it at its end.
    In the main thread, Ctrl-C (and SIGTERM where the app catches it) asks the run to stop
    (``signals_stop_the_run``); the interrupt is raised once the run is recorded."""
    stop = StopRequest() if stop is None else stop
    try:
        with signals_stop_the_run(bench.turntable, stop, operator) as operator:
            return run_procedure(
                procedure, params, store=store, devices=bench.devices, operator=operator,
                config=bench.config, reference=reference, operator_name=operator_name,
                subscribers=[progress_lines(progress or ProgressPrinter()), *subscribers],
                stop=stop, sealer=sealer)
    except DeviceError as exc:  # only the identity request before the run can raise one
        raise DeviceUnavailable(f"sensor sub: {exc}; check its cable and [sensor] port"
                                ) from None


RUN_SIGNALS = {signal.SIGINT: (KeyboardInterrupt, "Ctrl-C"),
               signal.SIGTERM: (Terminated, "SIGTERM")}
_CLOSE = b"\0"  # to the stopper: the run is over


@contextlib.contextmanager
def signals_stop_the_run(turntable: Turntable, stop: Any, operator: Any) -> Iterator[Any]:
    """During the block, Ctrl-C (and SIGTERM, where a Python handler takes it today) asks the
    run to stop, as the console's STOP ALL does, instead of raising where it lands; yields
    the operator to use.

    Raised at an arbitrary bytecode of the main thread, a KeyboardInterrupt can leave state
    half-updated: the lock-step clock's bookkeeping, a driver's Modbus transaction.  So the
    signal's C-level wake-up byte wakes a stopper thread, which records the interrupt in the
    run's ``StopRequest`` and stops the table; the run then ends through its abort path and
    the engine raises the interrupt once the run is recorded (exit 130 / 143).  Where it is
    safe it raises at once, as before: at a question on the terminal (the main thread waits
    in its ``readline``), and for a second signal before the run is over (the way out if
    the run does not end).  Outside the main thread, or with a stop that is not a
    ``StopRequest`` (a console's), it does nothing.
    """
    caught = {s: signal.getsignal(s) for s in RUN_SIGNALS}
    caught = {s: h for s, h in caught.items() if callable(h)}  # ignored / default: kept
    if not caught or not isinstance(stop, StopRequest) or \
            threading.current_thread() is not threading.main_thread():
        yield operator
        return
    asking = _Asking(operator) if isinstance(operator, TerminalOperator) else None
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    stopper = threading.Thread(target=_stopper, args=(read_fd, turntable, stop, caught, asking),
                               name="signal stopper", daemon=True)
    stopper.start()
    seen = dict.fromkeys(caught, 0)

    def handler(signum: int, frame: Any) -> None:  # the main thread, between bytecodes
        seen[signum] += 1
        if asking is not None and asking.waiting:
            asking.interrupted = True
            caught[signum](signum, frame)  # raises, as without this handler
        if sum(seen.values()) > 1:
            caught[signum](signum, frame)
        if stop.interrupt is None:  # the run sees it at its next step (the stopper may lag)
            kind, name = RUN_SIGNALS[signal.Signals(signum)]
            stop.interrupt = kind(name)

    previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    try:
        for signum in caught:
            signal.signal(signum, handler)
        yield asking or operator
    finally:
        for signum, previous in caught.items():
            signal.signal(signum, previous)
        signal.set_wakeup_fd(previous_fd)
        with contextlib.suppress(OSError):
            os.write(write_fd, _CLOSE)
        stopper.join(timeout=10.0)
        os.close(write_fd)
        os.close(read_fd)


class _Asking:
    """The terminal operator, noting while it waits for an answer (where Ctrl-C may raise:
    the main thread is then inside the terminal's ``readline``, and nothing is half-done)."""

    def __init__(self, operator: TerminalOperator) -> None:
        self.operator, self.waiting = operator, False
        self.interrupted = False  # Ctrl-C raised in a question (nothing left to say)

    @contextlib.contextmanager
    def _waiting(self) -> Iterator[None]:
        self.waiting = True
        try:
            yield
        finally:
            self.waiting = False

    def prompt(self, message: str, kind: str = "info", data: Any = None) -> None:
        with self._waiting():
            self.operator.prompt(message, kind, data)

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Any = None) -> str:
        with self._waiting():
            return self.operator.choose(message, options, kind, data)


def _stopper(read_fd: int, turntable: Turntable, stop: StopRequest, caught: dict[int, Any],
             asking: _Asking | None) -> None:
    """The signal's work, off the main thread: the interrupt recorded, the table stopped
    (once: the main thread's handler may have recorded the interrupt first)."""
    acted = False
    while data := os.read(read_fd, 64):
        for signum in data:  # each byte a signal's number (the C handler writes them)
            if signum == _CLOSE[0]:
                return
            if signum not in caught or acted:
                continue
            acted = True
            kind, name = RUN_SIGNALS[signal.Signals(signum)]
            stop.request(kind(name))
            with contextlib.suppress(Exception):  # a lost link: the device watchdog stops it
                turntable.stop_all()
            if asking is None or not (asking.waiting or asking.interrupted):
                with contextlib.suppress(Exception):
                    print(f"magbench: {name}: stopping the table and the run ({name} "
                          "again interrupts at once)", file=sys.stderr, flush=True)


def seal_line(store: Store, run: Any, sealer: Sealer | None, keys: Path) -> str:
    """Whether the run's records are sealed, in one line."""
    seal = store.seal(run)
    if seal is not None:
        return f"records: {seal.n} chained, sealed by {seal.signer}"
    why = f"no bench key in {keys} (`magbench keys init` makes one)" if sealer is None \
        else "its end was not recorded"
    return f"records: chained, not sealed: {why}; an unsealed run cannot be approved"


def format_summary(summary: RunSummary, store_path: Path, config_path: Path | None = None
                   ) -> str:
    verdict = f" {summary.verdict.upper()}" if summary.verdict != Verdict.NONE else ""
    lines = [f"run {summary.run.uid}: {summary.status}{verdict} — {summary.outcome}"]
    results = {k: v for k, v in summary.results.items() if isinstance(v, dict)}
    if results:
        lines.append(f"  {'method':8} {'model':7} {'|B| rms µT':>11} {'heading° rms':>13} "
                     "identified")
        for method, row in results.items():
            if "error" in row:
                lines.append(f"  {method:8} no solution: {row['error']}")
                continue
            heading = row.get("heading_vs_encoder_rms_deg")
            lines.append(f"  {method:8} {row['model']:7} {row['field_error_rms_uT']:11.3f} "
                         f"{'' if heading is None else f'{heading:13.3f}':>13} "
                         f"{'yes' if row['identifiable'] else 'no'}")
    if summary.verdict != Verdict.NONE and "checks" in summary.results:
        r = summary.results
        lines.append(f"  verification {summary.verdict.upper()}: {r['checks'] - r['failed']} "
                     f"of {r['checks']} checks within limits at {r['stations']} stations")
    where = f" --config {config_path}" if config_path is not None else ""
    lines.append(f"  stored in {store_path}; `magbench show {summary.run.uid}{where}` for "
                 f"details, `magbench export {summary.run.uid} --csv FILE{where}` for the "
                 "samples")
    return "\n".join(lines)


CHECK_SCHEMA_VERSION = 1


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
    report["ok"] = report["turntable"]["ok"] and report["sensor"]["ok"]
    lines.append("all checks passed" if report["ok"] else "some checks FAILED")
    print(json.dumps(report, indent=2) if as_json else "\n".join(lines))
    return 0 if report["ok"] else EXIT_DEVICE


def _check_turntable(config: Any) -> tuple[dict[str, Any], str]:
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


def _check_sensor(config: Any) -> tuple[dict[str, Any], str]:
    try:
        with connected_sensor(config) as sensor:
            ident = sensor.identify()
    except (DeviceUnavailable, DeviceError) as exc:
        return {"ok": False, "error": str(exc)}, f"sensor sub: FAILED — {exc}"
    return ({"ok": True, "error": None, "model": ident.model, "serial": ident.serial,
             "firmware": ident.firmware},
            f"sensor sub: {ident.model} serial {ident.serial} firmware {ident.firmware}")
