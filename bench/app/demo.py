"""``magbench demo``: the main job on the simulated bench, end to end.

The simulated bench starts in-process (real Modbus TCP on loopback, a real pty); the
paper's azimuth sweep with magnet moves, the full-attitude multi-position calibration and
the verification pass run on it through the real drivers; everything goes to the store
under ``./magbench-data/``.  The runs are sealed with a demo bench key, and the certificate
is approved by a demo approver (not the demo's operator) and verified, with demo keys whose
passphrase is fixed and printed: ``DEMO_PASSPHRASE`` protects nothing.  ``--offline`` keeps
the earlier in-memory comparison of the methods on generated data.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bench.app import arguments as a
from bench.app.bench_factory import open_bench, sim_operator
from bench.app.runner import ProgressPrinter, execute_on
from bench.calibration.evaluation import parameter_errors
from bench.config import BenchConfig, ReferenceConfig, StoreConfig
from bench.geomag import LAB_LAT_DEG, LAB_LON_DEG, model_field
from bench.integrity.keys import KeyStore
from bench.outcomes import RunStatus
from bench.run.calibrations import auto_result
from bench.store import Store
from procedures import get_procedure
from reports.comparison import compare, format_table, noise_floor, uncalibrated_row
from sim_drivers.datasets import full_attitude, single_axis_sweep

if TYPE_CHECKING:
    from bench.app.certificate_verify import Verification

METHODS = ("pso", "so", "iso", "lm", "auto")
DEMO_SPEED = 50.0
DATA_DIR = Path("magbench-data")
DEMO_PASSPHRASE = "magbench-demo"  # printed by the demo: these keys are for showing only
DEMO_APPROVER, DEMO_ROLE = "Demo Approver", "Technical manager (demo)"
DEMO_OPERATOR = "demo"
DEMO_MARK = "DEMO-KEYS.txt"  # in a keys folder the demo made (and may use again)


# The demo's room has been surveyed: its field (the simulated Earth's, WMM2025 at the lab)
# with a stated standard uncertainty, so that the certificate can decide conformity (the
# model's own uncertainty, 138 nT and 0.2° in dip, would leave it undecided).
SURVEY_U = {"field_u_nT": 10.0, "dip_u_deg": 0.01, "declination_u_deg": 0.03}


def demo_config(data_dir: Path) -> BenchConfig:
    ref = BenchConfig().reference_field()
    return BenchConfig(
        store=StoreConfig(path=str(data_dir / "magbench.sqlite")),
        reference=ReferenceConfig(source="survey", field_uT=ref.total_uT,
                                  dip_deg=ref.dip_deg, declination_deg=ref.declination_deg,
                                  **SURVEY_U))


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench demo``."""
    demo = sub.add_parser("demo", help="the simulated bench: sweep, multi-position, verification")
    demo.add_argument("--offline", action="store_true",
                      help="only compare the methods on generated data, in memory")
    demo.add_argument("--seed", type=a.SEED, default=0, metavar="N", help="with --offline")
    demo.add_argument("--iterations", type=a.ITERATIONS, default=600, metavar="N",
                      help="with --offline")
    demo.add_argument("--speed", type=a.SPEED, default=DEMO_SPEED, metavar="X",
                      help="simulated seconds per wall second")
    demo.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    if args.offline:
        print(run_offline_demo(seed=args.seed, iterations=args.iterations))
    else:
        print(run_demo(speed=args.speed))
    return 0


def run_demo(data_dir: Path = DATA_DIR, speed: float = DEMO_SPEED, quiet: bool = False) -> str:
    """Run the procedures on one simulated bench, then write the sweep's run report and
    the calibration's certificate; returns the summary text."""
    start = time.monotonic()
    data_dir.mkdir(parents=True, exist_ok=True)
    config = demo_config(data_dir)
    reference = config.reference_field()
    progress = ProgressPrinter(io.StringIO() if quiet else None)
    plan = [("azimuth-sweep", {}),
            ("verification", {"calibration": "none", "samples_per_station": 5}),  # as found
            ("multi-position", {}), ("verification", {})]
    rows, written = [], []
    keys = demo_keys(data_dir)
    sealer = keys.bench_signer(DEMO_PASSPHRASE)
    with Store.open(config.store.path) as store, open_bench(config, sim=True,
                                                           speed=speed) as bench:
        operator = sim_operator(bench.sim)
        for name, overrides in plan:
            procedure = get_procedure(name)
            params = procedure.resolve([f"{k}={v}" for k, v in overrides.items()])
            summary = execute_on(bench, procedure, params, store, reference, operator,
                                 DEMO_OPERATOR, progress, sealer=sealer)
            rows.append((name, summary))
            if store.get_run(summary.run.uid).sample_count:
                csv = data_dir / f"{summary.run.uid}.csv"
                store.export_csv(summary.run, csv)
                written.append(csv)
        truth_K, truth_b = bench.sim.physics.errors.K, bench.sim.physics.errors.b
        lab = _lab_result(store, rows)
        stored = _sweep_results(store, rows)
        documents, verification = _documents(store, config, keys, data_dir, rows)
        written += documents
    lines = [f"magbench demo on the simulated bench (speed ×{speed:g}), reference field "
             f"{reference.total_uT:.3f} µT, dip {reference.dip_deg:.2f}° ({reference.source})",
             "", f"{'procedure':15} {'run':16} {'status':9} result"]
    for name, summary in rows:
        label = "verification" if name == "verification" and summary.results.get(
            "calibration_run") else "as found" if name == "verification" else name
        lines.append(f"{label:15} {summary.run.uid:16} {summary.status:9} "
                     f"{_headline(name, summary)}")
    if lab is not None:
        k_err, b_err = parameter_errors(lab.K, lab.b, truth_K, truth_b)
        lines.append("")
        lines.append(f"lab result (multi-position, auto) against the simulator's truth: "
                     f"K within {100 * k_err:.3f} %, b within {b_err:.3f} µT")
    sweep = dict(rows).get("azimuth-sweep")
    if sweep is not None and sweep.results:
        lines.append("")
        lines.append("azimuth sweep, methods compared (heading against the encoder, "
                     "one reference per revolution; warned: the result carries a warning, "
                     "do not use it):")
        for method, r in sweep.results.items():
            if "error" in r:
                lines.append(f"  {method:5} no solution: {r['error']}")
                continue
            lines.append(f"  {method:5} {r.get('model', ''):6} |B| rms "
                         f"{r['field_error_rms_uT']:7.3f} µT   heading "
                         f"{r.get('heading_vs_encoder_rms_deg', float('nan')):7.3f}° rms   "
                         f"identified {_identified(r, stored.get(method)):13} warned "
                         f"{'yes' if method in stored and stored[method].warnings else 'no'}")
    if verification is not None:
        lines.append("")
        lines.append(f"demo keys in {keys.folder} (passphrase {DEMO_PASSPHRASE!r}, for the "
                     f"demo only); the runs are sealed by the demo bench, the certificate "
                     f"approved by {DEMO_APPROVER!r} (the operator was {DEMO_OPERATOR!r})")
        lines.append(f"magbench certificate verify {verification.file}"
                     + ("" if keys.folder == data_dir / "keys" else f" --keys {keys.folder}")
                     + ":")
        lines += [f"  {state:7} {text}" for state, text in verification.checks]
        lines.append(f"  {verification.summary()}")
    lines.append("")
    lines.append("wrote:")
    lines.append(f"  {config.store.path} (the store: runs, samples, results, checks, audit)")
    lines += [f"  {p}" for p in written]
    lines.append(f"done in {time.monotonic() - start:.1f} s; `magbench runs` lists the runs, "
                 "`magbench show RUN` shows one")
    return "\n".join(lines)


def _headline(name: str, summary) -> str:
    r = summary.results
    if summary.status != RunStatus.FINISHED:
        return summary.outcome
    if name == "verification":
        return f"{summary.verdict.upper()}: {r['checks'] - r['failed']}/{r['checks']} checks"
    auto = r.get("auto", {})
    if "error" in auto:
        return f"auto: no solution: {auto['error']}"
    text = (f"auto: |B| rms {auto.get('field_error_rms_uT', float('nan')):.3f} µT, "
            f"{'identified' if auto.get('identifiable') else 'not identifiable'}")
    if "heading_vs_encoder_rms_deg" in auto:
        text += f", heading {auto['heading_vs_encoder_rms_deg']:.3f}° rms"
    if "coverage" in r:
        text += f", coverage {100 * r['coverage']:.0f} %"
    return text


def demo_keys(data_dir: Path) -> KeyStore:
    """The demo's lab CA, bench key and approver: in ``keys/`` beside the store, unless a
    real keys folder is there already (then ``demo-keys/``)."""
    folder = data_dir / "keys"
    if folder.exists() and not (folder / DEMO_MARK).exists():
        folder = data_dir / "demo-keys"
    keys = KeyStore(folder)
    keys.init_lab(DEMO_PASSPHRASE, "magbench demo laboratory", "demo-bench")
    (folder / DEMO_MARK).write_text(
        "Made by `magbench demo`: every key here has the passphrase "
        f"{DEMO_PASSPHRASE!r}. Do not use these keys for real certificates.\n")
    if not any(a.name == DEMO_APPROVER and not a.revoked for a in keys.approvers()):
        keys.add_approver(DEMO_APPROVER, DEMO_ROLE, DEMO_PASSPHRASE, DEMO_PASSPHRASE)
    return keys


def _documents(store: Store, config: BenchConfig, keys: KeyStore, data_dir: Path, rows
               ) -> tuple[list[Path], Verification | None]:
    """The sweep's run report and, if the last verification finished, the certificate of
    the calibration (with its DCC and coefficient files), approved and verified."""
    from bench.app.certificate_commands import approve, issue
    from bench.app.certificate_verify import verify_certificate
    from bench.app.report_commands import write_text_atomic
    from reports.html_report import render_run_report

    written = []
    runs = dict(rows)
    sweep = runs.get("azimuth-sweep")
    if sweep is not None:
        report = data_dir / f"{sweep.run.uid}.html"
        write_text_atomic(report, render_run_report(store, store.get_run(sweep.run.uid)),
                          overwrite=True)
        written.append(report)
    as_left = rows[-1][1]
    if as_left.status == RunStatus.FINISHED:
        folder = data_dir / "certificates"
        folder.mkdir(exist_ok=True)
        cert, paths = issue(store, config, as_left.run.uid, customer="Demo Drilling Ltd",
                            received=dt.date.fromisoformat(store.get_run(
                                as_left.run.uid).started_at[:10]), as_found=None,
                            out=folder, trust=keys.trust_at)
        _, approved = approve(store, keys, cert.number, DEMO_APPROVER, out=folder,
                              passphrase=lambda: DEMO_PASSPHRASE)
        paths.update(approved)
        written += paths.values()
        return written, verify_certificate(paths[f"{cert.number}.pdf"], keys, store)
    return written, None


def _sweep_results(store: Store, rows) -> dict:
    """The azimuth sweep's stored results by method (their warnings and observability)."""
    sweep = dict(rows).get("azimuth-sweep")
    if sweep is None or sweep.status != RunStatus.FINISHED:
        return {}
    return {r.method: r for r in store.results(sweep.run)}


def _identified(row: dict, stored) -> str:
    """``full``, ``heading-plane`` or ``none`` (``observability.identified``)."""
    if stored is not None and stored.observability.get("identified"):
        return stored.observability["identified"]
    return "full" if row.get("identifiable") else "none"


def _lab_result(store: Store, rows):
    for name, summary in rows:
        if name == "multi-position" and summary.status == RunStatus.FINISHED:
            return auto_result(store, summary.run)
    return None


def run_offline_demo(seed: int = 0, iterations: int = 600) -> str:
    """Every method on generated data in memory, compared against the known truth."""
    ref = model_field(LAB_LAT_DEG, LAB_LON_DEG)
    sets = {
        "full-attitude": full_attitude(1200, seed, field_uT=ref.total_uT, dip_deg=ref.dip_deg),
        "sweep+magnet": single_axis_sweep(1200, seed, field_uT=ref.total_uT,
                                          dip_deg=ref.dip_deg, magnet_moves=4),
    }
    rows = []
    for name, data in sets.items():
        rows.append(uncalibrated_row(name, data))
        rows += compare(name, data, METHODS, seed=seed, iterations=iterations)
    floors = {name: noise_floor(data) for name, data in sets.items()}
    head = (f"Reference field {ref.total_uT:.3f} µT, dip {ref.dip_deg:.2f}° ({ref.source})\n"
            "angle rms: azimuth error (full attitude) or heading error in the rotation plane "
            "(single-axis sweep) against the simulated truth\n")
    return head + format_table(rows, floors)


__all__ = ["run_demo", "run_offline_demo"]
