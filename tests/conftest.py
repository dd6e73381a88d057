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



# --- a throwaway PostgreSQL for the lab store (marker postgres; tests/helpers/postgres.py)
@pytest.fixture(scope="session")
def pg() -> Iterator[Any]:
    """One server a test process; skipped without Debian's binaries unless
    ``MAGBENCH_REQUIRE_PG=1`` (CI), where their absence fails."""
    import os

    from helpers.postgres import pg_bin, pg_server

    bin_dir = pg_bin()
    if bin_dir is None:
        if os.environ.get("MAGBENCH_REQUIRE_PG") == "1":
            pytest.fail("MAGBENCH_REQUIRE_PG=1 but no PostgreSQL server binaries "
                        "(/usr/lib/postgresql/*/bin or MAGBENCH_PG_BIN)")
        pytest.skip("no PostgreSQL server binaries (apt-get install postgresql)")
    pytest.importorskip("psycopg")
    with pg_server(bin_dir) as server:
        yield server


@pytest.fixture(scope="session")
def pg_tls(tmp_path_factory: Any) -> Iterator[Any]:
    """A second server that also listens on 127.0.0.1 with TLS (a CA and a server
    certificate made for the session: ``pg_tls.ca_file``) and asks for passwords there."""
    from helpers.postgres import pg_bin, pg_server
    from helpers.tls import make_ca, server_cert, write_cert, write_key

    if pg_bin() is None:
        pytest.skip("no PostgreSQL server binaries (apt-get install postgresql)")
    folder = tmp_path_factory.mktemp("tls")
    ca = make_ca()
    server = server_cert(ca)
    files = (write_cert(server.cert, folder / "server.crt"),
             write_key(server.key, folder / "server.key"))
    with pg_server(pg_bin(), files) as srv:
        srv.ca_file = write_cert(ca.cert, folder / "ca.pem")  # type: ignore[attr-defined]
        yield srv


@pytest.fixture(scope="session")
def lab_template(pg: Any) -> str:
    """A database with the lab schema, the template of each test's lab database."""
    import psycopg

    from bench.lab.schema import migrate

    with psycopg.connect(pg.url(), autocommit=True) as conn:
        conn.execute('CREATE DATABASE "lab_template"')
    migrate(pg.url("lab_template"))
    return "lab_template"


@pytest.fixture
def lab_url(pg: Any, lab_template: str) -> str:
    """A fresh lab store (schema migrated) of this test's own."""
    return pg.new_database(lab_template)
