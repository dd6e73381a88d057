"""Benchmark: one azimuth-sweep revolution (60 s at 6°/s, 20 Hz) on the simulated bench in
lock-step, through the real drivers and the engine, twice.

    .venv/bin/python benchmarks/lockstep_run.py [--repeats 2]

Reports per run the simulated time, the clock instants it took (how often lock-step time
moved: each is a round of thread hand-offs and the Modbus polls due there, the cost
figure), and the wall and CPU time (the lock-step clock goes as fast as the machine
allows; the figures say how fast that is), and whether the runs' exported sample tables
are identical (sha256), which lock-step promises whatever the machine's load.  TARGET lines
(``benchmarks/targets.py``); exit status 0 either way.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.app.bench_factory import open_bench, sim_operator  # noqa: E402
from bench.app.runner import execute_on  # noqa: E402
from bench.config import BenchConfig, StoreConfig  # noqa: E402
from bench.store import Store  # noqa: E402
from procedures import get_procedure  # noqa: E402

WALL_LIMIT_S = 12.0  # a 60 s revolution at 5× real time or better
INSTANTS_LIMIT_PER_S = 65.0  # the 20 ms polls (50/s) and the 20 Hz frames off their grid


@dataclass
class Run:
    wall_s: float
    cpu_s: float
    simulated_s: float
    instants: int
    digest: str
    rows: int


def one_run(folder: Path) -> Run:
    config = BenchConfig(store=StoreConfig(path=str(folder / "store.sqlite")))
    wall0, cpu0 = time.monotonic(), time.process_time()
    with Store.open(folder / "store.sqlite") as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        procedure = get_procedure("azimuth-sweep")
        params = procedure.resolve(["magnet_positions=1", "methods=lm"])
        summary = execute_on(bench, procedure, params, store, config.reference_field(),
                             sim_operator(bench.sim), "benchmark", lambda m, f: None)
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
        simulated, instants = bench.clock.now(), bench.clock.instants
        csv = folder / "samples.csv"
        rows = store.export_csv(summary.run, csv)
    return Run(wall, cpu, simulated, instants, hashlib.sha256(csv.read_bytes()).hexdigest(),
               rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    runs: list[Run] = []
    for i in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            runs.append(one_run(Path(tmp)))
        r = runs[-1]
        print(f"run {i + 1}: {r.simulated_s:.1f} s simulated in {r.instants} instants "
              f"({r.instants / r.simulated_s:.1f}/s), {r.wall_s:.2f} s wall "
              f"(×{r.simulated_s / r.wall_s:.1f}), {r.cpu_s:.2f} s CPU "
              f"({1e3 * r.cpu_s / r.instants:.2f} ms per instant), {r.rows} samples, "
              f"sha256 {r.digest[:16]}")
    target("lockstep_revolution_wall_max_s", max(r.wall_s for r in runs), "<=", WALL_LIMIT_S)
    target("lockstep_instants_per_simulated_s", max(r.instants / r.simulated_s for r in runs),
           "<=", INSTANTS_LIMIT_PER_S)
    target("lockstep_identical_runs", float(len({r.digest for r in runs}) == 1), ">=", 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
