"""Benchmark of the calibration methods against the simulated truth (issue #2's targets).

    .venv/bin/python benchmarks/optimizers.py [--seeds 5] [--iterations 600] [--json OUT]

Data: a full-attitude set (1200 samples) and the paper's single-axis sweep (1200 samples),
clean and with a magnet moved about.  Methods: pso, so, iso, lm, auto and, as the outside
reference, pyswarms' GlobalBestPSO with the same budget (20 particles × 600 iterations,
c1 = 2, c2 = 1.5, w = 0.65, the mean of our PSO's 0.9 → 0.4 schedule).

pyswarms is run twice: on the paper's objective written directly from B = K(m − b)
(``PaperObjective.plain``, what a user of the library would write), and on our vectorised
evaluator (``PaperObjective.__call__``).  The ISO target is checked against the first and
the second is printed beside it, so the reader sees how much of the gain is the evaluator.
Medians over the seeds; run time is the solver's own wall time.  Each target is printed
as a ``TARGET`` line (``benchmarks/targets.py``); the script exits 0 whether they pass or not.

Then (issue 9) the paper's comparison — PSO, SO and ISO with its Table 2 sensor, printed
beside its figures, reported and not judged — and the targets at scale (``--large``,
600 000 samples): ISO's cost per evaluation against a chunked floor, peak RSS per method
in a fresh subprocess, and the CSV read.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.calibration import calibrate  # noqa: E402
from bench.calibration.evaluation import (  # noqa: E402
    azimuth_error_deg,
    parameter_errors,
    plane_heading_error_deg,
)
from bench.calibration.kernels import kernels  # noqa: E402
from bench.calibration.objective import PaperObjective  # noqa: E402
from bench.calibration.optimizers import OPTIMIZERS  # noqa: E402
from bench.calibration.params import apply, paper_bounds, unpack  # noqa: E402
from bench.calibration.search import ISO_OPTIONS, SEARCHES, full_space  # noqa: E402
from bench.reference.samples import save_csv  # noqa: E402
from reports.comparison import (  # noqa: E402
    ComparisonRow,
    angle_error,
    format_table,
    noise_floor,
    row_for,
)
from reports.paper import SENSOR_B, SENSOR_K, TABLE2  # noqa: E402
from sim_drivers.datasets import SyntheticSet, full_attitude, single_axis_sweep  # noqa: E402
from sim_drivers.physics import SensorErrors  # noqa: E402

METHODS = ("pso", "so", "iso", "lm", "auto")
PYSWARMS_INERTIA = 0.65


def datasets(seed: int) -> dict[str, SyntheticSet]:
    return {
        "full-attitude": full_attitude(1200, seed),
        "sweep": single_axis_sweep(1200, seed),
        "sweep+magnet": single_axis_sweep(1200, seed, magnet_moves=4),
    }


def run_pyswarms(data: SyntheticSet, seed: int, population: int, iterations: int,
                 fast: bool) -> ComparisonRow:
    import pyswarms as ps

    logging.getLogger("pyswarms").setLevel(logging.WARNING)
    objective = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    lb, ub = paper_bounds()
    np.random.seed(seed)  # pyswarms draws from numpy's global generator
    optimizer = ps.single.GlobalBestPSO(
        n_particles=population, dimensions=12, bounds=(lb, ub),
        options={"c1": 2.0, "c2": 1.5, "w": PYSWARMS_INERTIA})
    start = time.perf_counter()
    cost, x = optimizer.optimize(objective if fast else objective.plain, iters=iterations,
                                 verbose=False)
    runtime = time.perf_counter() - start
    K, b = unpack(np.asarray(x))
    field_rms = float(np.sqrt(np.mean(
        (np.linalg.norm((data.samples.m - b) @ K.T, axis=1) - data.field_uT) ** 2)))
    k_err, b_err = parameter_errors(K, b, data.truth.K, data.truth.b)
    name = "pyswarms-fast" if fast else "pyswarms"
    return ComparisonRow("", name, "full", runtime, float(cost), field_rms,
                         angle_error(data, K, b), k_err, b_err, False)


def median_rows(rows: list[ComparisonRow]) -> ComparisonRow:
    first = rows[0]

    def med(attr: str) -> float:
        return statistics.median(getattr(r, attr) for r in rows)

    return ComparisonRow(first.dataset, first.method, first.model, med("runtime_s"),
                         med("objective"), med("field_rms_uT"), med("angle_error_deg"),
                         med("k_error"), med("b_error_uT"),
                         all(r.identifiable for r in rows), any(r.warned for r in rows))


# --- the paper's comparison, reported beside its figures (not judged) -------------------



def paper_comparison(seeds: int, population: int, iterations: int) -> None:
    """PSO, SO and ISO as the paper ran them (20 × 600), with its Table 2 sensor, on one
    60 s revolution at 20 Hz (1200 samples, 6°/s) and on full-attitude data (1200): mean
    run time, field-magnitude error (max |‖B‖ − F|, the paper's ±) and mean absolute
    azimuth error (plane heading on the revolution, its constant part included), beside
    the paper's figures, with the ranking as measured."""
    truth = SensorErrors(K=SENSOR_K, b=SENSOR_B)
    sets = {"revolution": lambda seed: single_axis_sweep(1200, seed, truth=truth),
            "full-attitude": lambda seed: full_attitude(1200, seed, truth=truth)}
    print(f"\nthe paper's comparison: its Table 2 K and b, {population} × {iterations}, "
          f"{seeds} seeds, means (paper: its turntable data)")
    print(f"  {'data':14s} {'method':6s} {'time s':>8s} {'|B| err µT':>11s} {'az err °':>9s}"
          f"   paper: {'time s':>6s} {'±µT':>5s} {'az °':>5s}")
    for name, make in sets.items():
        scores = {}
        for method in ("pso", "so", "iso"):
            runs = []
            for seed in range(seeds):
                data = make(seed)
                res = calibrate(data.samples, method, field_uT=data.field_uT,
                                dip_deg=data.dip_deg, seed=seed, population=population,
                                iterations=iterations)
                B = apply(res.K, res.b, data.samples.m)
                field_err = float(np.max(np.abs(np.linalg.norm(B, axis=1) - data.field_uT)))
                runs.append((res.runtime_s, field_err, mean_abs_angle(data, res.K, res.b)))
            t, f, a = (statistics.mean(v) for v in zip(*runs, strict=True))
            scores[method] = a
            paper = TABLE2[method]
            pt, pf, pa = paper.runtime_s, paper.field_error_uT, paper.azimuth_mae_deg
            print(f"  {name:14s} {method:6s} {t:8.3f} {f:11.3f} {a:9.2f}   "
                  f"       {pt:6.2f} {pf:5.1f} {pa:5.1f}")
        ranking = " < ".join(sorted(scores, key=scores.get))
        print(f"  {name}: ranking by azimuth error as measured: {ranking} "
              "(paper: iso < so < pso)")


def mean_abs_angle(data: SyntheticSet, K: np.ndarray, b: np.ndarray) -> float:
    B_est = apply(K, b, data.samples.m)
    if data.rotation_axis is not None:
        err = plane_heading_error_deg(data.B_true, B_est, data.rotation_axis)
    else:
        err = azimuth_error_deg(data.samples.g, data.B_true, B_est)
    return float(np.mean(np.abs(err)))


# --- speed and memory at scale ------------------------------------------------------------

RSS_LIMIT_MB = {"pso": 300.0, "so": 300.0, "iso": 300.0, "auto": 300.0, "lm": 300.0}
CHILD = """
import resource, sys, time
sys.path.insert(0, {root!r})
from bench.reference.samples import load_csv
from bench.calibration import calibrate
t = time.perf_counter()
samples = load_csv({csv!r})
read_s = time.perf_counter() - t
if {method!r} != "read":
    calibrate(samples, {method!r}, field_uT={field!r}, dip_deg={dip!r}, seed=0,
              population={population}, iterations={iterations})
peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
try:  # Linux: ru_maxrss keeps the parent's peak across fork and exec; VmHWM is this image's
    with open("/proc/self/status") as fh:
        peak_mb = next(int(l.split()[1]) for l in fh if l.startswith("VmHWM:")) / 1024
except (OSError, StopIteration):
    pass
print(read_s, peak_mb)
"""


def at_scale(n: int, population: int, iterations: int) -> list[tuple[str, float, str, float]]:
    """The speed and memory targets on ``n`` full-attitude samples (issue 9): ISO's cost
    per member evaluation against a chunked numpy floor measured in the same run; peak
    RSS of a fresh subprocess per method (imports, CSV read and solve); CSV read plus its
    checks.

    Peak RSS is the child's VmHWM where Linux has it: a child's ru_maxrss starts at its
    parent's RSS at fork and survives exec, so it would report this process (~450 MB with
    the data in hand) for every method.
    """
    import subprocess
    import tempfile

    data = full_attitude(n, seed=11)
    checks = []
    objective = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    floor_s = evaluation_floor(objective, population) / population
    per_eval = np.inf  # best of three runs, as the floor is a best of many (shared cores)
    for seed in range(3):
        opt = OPTIMIZERS["iso"](objective, *paper_bounds(), population=population,
                                iterations=min(iterations, 200), seed=seed)
        per_eval = min(per_eval, opt.runtime_s / opt.evaluations)
    print(f"\nat {n} samples: ISO {1e3 * per_eval:.3f} ms per member evaluation, chunked "
          f"floor {1e3 * floor_s:.3f} ms")
    checks.append((f"iso_eval_cost_vs_floor_{n}", per_eval / floor_s, "<=", 1.5))
    root = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory() as tmp:
        csv = str(Path(tmp) / "samples.csv")
        save_csv(data.samples, csv)
        for method in ("read", *RSS_LIMIT_MB):
            code = CHILD.format(root=root, csv=csv, method=method, field=data.field_uT,
                                dip=data.dip_deg, population=population, iterations=iterations)
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout.split()
            read_s, rss_mb = float(out[0]), float(out[1])
            print(f"  {method}: peak RSS {rss_mb:.0f} MB (CSV read + checks {read_s:.2f} s)")
            if method == "read":
                checks.append((f"csv_read_and_checks_{n}_s", read_s, "<=", 3.0))
            else:
                checks.append((f"rss_{method}_{n}_mb", rss_mb, "<=", RSS_LIMIT_MB[method]))
    return checks


# --- speed at the paper's size (issue 20, item 6) -------------------------------------------

def paper_size_speed(population: int, iterations: int, repeats: int = 7
                     ) -> tuple[list[tuple[str, float, str, float]], list[tuple[str, float]]]:
    """Each optimiser at the paper's size (``population`` × ``iterations``, 1200
    full-attitude samples) in its ``--search data`` coordinates and in the paper's: the
    search's own wall time (best of ``repeats``), the same search on an objective that
    costs nothing (the optimiser's own loop), one population evaluation, and the
    arithmetic it cannot avoid, measured in the same run: the P × 10 by 10 × 1200 product,
    abs and sum, and the P × 12 by 12 × 12 penalty product, in numpy (BLAS).  The compiled
    evaluation (``kernels.py``) does that arithmetic and the rest in one call, so its ratio
    can fall below 1."""
    data = full_attitude(1200, seed=0)
    g, m, F, dip = data.samples.g, data.samples.m, data.field_uT, data.dip_deg
    arithmetic = _arithmetic(PaperObjective(g, m, F, dip), population, repeats)
    kern = kernels()
    print(f"\nat the paper's size ({population} × {iterations}, 1200 samples; best of "
          f"{repeats}; kernels: {kern.__name__ if kern else 'none, numpy'}): arithmetic of "
          f"one evaluation {1e6 * arithmetic:.1f} µs")
    checks, info = [], []
    for method in ("iso", "pso", "so"):
        for search in SEARCHES:
            space = full_space(g, m, F, dip, method, search)
            options = {"options": ISO_OPTIONS[search]} if method == "iso" else {}
            run_s = _best(lambda space=space, options=options, method=method: OPTIMIZERS[
                method](space.objective, space.lb, space.ub, population=population,
                        iterations=iterations, seed=0, **options), repeats)
            loop_s = _best(lambda space=space, options=options, method=method: OPTIMIZERS[
                method](_constant, space.lb, space.ub, population=population,
                        iterations=iterations, seed=0, **options), repeats)
            pop = space.lb + np.random.default_rng(0).random((population, 12)) * (
                space.ub - space.lb)
            eval_s = _best(lambda space=space, pop=pop: [space.objective(pop)
                                                         for _ in range(100)], repeats) / 100
            print(f"  {method:4} --search {search:5} ({space.kind:8}): {1e3 * run_s:6.1f} ms, "
                  f"evaluation {1e6 * eval_s:6.1f} µs = {eval_s / arithmetic:.2f} × the "
                  f"arithmetic; its own loop {1e3 * loop_s:5.1f} ms")
            key = f"{method}_{search}_{population}x{iterations}_1200"
            if method == "iso" and search == "data":
                checks += [(f"{key}_ms", 1e3 * run_s, "<=", 40.0),
                           (f"{method}_{search}_eval_vs_arithmetic", eval_s / arithmetic,
                            "<=", 3.0)]
            else:
                info += [(f"{key} ms", 1e3 * run_s),
                         (f"{method} {search} evaluation / arithmetic", eval_s / arithmetic)]
            info.append((f"{key} loop alone ms", 1e3 * loop_s))
    return checks, info


def _constant(population: np.ndarray) -> np.ndarray:
    """An objective that costs nothing: a search on it times the optimiser's own loop."""
    return np.zeros(len(population))


def _best(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _arithmetic(objective: PaperObjective, population: int, repeats: int) -> float:
    coef = np.random.default_rng(0).normal(size=(population, 10))
    d = np.random.default_rng(1).normal(size=(population, 12))
    block = np.empty((population, objective.n))
    root, w = objective._penalty_root, objective.weights

    def hundred() -> None:
        for _ in range(100):
            np.matmul(coef, objective._phi_t, out=block)
            np.abs(block, out=block)
            block @ w
            d @ root

    return _best(hundred, repeats) / 100


def evaluation_floor(objective: PaperObjective, population: int, repeats: int = 20) -> float:
    """Seconds for the least a population evaluation must do: one (P × 10) @ (10 × chunk)
    product per cache-sized chunk of the quadric monomials, then abs and sum (best of
    ``repeats``)."""
    phi, chunk = objective._phi_t, objective.chunk
    coef = np.random.default_rng(0).normal(size=(population, 10))
    block = np.empty((population, chunk))
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        total = np.zeros(population)
        for s in range(0, phi.shape[1], chunk):
            r = block[:, : min(chunk, phi.shape[1] - s)]
            np.matmul(coef, phi[:, s:s + chunk], out=r)
            np.abs(r, out=r)
            total += r.sum(axis=1)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--population", type=int, default=20)
    parser.add_argument("--iterations", type=int, default=600)
    parser.add_argument("--no-pyswarms", action="store_true")
    parser.add_argument("--no-paper", action="store_true", help="skip the paper's comparison")
    parser.add_argument("--large", type=int, default=600_000, metavar="N",
                        help="samples of the speed and memory targets (0: skip them)")
    parser.add_argument("--json", type=Path, help="write the medians and verdicts as JSON")
    args = parser.parse_args()

    by_key: dict[tuple[str, str], list[ComparisonRow]] = defaultdict(list)
    floors: dict[str, list[float]] = defaultdict(list)
    ratios: dict[str, list[float]] = defaultdict(list)
    for seed in range(args.seeds):
        for name, data in datasets(seed).items():
            floors[name].append(noise_floor(data))
            times = {}
            for method in METHODS:
                result = calibrate(data.samples, method, field_uT=data.field_uT,
                                   dip_deg=data.dip_deg, seed=seed,
                                   population=args.population, iterations=args.iterations)
                row = row_for(name, data, result)
                by_key[(name, method)].append(row)
                times[method] = row.runtime_s
            if not args.no_pyswarms:
                for fast in (False, True):
                    row = run_pyswarms(data, seed, args.population, args.iterations, fast)
                    row.dataset = name
                    by_key[(name, row.method)].append(row)
                    ratios[row.method].append(times["iso"] / row.runtime_s)
            print(f"seed {seed} {name}: done", file=sys.stderr)

    medians = [median_rows(rows) for rows in by_key.values()]
    floor = {name: statistics.median(v) for name, v in floors.items()}
    print(f"{args.seeds} seeds, population {args.population}, {args.iterations} iterations; "
          "medians.  angle rms: azimuth (full attitude) or heading in the rotation plane")
    print(format_table(medians, floor))

    def get(name: str, method: str) -> ComparisonRow:
        return next(r for r in medians if r.dataset == name and r.method == method)

    # The targets: (name, value, op, limit), each printed as a TARGET line (benchmarks/targets.py).
    checks: list[tuple[str, float, str, float]] = []
    info: list[tuple[str, float]] = []  # figures printed beside the targets, not judged
    if ratios:
        checks.append(("iso_vs_pyswarms_time_ratio", statistics.median(ratios["pyswarms"]),
                       "<=", 0.25))
        info.append(("ISO time / pyswarms time (our evaluator)",
                     statistics.median(ratios["pyswarms-fast"])))
    for method in ("lm", "auto"):
        r = get("full-attitude", method)
        checks += [
            (f"{method}_full_azimuth_rms_deg", r.angle_error_deg, "<=",
             1.10 * floor["full-attitude"]),  # 1.1 x the noise floor
            (f"{method}_full_k_error_pct", 100 * r.k_error, "<=", 0.5),
            (f"{method}_full_b_error_uT", r.b_error_uT, "<=", 0.1),
        ]
    for name in ("sweep", "sweep+magnet"):
        r = get(name, "auto")
        key = name.replace("+", "_")
        checks += [
            (f"auto_{key}_identifiable", float(r.identifiable), "<=", 0),  # must be flagged 0
            (f"auto_{key}_heading_rms_deg", r.angle_error_deg, "<=", 0.3),
        ]
        info.append((f"uncalibrated {name} heading rms",
                     angle_error(datasets(0)[name], np.eye(3), np.zeros(3))))
    if not args.no_paper:
        paper_comparison(args.seeds, args.population, args.iterations)
    more_checks, more_info = paper_size_speed(args.population, args.iterations)
    checks += more_checks
    info += more_info
    if args.large:
        checks += at_scale(args.large, args.population, args.iterations)
    print("\ntargets")
    passed = [target(*check) for check in checks]
    for label, value in info:
        print(f"  info  {label}: {value:.4g}")
    if args.json:
        doc = {"medians": [vars(r) for r in medians], "noise_floor_deg": floor,
               "checks": [{"name": n, "value": v, "op": op, "limit": lim, "pass": ok}
                          for (n, v, op, lim), ok in zip(checks, passed, strict=True)],
               "info": [{"label": lbl, "value": v} for lbl, v in info]}
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0  # a missed target is a MISS line; run_all.py judges


if __name__ == "__main__":
    sys.exit(main())
