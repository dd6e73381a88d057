"""Shared fixtures: a store, the simulated bench in lock-step, and helpers that act on a run
at a point of its own record stream (deterministic, unlike a watcher polling on the wall
clock).

The lock-step bench runs the real drivers over real Modbus TCP on loopback and a real pty;
host and simulation share one ``LockstepClock``, so a run gives the same samples whatever
the machine's load.
"""

from __future__ import annotations

import os
import resource
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from bench import records as rec
from bench.app.runner import execute_on
from bench.app.session import BenchHandles, open_bench, sim_operator
from bench.config import BenchConfig, StoreConfig
from bench.engine import RunSummary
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


# --- The CPU check: an unmarked test stays under its budget ---------------------------------

TIERS = ("realtime", "subprocess", "cluster", "slow")
"""The markers that take a test out of the fast tier (pyproject.toml registers them; a new
tier such as ``postgres`` goes in both places).  A test with none of them is held to the
CPU budget."""

CPU_BUDGET_S = 2.0
_START = pytest.StashKey[tuple[float, dict[int, tuple[str, float]]]]()
_USED = pytest.StashKey[float]()
_CALL_PASSED = pytest.StashKey[bool]()
_PROTOCOL_START = pytest.StashKey[float]()
_CPU_TIMES: list[tuple[float, str]] = []
_FILE_CPU: dict[str, float] = {}


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("magbench tiers")
    group.addoption("--cpu-budget", type=float, default=CPU_BUDGET_S, metavar="CPU_S",
                    help="fail an unmarked test that uses more CPU-s than this "
                         f"(default {CPU_BUDGET_S}; 0 turns the check off, e.g. under "
                         "coverage or a debugger)")
    group.addoption("--cpu-report", type=int, default=0, metavar="N",
                    help="list the N tests that used the most CPU (marked ones too)")


def pytest_configure(config: pytest.Config) -> None:
    registered = {line.split(":")[0].strip() for line in config.getini("markers")}
    missing = [m for m in TIERS if m not in registered]
    if missing:
        raise pytest.UsageError(f"tier markers not registered in pyproject.toml: {missing}")


def _cpu_s() -> float:
    """CPU-s of this process (every thread) and of the child processes it has waited for:
    process time, so time spent waiting (sleep, I/O, a lock, a loaded machine) is not
    counted."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _thread_cpu_s() -> dict[int, tuple[str, float]]:
    """CPU-s so far of each live Python thread, by native id (Linux /proc; empty elsewhere):
    only to name, in a failure, threads that were already running when the test began."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    times = {}
    for thread in threading.enumerate():
        try:
            fields = Path(f"/proc/self/task/{thread.native_id}/stat").read_text()
        except (OSError, TypeError):
            continue
        utime, stime = fields.rsplit(")", 1)[1].split()[11:13]
        times[thread.native_id] = (thread.name, (int(utime) + int(stime)) / tick)
    return times


@pytest.fixture(autouse=True)
def cpu_budget(request: pytest.FixtureRequest) -> Iterator[None]:
    """Measures the test's own CPU time for the check below.  Being the root conftest's
    autouse fixture, this is the first function-scoped fixture set up (pytest sets up the
    module- and session-scoped ones before any function-scoped one) and the last torn down:
    the figure is the setup, call and teardown of the test's function-scoped part, and a
    module fixture's cost (built once for many tests) is not billed to the first of them."""
    request.node.stash[_START] = (_cpu_s(), _thread_cpu_s())
    yield
    request.node.stash[_USED] = _cpu_s() - request.node.stash[_START][0]


def _tier(item: pytest.Item) -> str | None:
    return next((m for m in TIERS if item.get_closest_marker(m)), None)


def _over_budget(item: pytest.Item, used: float, budget: float) -> str:
    start_cpu, threads_before = item.stash[_START]
    message = (f"used {used:.2f} CPU-s, over the {budget:g} CPU-s budget of an "
               f"unmarked test: make it cheaper (a smaller population, fewer iterations, a "
               f"shorter lock-step plan, a module-scoped fixture for a run several tests "
               f"read) or mark it with its tier ({', '.join(TIERS)}; README, *Testing*).")
    # process_time counts every thread of the process: right for a lock-step bench whose
    # threads work for this test, wrong for a thread an earlier test left running.
    now = _thread_cpu_s()
    busy = [f"{name!r} {now[tid][1] - cpu:.2f} CPU-s" for tid, (name, cpu) in
            threads_before.items() if tid in now and now[tid][1] - cpu >= 0.1
            and tid != threading.main_thread().native_id]
    if busy:
        message += ("\nThreads already running when the test began worked during it (an "
                    "earlier test's thread left running is billed here): " + ", ".join(busy))
    return message


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    """Notes where the whole protocol of the test begins (its module fixtures included),
    for the per-file figure of ``--cpu-report``."""
    item.stash[_PROTOCOL_START] = _cpu_s()
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Fails an unmarked test whose setup and call went over the budget (its call report),
    or whose teardown took it over (an error at teardown); records every test's figure."""
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    if _START not in item.stash or call.when == "setup":
        return
    if call.when == "call":
        used = _cpu_s() - item.stash[_START][0]
    else:
        used = item.stash.get(_USED, None)
        if used is None:
            return
        report.user_properties.append(("cpu_s", used))
        if _PROTOCOL_START in item.stash:
            report.user_properties.append(("protocol_cpu_s",
                                           _cpu_s() - item.stash[_PROTOCOL_START]))
    budget = item.config.getoption("cpu_budget")
    checked = call.when == "call" or item.stash.get(_CALL_PASSED, False)
    if call.when == "call":
        item.stash[_CALL_PASSED] = report.passed
    if not budget or _tier(item) or used <= budget or not checked or not report.passed:
        return
    item.stash[_CALL_PASSED] = False  # one failure per test: the call, else the teardown
    report.outcome = "failed"
    report.longrepr = _over_budget(item, used, budget)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Collects the figures (under xdist, from the workers' reports) for ``--cpu-report``."""
    for key, value in report.user_properties:
        if key == "cpu_s":
            _CPU_TIMES.append((value, report.nodeid))
        elif key == "protocol_cpu_s":
            path = report.nodeid.split("::")[0]
            _FILE_CPU[path] = _FILE_CPU.get(path, 0.0) + value


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """The ``--cpu-report`` table, and the pytest-randomly seed (``-q`` hides the header
    that shows it, and a failure in random order needs it to be repeated)."""
    n = config.getoption("cpu_report")
    if n and _CPU_TIMES:
        terminalreporter.write_sep("=", f"{n} highest CPU times (CPU-s, function-scoped part)")
        for used, nodeid in sorted(_CPU_TIMES, reverse=True)[:n]:
            terminalreporter.write_line(f"{used:8.2f}  {nodeid}")
        terminalreporter.write_sep("=", f"{n} highest CPU times by file (CPU-s, its module "
                                        "fixtures included)")
        for path, used in sorted(_FILE_CPU.items(), key=lambda kv: -kv[1])[:n]:
            terminalreporter.write_line(f"{used:8.2f}  {path}")
    seed = getattr(config.option, "randomly_seed", None)
    if seed is not None and config.pluginmanager.hasplugin("randomly"):
        terminalreporter.write_line(f"pytest-randomly: repeat this order with "
                                    f"--randomly-seed={seed}")
