"""Shared fixtures: a store, the simulated bench in lock-step, and helpers that act on a run
at a point of its own record stream (deterministic, unlike a watcher polling on the wall
clock).

The CPU check that keeps the tiers honest lives in ``cpu_check.py``; its hooks are
registered here.

The lock-step bench runs the real drivers over real Modbus TCP on loopback and a real pty;
host and simulation share one ``LockstepClock``, so a run gives the same samples whatever
the machine's load.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from cpu_check import (  # noqa: F401 (the CPU check's hooks and fixture, registered here)
    cpu_budget,
    pytest_addoption,
    pytest_configure,
    pytest_runtest_logreport,
    pytest_runtest_makereport,
    pytest_runtest_setup,
    pytest_terminal_summary,
)
from helpers.sensor_subs import fake, make_sub, sub_driver  # noqa: F401 (the drivers' fixtures)

from bench.app.bench_factory import BenchHandles, open_bench, sim_operator
from bench.app.runner import execute_on
from bench.config import BenchConfig, StoreConfig
from bench.run import records as rec
from bench.run.engine import RunSummary
from bench.store import Store
from procedures import get_procedure


@pytest.fixture(autouse=True, scope="session")
def ctrl_c_reaches_the_processes_under_test() -> Iterator[None]:
    """A suite started as a background job inherits SIGINT ignored, and so would every
    process it starts: the Ctrl-C tests would then test nothing.  Python's own handler here
    makes SIGINT default again in the children (a handler does not survive exec)."""
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.open(tmp_path / "store.sqlite") as s:
        yield s


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[BenchHandles]:
    """The simulated bench in lock-step (the default scenario)."""
    config = BenchConfig(store=StoreConfig(path=str(tmp_path / "store.sqlite")))
    with open_bench(config, sim=True, lockstep=True) as handles:
        yield handles


def run(bench: BenchHandles, store: Store, name: str, *overrides: str, operator: Any = None,
        subscribers: Sequence[rec.Subscriber] = ()) -> RunSummary:
    """One procedure on the bench, answered by the simulated operator unless given one."""
    procedure = get_procedure(name)
    params = procedure.resolve(list(overrides))
    return execute_on(bench, procedure, params, store, bench.config.reference_field(),
                      operator or sim_operator(bench.sim), "test", lambda m, f: None,
                      subscribers=subscribers)


def when_recorded(segment: str, n: int, action: Callable[[], object]) -> rec.Subscriber:
    """A subscriber that runs ``action`` once ``n`` samples of ``segment`` were handed on
    (in the acquisition's thread, at a point of the run that lock-step makes exact)."""
    return rec.after_samples(n, action, segment)

