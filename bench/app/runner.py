"""``magbench run`` and ``magbench procedures``: configuration, drivers, engine, output.

Everything that can be checked before the table moves is checked first: the procedure,
its parameters, the configuration, the scenario.  The engine then guarantees the stop.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

from bench.app import arguments as a
from bench.app.answerers import TerminalOperator
from bench.app.bench_factory import (
    SIM_SPEED,
    BenchHandles,
    open_bench,
    sim_operator,
)
from bench.app.key_commands import add_bench_key_options, bench_sealer, keys_folder
from bench.config import BenchConfig, load_config
from bench.errors import DeviceUnavailable, Terminated, UserInputError
from bench.geomag import ReferenceField
from bench.integrity.chain import Sealer
from bench.outcomes import RunStatus, Verdict
from bench.ports import DeviceError, Turntable
from bench.run import records as rec
from bench.run.engine import RunSummary, StopRequest, run_procedure
from bench.run.operator import Operator
from bench.run.procedure import Procedure
from bench.store import RunKey, Store
from procedures import get_procedure, registry

if TYPE_CHECKING:  # the simulator loads only for a run on it
    from sim_drivers.scenario import Scenario

EXIT_FAILED, EXIT_ABORTED = 1, 3

ProgressLine = Callable[[str, float | None], None]  # a step's message and the fraction done
SignalHandler = Callable[[int, FrameType | None], Any]


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench run`` and ``magbench procedures``."""
    run = sub.add_parser("run", help="run a bench procedure")
    run.add_argument("procedure", metavar="PROCEDURE",
                     help="azimuth-sweep, drilling-sim, multi-position, verification or "
                          "noise-check")
    run.add_argument("--sim", action="store_true", help="on the simulated bench, in-process")
    run.add_argument("--config", type=Path, metavar="FILE", help="bench configuration (TOML)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="a procedure parameter (repeatable)")
    run.add_argument("--speed", type=a.SPEED, default=None, metavar="X",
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
    run.set_defaults(func=run_from_cli)

    procs = sub.add_parser("procedures", help="the procedures and their parameters")
    procs.add_argument("procedure", nargs="?", metavar="PROCEDURE", help="only this one")
    procs.set_defaults(func=cmd_procedures)


def cmd_procedures(args: argparse.Namespace) -> int:
    """Each procedure's summary and parameters, read from its parameter model."""
    names = [args.procedure] if args.procedure else sorted(registry())
    for name in names:
        procedure = get_procedure(name)
        print(f"{procedure.name} {procedure.version}: {procedure.summary}")
        for info in procedure.parameter_info():
            limits = f"; {info.limits}" if info.limits else ""
            print(f"  {info.name}={info.default}  {info.help}{limits}")
    print("set them with `magbench run PROCEDURE --set KEY=VALUE`")
    return 0


class ProgressPrinter:
    """One line per step, with the fraction done when the procedure knows it."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self.start = time.monotonic()

    def __call__(self, message: str, fraction: float | None) -> None:
        done = f"{100 * fraction:3.0f}%" if fraction is not None else "    "
        self.out.write(f"[{time.monotonic() - self.start:6.1f} s {done}] {message}\n")
        self.out.flush()


def progress_lines(progress: ProgressLine) -> rec.Subscriber:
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


def execute(procedure: Procedure, params: Mapping[str, Any], store: Store,
            config: BenchConfig, reference: ReferenceField, sim: bool, speed: float,
            scenario: Scenario | None = None, operator_name: str | None = None,
            interactive: bool = False, progress: ProgressLine | None = None,
            operator: Operator | None = None, lockstep: bool = False,
            sealer: Sealer | None = None) -> RunSummary:
    """One run on the configured (or simulated) bench, recorded in ``store``."""
    with open_bench(config, sim=sim, speed=speed, scenario=scenario,
                    lockstep=lockstep) as bench:
        if operator is None:
            operator = sim_operator(bench.sim) if sim and not interactive \
                else TerminalOperator()
        return execute_on(bench, procedure, params, store, reference, operator,
                          operator_name, progress, sealer=sealer)


def execute_on(bench: BenchHandles, procedure: Procedure, params: Mapping[str, Any],
               store: Store, reference: ReferenceField, operator: Operator,
               operator_name: str | None = None, progress: ProgressLine | None = None,
               stop: threading.Event | None = None,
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
def signals_stop_the_run(turntable: Turntable, stop: threading.Event, operator: Operator
                         ) -> Iterator[Operator]:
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
    installed = {s: signal.getsignal(s) for s in RUN_SIGNALS}
    caught: dict[int, SignalHandler] = {s: h for s, h in installed.items()
                                         if callable(h)}  # ignored / default: kept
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

    def handler(signum: int, frame: FrameType | None) -> None:  # the main thread, between bytecodes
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

    def prompt(self, message: str, kind: str = "info",
               data: Mapping[str, Any] | None = None) -> None:
        with self._waiting():
            self.operator.prompt(message, kind, data)

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Mapping[str, Any] | None = None) -> str:
        with self._waiting():
            return self.operator.choose(message, options, kind, data)


def _stopper(read_fd: int, turntable: Turntable, stop: StopRequest,
             caught: dict[int, SignalHandler], asking: _Asking | None) -> None:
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


def seal_line(store: Store, run: RunKey, sealer: Sealer | None, keys: Path) -> str:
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
