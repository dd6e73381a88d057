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
Medians over the seeds; run time is the solver's own wall time.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.calibration import calibrate  # noqa: E402
from bench.calibration.evaluation import parameter_errors  # noqa: E402
from bench.calibration.objective import PaperObjective  # noqa: E402
from bench.calibration.params import paper_bounds, unpack  # noqa: E402
from reports.comparison import (  # noqa: E402
    ComparisonRow,
    angle_error,
    format_table,
    noise_floor,
    row_for,
)
from sim_drivers.datasets import SyntheticSet, full_attitude, single_axis_sweep  # noqa: E402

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
                         all(r.identifiable for r in rows))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--population", type=int, default=20)
    parser.add_argument("--iterations", type=int, default=600)
    parser.add_argument("--no-pyswarms", action="store_true")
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

    checks = []
    if ratios:
        ratio = statistics.median(ratios["pyswarms"])
        checks.append(("ISO time / pyswarms time (direct objective) <= 0.25", ratio,
                       ratio <= 0.25))
        checks.append(("ISO time / pyswarms time (our evaluator), for information",
                       statistics.median(ratios["pyswarms-fast"]), None))
    for method in ("lm", "auto"):
        r = get("full-attitude", method)
        limit = 1.10 * floor["full-attitude"]
        checks.append((f"{method} full-attitude azimuth rms <= 1.1 x noise floor "
                       f"({limit:.4f} deg)", r.angle_error_deg, r.angle_error_deg <= limit))
        checks.append((f"{method} full-attitude K error <= 0.5 %", 100 * r.k_error,
                       r.k_error <= 0.005))
        checks.append((f"{method} full-attitude b error <= 0.1 uT", r.b_error_uT,
                       r.b_error_uT <= 0.1))
    for name in ("sweep", "sweep+magnet"):
        r = get(name, "auto")
        checks.append((f"auto {name}: flagged not identifiable", float(r.identifiable),
                       not r.identifiable))
        checks.append((f"auto {name}: heading rms <= 0.3 deg", r.angle_error_deg,
                       r.angle_error_deg <= 0.3))
        checks.append((f"uncalibrated {name} heading rms (for information)",
                       angle_error(datasets(0)[name], np.eye(3), np.zeros(3)), None))
    print("\ntargets")
    for label, value, ok in checks:
        verdict = "" if ok is None else ("PASS" if ok else "FAIL")
        print(f"  {verdict:4}  {label}: {value:.4g}")
    if args.json:
        doc = {"medians": [vars(r) for r in medians], "noise_floor_deg": floor,
               "checks": [{"label": lbl, "value": v, "pass": ok} for lbl, v, ok in checks]}
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0 if all(ok is not False for _, _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
