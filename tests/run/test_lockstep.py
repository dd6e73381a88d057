"""Lock-step simulation: the same seed gives the same run, bit for bit, however slowly the
host's threads happen to run.  Real drivers, real Modbus TCP, a real pty; the delays are
injected where a loaded machine would put them (the consumer of the samples, the reader of
the serial line, the encoder poll)."""

from __future__ import annotations

import hashlib
import random
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import run

from bench.acquisition.loop import Acquisition
from bench.acquisition.pairing import AngleRecorder
from bench.app.bench_factory import open_bench
from bench.config import BenchConfig, StoreConfig
from bench.reference.angles import wrap180
from bench.store import Store
from drivers.sensor_sub import SensorSub


def one_run(tmp_path: Path, name: str) -> tuple[str, list[tuple], str, str]:
    """A short drilling run on a fresh lock-step bench: (CSV sha256, results, status,
    verdict)."""
    folder = tmp_path / name
    folder.mkdir()
    config = BenchConfig(store=StoreConfig(path=str(folder / "store.sqlite")))
    with Store.open(folder / "store.sqlite") as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        summary = run(bench, store, "drilling-sim", "duration_s=4", "methods=lm,auto")
        csv = folder / "samples.csv"
        store.export_csv(summary.run, csv)
        results = [(r.method, r.K.tobytes(), r.b.tobytes()) for r in store.results(summary.run)]
        stored = store.get_run(summary.run.uid)
    return hashlib.sha256(csv.read_bytes()).hexdigest(), results, stored.status, \
        stored.verdict


def slowed(monkeypatch: pytest.MonkeyPatch, cls: type, method: str, rng: random.Random,
           max_s: float) -> None:
    original = getattr(cls, method)

    def late(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        time.sleep(rng.uniform(0.0, max_s))
        return original(self, *args, **kwargs)
    monkeypatch.setattr(cls, method, late)


@pytest.mark.slow
def test_the_same_seed_gives_the_same_samples_results_and_verdict_under_delays(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    idle = one_run(tmp_path, "idle")
    rng = random.Random(7)
    slowed(monkeypatch, Acquisition, "_drain", rng, 0.01)
    slowed(monkeypatch, SensorSub, "_handle", rng, 0.004)
    slowed(monkeypatch, AngleRecorder, "poll_once", rng, 0.003)
    delayed = one_run(tmp_path, "delayed")
    assert idle[2] == delayed[2] == "finished"
    assert idle[0] == delayed[0]  # the exported table, paired angles and bounds included
    assert idle[1] == delayed[1] and {m for m, _, _ in idle[1]} == {"lm", "auto"}
    assert idle[3] == delayed[3]


@pytest.fixture(scope="module")
def spin_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One short drilling run (3 s at 20 rad/s) in lock-step, for the pairing tests: its
    spin samples with paired angles, and the simulator's true angle at each."""
    folder = tmp_path_factory.mktemp("spin")
    config = BenchConfig(store=StoreConfig(path=str(folder / "store.sqlite")))
    with Store.open(folder / "store.sqlite") as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        summary = run(bench, store, "drilling-sim", "duration_s=3", "methods=lm")
        rows = [r for r in store.sample_rows(summary.run, ["spin"]) if r.outer_deg is not None]
        truth = np.array([bench.sim.motion.angles_at(r.device_time_s)[0] for r in rows])
        yield {"rows": rows, "truth": truth}


def test_lockstep_pairing_is_exact_to_the_grid(spin_run: dict[str, Any]) -> None:
    """With host and devices on one clock, every paired angle is within its own bound of
    the simulator's true angle at the sample's time."""
    rows, truth = spin_run["rows"], spin_run["truth"]
    paired = np.array([r.outer_deg for r in rows])
    bound = np.array([r.pair_bound_s for r in rows]) * np.degrees(20.0)  # rate × time bound
    error = wrap180(paired - truth)
    assert len(rows) >= 55
    assert np.all(np.abs(error) <= bound + 1e-6)


def test_the_steady_spin_bound_meets_the_timing_figure(spin_run: dict[str, Any]) -> None:
    """docs/timing.md: at 20 rad/s and 20 ms polls the pairing bound is at most 3.0°; in
    lock-step (no load in the brackets) every steady sample's bound must meet it."""
    rows = spin_run["rows"]
    bounds_deg = np.array([r.pair_bound_s for r in rows]) * np.degrees(20.0)
    assert len(rows) >= 55
    assert np.max(bounds_deg) <= 3.0
