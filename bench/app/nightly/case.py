"""One nightly case: a scenario, a seed, a procedure, run through the real drivers against
the simulated bench in lock-step, against its own temporary store.

A case may run several procedures in sequence on one bench and store (``[[nightly.before]]``:
e.g. calibrate, load the calibration into the sub, verify the sub's own output); the last
run is the one judged, each run before it must end as its step expects, within its
attempts.  A ``tool-load`` step is ``magbench tool load`` of the latest calibration before
it, and the case checks every load against the simulated sub's memory itself: a load
reported as loaded must have left that very block active, a failed one the previous block.

The case taps the simulator's physics for the noise-free field behind every sample, so
that accuracy is judged against the truth on the same data: the azimuth error of each
method beside the error the simulator's true K and b give (``reports.comparison``'s
``angle_error`` / ``noise_floor``, the figures of the calibration-truth tests).  It returns a
plain dict (it crosses process and Dask boundaries); a failing case keeps its store, the
samples' CSV and the HTML run report in its directory.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench import __version__
from bench.app.bench_factory import open_bench, sim_operator, table_at_rest
from bench.app.nightly.scenarios import TOOL_LOAD, Check, Injection, NightlyScenario, Step, load
from bench.app.runner import execute_on
from bench.config import BenchConfig, StoreConfig
from bench.errors import UserInputError
from bench.outcomes import RunStatus, Verdict
from bench.run import records as rec
from bench.store import Store

# figure → (unit, better); a method's figures are "<method>.<name>"
METHOD_FIGURES = {"azimuth_deg": ("deg", "lower"), "azimuth_vs_floor": ("ratio", "lower"),
                  # a result given without a warning: what a lab would use unaware (a
                  # result that warns "do not use" counts 0 here, and 1 in `warned`)
                  "unwarned_vs_floor": ("ratio", "lower"), "warned": ("bool", "lower"),
                  "field_rms_nT": ("nT", "lower"), "dip_rms_deg": ("deg", "lower"),
                  "heading_vs_encoder_deg": ("deg", "lower"), "solve_s": ("s", "lower")}
CASE_FIGURES = {"floor.azimuth_deg": ("deg", "lower"), "floor.field_rms_nT": ("nT", "lower"),
                "samples": ("samples", "higher"), "link.frames_lost": ("frames", "lower"),
                "link.frames_rejected": ("frames", "lower"),
                "link.bad_checksum": ("frames", "lower"), "recoveries": ("count", "lower"),
                "table_stopped": ("bool", "higher"), "cpu_s": ("s", "lower"),
                "wall_s": ("s", "lower"),
                # a case with tool-load steps: its loads, checked against the sub's memory
                "tool.loads": ("count", "lower"), "tool.loads_failed": ("count", "lower"),
                "tool.half_loaded_reported": ("count", "lower"),
                "tool.failed_load_changed_block": ("count", "lower"),
                "tool.active_is_loaded": ("bool", "higher")}
TIMING = ("solve_s", "cpu_s", "wall_s")  # depend on the machine: never compared for equality


def is_timing(metric: str) -> bool:
    return metric.rsplit(".", 1)[-1] in TIMING


@dataclass(frozen=True)
class CaseSpec:
    """What a worker needs (picklable): the scenario file, the seed, where to keep files."""

    scenario_path: str
    seed: int
    out_dir: str  # the campaign's DIR; the case works under DIR/cases/<case_id>
    timeout_s: float = 600.0

    @property
    def scenario_name(self) -> str:
        return Path(self.scenario_path).stem


def case_id(scenario: str, procedure: str, seed: int) -> str:
    return f"{scenario}.{procedure}.seed{seed}"


@dataclass
class _Truth:
    """``reports.comparison.KnownTruth`` for bench data: the stored samples beside the
    field the simulator computed for each of them."""

    samples: Any
    truth: Any
    B_true: np.ndarray
    rotation_axis: np.ndarray | None
    disturbed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def run_case(spec: CaseSpec) -> dict[str, Any]:
    """Run one case; never raises for the case's own failure (that is a result), only the
    infrastructure's errors are returned in ``error``."""
    cpu0, wall0 = time.process_time(), time.monotonic()
    nsc = load(Path(spec.scenario_path))
    cid = case_id(nsc.name, nsc.procedure, spec.seed)
    work = Path(spec.out_dir) / "cases" / cid
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    doc: dict[str, Any] = {
        "case_id": cid, "scenario": nsc.name, "procedure": nsc.procedure, "seed": spec.seed,
        "summary": nsc.summary,
        "expected": {"status": nsc.expect_status, "verdict": nsc.expect_verdict},
        "software_version": __version__, "git_sha": None,
        "worker": f"{socket.gethostname()}:{os.getpid()}", "error": None, "kept": []}
    log = logging.FileHandler(work / "case.log", encoding="utf-8")
    root = logging.getLogger()
    root.addHandler(log)  # the drivers' and pymodbus' lines go to the case, not the console
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # as the CLI does
    try:
        doc.update(_run(nsc, spec, work))
    except Exception as exc:  # an infrastructure error: the campaign reports it (exit 4)
        doc["error"] = f"{type(exc).__name__}: {exc}"
        logging.getLogger(__name__).exception("case %s", cid)
    finally:
        root.removeHandler(log)
        log.close()
    doc["cpu_s"] = time.process_time() - cpu0
    doc["wall_s"] = time.monotonic() - wall0
    figures = doc.setdefault("figures", {})
    for name in ("cpu_s", "wall_s"):
        figures[name] = _figure(name, doc[name])
    doc["checks"] = evaluate_checks(nsc, doc) if doc["error"] is None else []
    doc["passed"] = doc["error"] is None and all(c["passed"] for c in doc["checks"])
    if doc["passed"]:
        shutil.rmtree(work, ignore_errors=True)
    else:
        doc["kept"] = _keep(work, doc.get("run_uid"))
    return doc


def _run(nsc: NightlyScenario, spec: CaseSpec, work: Path) -> dict[str, Any]:
    from procedures import get_procedure
    from sim_drivers.scenario import scenario_from_dict
    from sim_drivers.truth_tap import TruthTap

    scenario = scenario_from_dict(dict(nsc.scenario))
    scenario.seed = nsc.base_seed + spec.seed
    store_path = work / "store.sqlite"
    config = BenchConfig(store=StoreConfig(path=str(store_path)))
    procedure = get_procedure(nsc.procedure)
    params = procedure.resolve(nsc.overrides(spec.seed))
    ended: list[rec.RunEnded] = []
    stop = threading.Event()
    watchdog = threading.Timer(spec.timeout_s, stop.set)
    watchdog.daemon = True
    with Store.open(store_path) as store, \
            open_bench(config, sim=True, lockstep=True, scenario=scenario) as bench:
        tap = TruthTap(bench.sim)
        if nsc.byte_drop_probability:
            bench.sim.sensor.set_byte_drop(nsc.byte_drop_probability)
        subscribers: list[rec.Subscriber] = [
            lambda r: ended.append(r) if isinstance(r, rec.RunEnded) else None]
        subscribers += [_injector(bench.sim.sensor, inj) for inj in nsc.injections]
        sequence = _Sequence(bench, store, tap, scenario, stop, spec.seed)
        watchdog.start()
        try:
            ready = all(sequence.run_step(i, step) for i, step in enumerate(nsc.before, 1))
            summary = execute_on(bench, procedure, params, store, bench.config.reference_field(),
                                 _operator(bench.sim), "nightly", lambda m, f: None,
                                 stop=stop, subscribers=subscribers) if ready else None
        finally:
            watchdog.cancel()
        if stop.is_set():
            raise TimeoutError(f"the case ran longer than {spec.timeout_s:g} s and was "
                               "stopped")
        at_rest = table_at_rest(bench, poll_s=0.05)
        link = bench.sensor.link_stats()
        figures = sequence.figures
        out: dict[str, Any] = {"link": link, "figures": figures}
        if nsc.before:
            out["runs"] = sequence.runs
        if summary is None:
            last = sequence.runs[-1]
            return out | {"run_uid": None, "status": None, "verdict": None,
                          "outcome": f"not run: {last['step']} ended {last['status']} "
                                     f"({last['outcome']})"}
        figures.update(_figures(store, summary, procedure.name, tap, scenario, link))
        figures["table_stopped"] = _figure("table_stopped", float(at_rest and (
            not ended or ended[-1].stop_confirmed or summary.status != RunStatus.FINISHED)))
        if nsc.before:
            out["runs"].append(_run_doc(f"{nsc.procedure} (judged)", summary, 1))
        return out | {"run_uid": summary.run.uid, "status": summary.status,
                      "verdict": summary.verdict, "outcome": summary.outcome}


def _run_doc(step: str, summary: Any, attempt: int) -> dict[str, Any]:
    return {"step": step, "attempt": attempt, "run_uid": summary.run.uid,
            "status": summary.status, "verdict": summary.verdict, "outcome": summary.outcome}


class _Sequence:
    """The runs before the judged one, on one bench and store: each step repeated until it
    ends as expected (or its attempts are spent); ``figures`` gathers every run's."""

    def __init__(self, bench: Any, store: Store, tap: Any, scenario: Any,
                 stop: threading.Event, seed: int) -> None:
        self.bench, self.store, self.tap, self.scenario = bench, store, tap, scenario
        self.stop, self.seed = stop, seed
        self.runs: list[dict[str, Any]] = []
        self.figures: dict[str, dict[str, Any]] = {}
        self.calibration: str | None = None  # the latest finished calibration run
        self.loads: list[_LoadCheck] = []

    def run_step(self, index: int, step: Step) -> bool:
        """Run ``step``; True when it ended as expected, so the sequence goes on."""
        name = f"before {index} {step.procedure}"
        for attempt in range(1, step.attempts + 1):
            summary = self._load() if step.procedure == TOOL_LOAD else self._procedure(step)
            if summary is None:  # refused before anything was written
                return False
            self.runs.append(_run_doc(name, summary, attempt))
            if summary.status == step.expect_status and (
                    step.expect_verdict is None or summary.verdict == step.expect_verdict):
                return True
            if self.stop.is_set():
                return False
        return False

    def _procedure(self, step: Step) -> Any:
        from procedures import get_procedure

        procedure = get_procedure(step.procedure)
        summary = execute_on(self.bench, procedure, procedure.resolve(step.overrides(self.seed)),
                             self.store, self.bench.config.reference_field(),
                             _operator(self.bench.sim), "nightly", lambda m, f: None,
                             stop=self.stop)
        if procedure.name == "multi-position" and summary.status == RunStatus.FINISHED:
            self.calibration = summary.run.uid
        self.figures.update(_figures(self.store, summary, procedure.name, self.tap,
                                     self.scenario, {}))
        return summary

    def _load(self) -> Any:
        from bench.app.tool_commands import block_from_run, load_into

        memory = self.bench.sim.sensor.cal  # the simulated sub's own memory: the truth
        try:
            if self.calibration is None:
                raise UserInputError("no finished calibration before the tool-load step")
            block = block_from_run(self.store, self.calibration)
            before = memory.stored
            summary = load_into(self.bench, self.store, block, self.calibration, "nightly")
        except UserInputError as exc:
            self.runs.append({"step": TOOL_LOAD, "attempt": 1, "run_uid": None,
                              "status": "refused", "verdict": None, "outcome": str(exc)})
            return None
        self.loads.append(_LoadCheck.of(self.store, summary.run.uid, block, before, memory))
        self._load_figures()
        return summary

    def _load_figures(self) -> None:
        loads = self.loads
        reported = [c for c in loads if c.reported_crc is not None]
        last = reported[-1] if reported else None
        values = {"tool.loads": len(loads),
                  "tool.loads_failed": sum(c.reported_crc is None for c in loads),
                  "tool.half_loaded_reported": sum(not c.active_is_reported for c in reported),
                  "tool.failed_load_changed_block": sum(
                      c.reported_crc is None and c.changed for c in loads),
                  "tool.active_is_loaded": float(last is not None and last is loads[-1]
                                                 and last.active_is_reported)}
        for name, value in values.items():
            self.figures[name] = _figure(name, value)


@dataclass(frozen=True)
class _LoadCheck:
    """One recorded tool-load run beside what the simulated sub's memory holds after it."""

    run_uid: str
    reported_crc: str | None  # the block CRC the run reports as loaded (None: not loaded)
    active_is_reported: bool  # the sub's active block is the written block, with that CRC
    changed: bool  # the sub's stored block differs from before the run

    @classmethod
    def of(cls, store: Store, uid: str, block: Any, before: bytes | None,
           memory: Any) -> _LoadCheck:
        run = store.get_run(uid)  # as recorded, not as the summary says
        crcs = [e.data["block_crc"] for e in store.events(run)
                if isinstance(e.data, dict) and "block_crc" in e.data]
        reported = crcs[-1] if run.status == RunStatus.FINISHED and run.verdict == Verdict.PASS \
            and crcs else None
        active = memory.block
        is_reported = reported is not None and active is not None and \
            block.matches(active) and f"{memory.active_crc:08X}" == reported and \
            memory.stored == active.encode()
        return cls(uid, reported, is_reported, memory.stored != before)


def _operator(simbench: Any) -> Any:
    """The simulated operator, who also clears a turntable fault before answering retry
    (the technician freeing a jammed axis); link drops are left alone (no cable to plug)."""
    operator = sim_operator(simbench)

    def clear_and_retry(data: Any) -> str:
        for fault in simbench.scenario.turntable_faults:
            if fault.fault != "link_drop":
                simbench.clear(fault.fault, fault.axis)
        return "retry"

    operator.handlers["fault"] = clear_and_retry
    return operator


def _injector(sensor: Any, inj: Injection) -> rec.Subscriber:
    """Puts CRC-valid frames the sub did not sample on the line once ``after_samples``
    samples were recorded (a point of the run lock-step makes exact)."""
    def forge() -> None:
        for i in range(inj.frames):
            sensor.forge_data(inj.seq_offset + i, inj.t_offset_us, m_uT=inj.m_uT)
    return rec.after_samples(inj.after_samples, forge)


def _figure(name: str, value: float | None) -> dict[str, Any]:
    key = name.rsplit(".", 1)[-1] if name not in CASE_FIGURES else name
    unit, better = CASE_FIGURES.get(name) or METHOD_FIGURES[key]
    if value is not None and not np.isfinite(value):
        value = None
    return {"value": None if value is None else float(value), "unit": unit, "better": better}


def _figures(store: Store, summary: Any, procedure: str, tap: Any, scenario: Any,
             link: dict[str, int]) -> dict[str, dict[str, Any]]:
    from reports.comparison import angle_error, noise_floor

    figures: dict[str, dict[str, Any]] = {}
    samples = store.samples(summary.run)
    figures["samples"] = _figure("samples", len(samples))
    figures["link.frames_lost"] = _figure("link.frames_lost", link.get("frames_lost", 0))
    figures["link.frames_rejected"] = _figure("link.frames_rejected", sum(
        link.get(k, 0) for k in ("rejected_crc", "rejected_range", "rejected_time",
                                 "rejected_seq")))
    figures["link.bad_checksum"] = _figure("link.bad_checksum", link.get("bad_checksum", 0))
    figures["recoveries"] = _figure("recoveries", len(store.events(summary.run, "recovery")))
    for m in store.measurements(summary.run):  # a verification's or noise check's figures
        name = "measure." + "_".join(m.name.split())
        figures[name] = {"value": float(m.value), "unit": m.unit, "better": "lower"}
    results = store.results(summary.run)
    if not results or len(samples) == 0:
        return figures
    matched, B_true = tap.field_for(samples)
    single_axis = procedure in ("azimuth-sweep", "drilling-sim")
    truth = _Truth(matched, scenario.errors, B_true,
                   np.array([0.0, 0.0, 1.0]) if single_axis else None)
    floor = noise_floor(truth) if len(matched) else None
    figures["floor.azimuth_deg"] = _figure("floor.azimuth_deg", floor)
    true_field = scenario.errors.field_from_raw(matched.m)
    figures["floor.field_rms_nT"] = _figure("floor.field_rms_nT", 1e3 * float(np.sqrt(np.mean(
        (np.linalg.norm(true_field, axis=1) - np.linalg.norm(B_true, axis=1)) ** 2))))
    seen: dict[str, int] = {}
    for result in results:
        seen[result.method] = seen.get(result.method, 0) + 1
        method = result.method if seen[result.method] == 1 else \
            f"{result.method}#{seen[result.method]}"
        azimuth = angle_error(truth, result.K, result.b) if len(matched) else None
        vs_floor = azimuth / floor if azimuth is not None and floor else None
        values = {"azimuth_deg": azimuth, "azimuth_vs_floor": vs_floor,
                  "unwarned_vs_floor": 0.0 if result.warnings else vs_floor,
                  "warned": float(bool(result.warnings)),
                  "field_rms_nT": 1e3 * result.metrics.get("field_error_rms_uT", np.nan),
                  "dip_rms_deg": result.metrics.get("dip_error_rms_deg"),
                  "solve_s": result.runtime_s}
        row = summary.results.get(method)
        if isinstance(row, dict) and "heading_vs_encoder_rms_deg" in row:
            values["heading_vs_encoder_deg"] = row["heading_vs_encoder_rms_deg"]
        for name, value in values.items():
            figures[f"{method}.{name}"] = _figure(name, value)
    return figures


def _limit(check: Check) -> float:
    if isinstance(check.limit, float):
        return check.limit
    key = check.limit.removeprefix("tolerance.")
    return float(getattr(BenchConfig().tolerances, key))


def evaluate_checks(nsc: NightlyScenario, doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The expected outcome first (status, verdict), then every check of the file."""
    out = [{"name": "status", "metric": "status", "op": "==", "limit": nsc.expect_status,
            "value": doc.get("status"), "passed": doc.get("status") == nsc.expect_status}]
    if nsc.expect_verdict is not None:
        out.append({"name": "verdict", "metric": "verdict", "op": "==",
                    "limit": nsc.expect_verdict, "value": doc.get("verdict"),
                    "passed": doc.get("verdict") == nsc.expect_verdict})
    for i, step in enumerate(nsc.before, 1):  # each run before the judged one, its last try
        name = f"before {i} {step.procedure}"
        tries = [r for r in doc.get("runs", []) if r["step"] == name]
        last = tries[-1] if tries else {}
        passed = last.get("status") == step.expect_status and (
            step.expect_verdict is None or last.get("verdict") == step.expect_verdict)
        out.append({"name": f"{name}: status", "metric": "status", "op": "==",
                    "limit": step.expect_status, "value": last.get("status"),
                    "passed": passed})
    compare: dict[str, Callable[[float, float], bool]] = {
        "<=": lambda v, lim: v <= lim, ">=": lambda v, lim: v >= lim}
    for check in nsc.checks:
        value = doc.get("figures", {}).get(check.metric, {}).get("value")
        limit = _limit(check)
        passed = value is not None and compare[check.op](value, limit)
        out.append({"name": check.name, "metric": check.metric, "op": check.op,
                    "limit": limit, "value": value, "passed": passed})
    return out


def _keep(work: Path, run_uid: str | None) -> list[str]:
    """A failing case's evidence: its store, the samples as CSV, the HTML run report."""
    kept = []
    store_path = work / "store.sqlite"
    if store_path.exists() and run_uid is not None:
        try:
            from reports.html_report import render_run_report

            with Store.open(store_path) as store:
                run = store.get_run(run_uid)
                store.export_csv(run, work / "samples.csv")
                (work / "report.html").write_text(render_run_report(store, run),
                                                  encoding="utf-8")
        except Exception as exc:  # the evidence is best effort; the case result stands
            (work / "keep-error.txt").write_text(f"{type(exc).__name__}: {exc}\n",
                                                 encoding="utf-8")
    for path in sorted(work.iterdir()):
        kept.append(str(path))
    return kept
