"""The seed paper's two experiments on the simulated bench (issue 21): acquisition through
the real procedures in lock-step, then every method on the recorded samples.

    turntable: ``azimuth-sweep`` at 6°/s, the simulated operator moving a magnet about the
               sub between revolutions (the paper's Fig. 3);
    drilling:  ``drilling-sim``, 20 rad/s, 20 Hz, 60 s, a magnet fixed to the collar (its
               Table 2 and Figs. 5 and 6).

The sensor's errors are the paper's Table 2 (``reports.paper.SENSOR_K``/``SENSOR_B``), the
site field its 52.65 µT.  Each procedure runs once, with its own comparison (the methods
with ``--search data``, seed 0, as a user's run gives; its stored results are what the run
report shows); the reproduction then solves the stored samples again with PSO, SO and ISO
for ``--search paper`` and ``--search data`` over the seeds, and lm and auto beside them.
A tap on the simulator gives the Earth's field behind every sample (``sim_drivers.truth_tap``),
so accuracy is measured against the truth on the same data.

Used by ``paper_reproduction.py`` and by the slow test of the page (shortened runs).
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.app.bench_factory import open_bench, sim_operator  # noqa: E402
from bench.app.runner import execute_on  # noqa: E402
from bench.calibration import CalibrationResult, calibrate  # noqa: E402
from bench.config import BenchConfig, Location, ReferenceConfig, StoreConfig  # noqa: E402
from bench.geomag import ReferenceField  # noqa: E402
from bench.reference.samples import SampleSet  # noqa: E402
from bench.store import Store  # noqa: E402
from procedures import get_procedure  # noqa: E402
from reports import paper  # noqa: E402
from reports.paper_scores import Experiment, Solve  # noqa: E402
from sim_drivers.physics import SensorErrors  # noqa: E402
from sim_drivers.scenario import Scenario  # noqa: E402
from sim_drivers.sensor_physics import Thermal  # noqa: E402
from sim_drivers.truth_tap import TruthTap  # noqa: E402

# Not in the paper, which gives the total field only: dip and declination at 35°N 113°E
# (IGRF-14 at 2023.5, /work notes: I = 53.74°, D = −5.35°), fixed so that every run is the
# same whatever the date.
SITE_DIP_DEG, SITE_DECLINATION_DEG = 53.74, -5.35
SEARCHES = ("paper", "data")
OPTIMISERS = paper.METHODS
DIRECT = ("lm", "auto")


@dataclass(frozen=True)
class Plan:
    """How long the experiments run and how hard the optimisers search."""

    seeds: int = 5
    population: int = paper.POPULATION
    iterations: int = paper.ITERATIONS
    sweep: tuple[str, ...] = (f"rate_deg_s={paper.TURNTABLE_RATE_DEG_S:g}",
                              "magnet_positions=3")
    drilling: tuple[str, ...] = (f"spin_rad_s={paper.DRILLING_SPIN_RAD_S:g}",
                                 f"duration_s={paper.DRILLING_DURATION_S:g}")
    sim_seed: int = 0


@dataclass
class Acquired:
    """One procedure's run and what the reproduction needs from it."""

    procedure: str
    run_uid: str
    store_path: Path
    samples: SampleSet
    earth_uT: np.ndarray  # the Earth's field behind each sample (sensor axes, µT)
    magnets_uT: np.ndarray  # the magnets' part of what the sensor saw
    procedure_results: dict[str, Any] = field(default_factory=dict)


def site_reference() -> ReferenceField:
    return ReferenceField(paper.SITE_FIELD_UT, SITE_DIP_DEG, SITE_DECLINATION_DEG,
                          "the paper's site field 52.65 µT; dip and declination IGRF-14")


def bench_config(store_path: Path) -> BenchConfig:
    return BenchConfig(
        store=StoreConfig(path=str(store_path)),
        location=Location(lat_deg=paper.SITE_LAT_DEG, lon_deg=paper.SITE_LON_DEG),
        reference=ReferenceConfig(source="survey", field_uT=paper.SITE_FIELD_UT,
                                  dip_deg=SITE_DIP_DEG, declination_deg=SITE_DECLINATION_DEG))


def scenario(seed: int) -> Scenario:
    return Scenario(seed=seed, reference=site_reference(), rate_hz=paper.DRILLING_RATE_HZ,
                    thermal=Thermal().without_drift(),  # the paper models no temperature
                    errors=SensorErrors(K=paper.SENSOR_K, b=paper.SENSOR_B))


def acquire(procedure_name: str, overrides: tuple[str, ...], store_dir: Path, plan: Plan,
            progress: Any = None) -> Acquired:
    """One run of ``procedure_name`` on the lock-step bench with the paper's sensor."""
    store_path = store_dir / "store.sqlite"
    config = bench_config(store_path)
    procedure = get_procedure(procedure_name)
    params = procedure.resolve([*overrides, f"population={plan.population}",
                                f"iterations={plan.iterations}"])
    with Store.open(store_path) as store, open_bench(
            config, sim=True, lockstep=True, scenario=scenario(plan.sim_seed)) as bench:
        tap = TruthTap(bench.sim)
        summary = execute_on(bench, procedure, params, store, bench.config.reference_field(),
                             sim_operator(bench.sim), "paper-reproduction",
                             progress or (lambda message, fraction: None))
        if summary.status != "finished":
            raise RuntimeError(f"{procedure_name} did not finish: {summary.outcome}")
        segments = [s for s in store.segments(summary.run) if s]
        samples = store.samples(summary.run, segments)
        keep, earth, magnets = tap.truth_for(samples.t_s)
        return Acquired(procedure_name, summary.run.uid, store_path, samples.subset(keep),
                        earth, magnets, dict(summary.results))


def solve_all(data: Acquired, reference: ReferenceField, plan: Plan,
              methods: tuple[str, ...] = (*OPTIMISERS, *DIRECT)) -> list[Solve]:
    """Every method on the run's samples: the optimisers for each search and seed, lm and
    auto once per seed (they take no search; auto's fallback takes the seed)."""
    solves = []
    for seed in range(plan.seeds):
        for method in methods:
            for search in (SEARCHES if method in OPTIMISERS else ("data",)):
                result = calibrate(data.samples, method, field_uT=reference.total_uT,
                                   dip_deg=reference.dip_deg, seed=seed,
                                   population=plan.population, iterations=plan.iterations,
                                   search=search)
                solves.append(Solve(method, search if method in OPTIMISERS else None, seed,
                                    result))
    return solves


def true_offset(data: Acquired) -> np.ndarray:
    """The offset a perfect calibration finds: the sensor's b plus, for a magnet fixed to
    the sub (constant in sensor axes), its field seen through the sensor (L·B_magnet).
    A magnet that moves relative to the sub is no constant: its field stays in the floor."""
    L = np.linalg.inv(paper.SENSOR_K)
    steady = np.ptp(data.magnets_uT, axis=0).max() < 1e-6 if len(data.magnets_uT) else True
    return paper.SENSOR_B + (L @ data.magnets_uT.mean(axis=0) if steady and
                             len(data.magnets_uT) else 0.0)


def experiment(name: str, data: Acquired, plan: Plan, reference: ReferenceField,
               solves: list[Solve]) -> Experiment:
    return Experiment(name=name, procedure=data.procedure, run_uid=data.run_uid,
                      samples=data.samples, earth_uT=data.earth_uT,
                      truth_K=paper.SENSOR_K, truth_b=true_offset(data), reference=reference,
                      solves=solves, seeds=plan.seeds, population=plan.population,
                      iterations=plan.iterations,
                      procedure_results=data.procedure_results)


def run_experiments(plan: Plan, work: Path | None = None, progress: Any = None
                    ) -> dict[str, Experiment]:
    """Both experiments, acquired then solved; each run's store under ``work`` (a
    temporary folder when None, removed at the end)."""
    reference = site_reference()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(work or tmp)
        out: dict[str, Experiment] = {}
        for name, proc, overrides in (("turntable", "azimuth-sweep", plan.sweep),
                                      ("drilling", "drilling-sim", plan.drilling)):
            folder = root / name
            folder.mkdir(parents=True, exist_ok=True)
            data = acquire(proc, overrides, folder, plan, progress)
            out[name] = experiment(name, data, plan, reference,
                                   solve_all(data, reference, plan))
        return out


__all__ = ["Acquired", "CalibrationResult", "Plan", "acquire", "run_experiments",
           "site_reference", "solve_all"]
