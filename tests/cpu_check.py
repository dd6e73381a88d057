"""The CPU check that keeps the test tiers honest (README, *Testing*); its hooks and fixture
are imported by ``tests/conftest.py``.

Each test's CPU time is measured with ``time.process_time`` (every thread of the process)
plus the CPU of the child processes it waited for, from the setup of its function-scoped
fixtures to their teardown.  An unmarked test over the budget (2 CPU-s) fails and is told
to get cheaper or carry its tier's marker.  Process time does not count waiting (a sleep,
I/O, a lock), so a loaded machine does not slow a test's figure the way it slows its wall
time.

Two things can still bill a test for work that is not its own:

* A thread an earlier test left running: process time counts every thread, which is right
  for a lock-step bench whose threads work for this test.  The failure names each thread
  that was already running when the test began and worked during it.
* Code that works per unit of wall time (a UI redrawing at 10 Hz, a poll every 20 ms):
  when the machine is loaded its wall time stretches and its CPU with it.  The threads'
  run-queue wait (Linux ``schedstat``: time runnable but waiting for a core) shows that:
  a test whose threads waited for a core more than ``LOADED`` times as long as they ran is
  not failed but listed at the end of the run, to be checked on an idle machine.  An idle
  machine (CI, a developer's run) enforces the budget.
"""

from __future__ import annotations

import resource
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest

TIERS = ("realtime", "subprocess", "cluster", "browser", "slow")
"""The markers that take a test out of the fast tier (pyproject.toml registers them; a new
tier such as ``postgres`` goes in both places).  A test with none of them is held to the
CPU budget."""

CPU_BUDGET_S = 2.0
LOADED = 0.5  # run-queue wait / run time of the test's threads above which a machine is loaded


class ThreadTimes(NamedTuple):
    name: str
    run_s: float  # on a core
    wait_s: float  # runnable, waiting for a core


class Start(NamedTuple):
    cpu_s: float
    threads: dict[int, ThreadTimes]


_START = pytest.StashKey[Start]()
_USED = pytest.StashKey[float]()
_CALL_PASSED = pytest.StashKey[bool]()
_PROTOCOL_START = pytest.StashKey[float]()
_CPU_TIMES: list[tuple[float, str]] = []
_FILE_CPU: dict[str, float] = {}
_LOADED: list[tuple[float, float, str]] = []


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("magbench tiers")
    group.addoption("--cpu-budget", type=float, default=CPU_BUDGET_S, metavar="CPU_S",
                    help="fail an unmarked test that uses more CPU-s than this "
                         f"(default {CPU_BUDGET_S}; 0 turns the check off, e.g. under "
                         "coverage or a debugger)")
    group.addoption("--cpu-report", type=int, default=0, metavar="N",
                    help="list the N tests and files that used the most CPU (marked ones "
                         "too)")


def pytest_configure(config: pytest.Config) -> None:
    registered = {line.split(":")[0].strip() for line in config.getini("markers")}
    missing = [m for m in TIERS if m not in registered]
    if missing:
        raise pytest.UsageError(f"tier markers not registered in pyproject.toml: {missing}")


def cpu_s() -> float:
    """CPU-s of this process (every thread) and of the child processes it has waited for."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def thread_times() -> dict[int, ThreadTimes]:
    """Run and run-queue wait so far of each live Python thread, by native id (Linux
    ``/proc/self/task/*/schedstat``; empty elsewhere, and then the check always applies)."""
    times = {}
    for thread in threading.enumerate():
        try:
            run_ns, wait_ns = Path(f"/proc/self/task/{thread.native_id}/schedstat"
                                   ).read_text().split()[:2]
        except (OSError, TypeError, ValueError):
            continue
        times[thread.native_id] = ThreadTimes(thread.name, int(run_ns) / 1e9,
                                              int(wait_ns) / 1e9)
    return times


def contention(start: Start) -> float:
    """Run-queue wait over run time, since ``start``, of the threads alive then and now."""
    now = thread_times()
    run = sum(now[t].run_s - s.run_s for t, s in start.threads.items() if t in now)
    wait = sum(now[t].wait_s - s.wait_s for t, s in start.threads.items() if t in now)
    return wait / run if run > 0.05 else 0.0


@pytest.fixture(autouse=True)
def cpu_budget(request: pytest.FixtureRequest) -> Iterator[None]:
    """Measures the test's own CPU time for the check.  As the root conftest's autouse
    fixture this is the first function-scoped fixture set up (pytest sets up the module-
    and session-scoped ones before any function-scoped one) and the last torn down: the
    figure is the setup, call and teardown of the test's function-scoped part, and a module
    fixture's cost (built once for many tests) is not billed to the first of them."""
    request.node.stash[_START] = Start(cpu_s(), thread_times())
    yield
    request.node.stash[_USED] = cpu_s() - request.node.stash[_START].cpu_s


def _tier(item: pytest.Item) -> str | None:
    return next((m for m in TIERS if item.get_closest_marker(m)), None)


def _over_budget(item: pytest.Item, used: float, budget: float) -> str:
    message = (f"used {used:.2f} CPU-s, over the {budget:g} CPU-s budget of an "
               f"unmarked test: make it cheaper (a smaller population, fewer iterations, a "
               f"shorter lock-step plan, a module-scoped fixture for a run several tests "
               f"read) or mark it with its tier ({', '.join(TIERS)}; README, *Testing*).")
    now = thread_times()
    main = threading.main_thread().native_id
    busy = [f"{s.name!r} {now[t].run_s - s.run_s:.2f} CPU-s"
            for t, s in item.stash[_START].threads.items()
            if t != main and t in now and now[t].run_s - s.run_s >= 0.1]
    if busy:
        message += ("\nThreads already running when the test began worked during it (an "
                    "earlier test's thread left running is billed here): " + ", ".join(busy))
    return message


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    """Notes where the whole protocol of the test begins (its module fixtures included),
    for the per-file figure of ``--cpu-report``."""
    item.stash[_PROTOCOL_START] = cpu_s()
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
        used = cpu_s() - item.stash[_START].cpu_s
    else:
        used = item.stash.get(_USED, None)
        if used is None:
            return
        report.user_properties.append(("cpu_s", used))
        if _PROTOCOL_START in item.stash:
            report.user_properties.append(("protocol_cpu_s",
                                           cpu_s() - item.stash[_PROTOCOL_START]))
    budget = item.config.getoption("cpu_budget")
    checked = call.when == "call" or item.stash.get(_CALL_PASSED, False)
    if call.when == "call":
        item.stash[_CALL_PASSED] = report.passed
    if not budget or _tier(item) or used <= budget or not checked or not report.passed:
        return
    item.stash[_CALL_PASSED] = False  # one verdict per test: the call, else the teardown
    loaded = contention(item.stash[_START])
    if loaded > LOADED:
        report.user_properties.append(("cpu_s_loaded", (used, loaded)))
        return
    report.outcome = "failed"
    report.longrepr = _over_budget(item, used, budget)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Collects the figures (under xdist, from the workers' reports) for the summary."""
    for key, value in report.user_properties:
        if key == "cpu_s":
            _CPU_TIMES.append((value, report.nodeid))
        elif key == "protocol_cpu_s":
            path = report.nodeid.split("::")[0]
            _FILE_CPU[path] = _FILE_CPU.get(path, 0.0) + value
        elif key == "cpu_s_loaded":
            _LOADED.append((*value, report.nodeid))


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """The ``--cpu-report`` tables, the tests not judged for load, and the pytest-randomly
    seed (``-q`` hides the header that shows it; a failure in random order needs it)."""
    write = terminalreporter.write_line
    n = config.getoption("cpu_report")
    if n and _CPU_TIMES:
        terminalreporter.write_sep("=", f"{n} highest CPU times (CPU-s, function-scoped part)")
        for used, nodeid in sorted(_CPU_TIMES, reverse=True)[:n]:
            write(f"{used:8.2f}  {nodeid}")
        terminalreporter.write_sep("=", f"{n} highest CPU times by file (CPU-s, its module "
                                        "fixtures included)")
        for path, used in sorted(_FILE_CPU.items(), key=lambda kv: -kv[1])[:n]:
            write(f"{used:8.2f}  {path}")
    if _LOADED:
        terminalreporter.write_sep("-", f"{len(_LOADED)} unmarked tests over the CPU budget "
                                        "on a loaded machine (not failed; check them idle)")
        for used, loaded, nodeid in sorted(_LOADED, reverse=True):
            write(f"{used:8.2f} CPU-s, waited {loaded:.1f}× its run time for a core: {nodeid}")
    seed = getattr(config.option, "randomly_seed", None)
    if seed is not None and config.pluginmanager.hasplugin("randomly"):
        write(f"pytest-randomly: repeat this order with --randomly-seed={seed}")
