"""Ctrl-C (and SIGTERM where the app catches it) during a run asks the run to stop instead
of raising wherever it lands (inside the lock-step clock's bookkeeping, a driver's Modbus
transaction): the table is stopped, the run ends through its abort path and is recorded
aborted, and the interrupt is raised once the run is recorded (the CLI's exit 130 / 143).

The signal is raised at a point of the run's own record stream (``when_recorded``: the
acquisition's thread; or a record the run's thread emits), so it falls at the same instant
of the run on any machine.  The subprocess test in ``test_run_cli`` sends a real one."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator

import pytest
from conftest import run, when_recorded
from helpers.table_at_rest import AtTheEnd

from bench.app.bench_factory import BenchHandles
from bench.app.cli import _raise_terminated
from bench.errors import Terminated
from bench.run import records as rec
from bench.store import Store

SWEEP = ("magnet_positions=1", "methods=lm", "rate_deg_s=6")  # one 60 s revolution
MID_TURN = 40  # samples of "rev 1": 2 s into the turn, the table at full rate
# samples of the whole turn (60 s at 20 Hz): the stopper thread, woken by the signal, stops
# the table within an instant or two of the lock-step clock (41 samples kept); the bound
# leaves it the rest of the minute, however late the machine's load lets it run
FULL_TURN = 1200


@pytest.fixture
def sigterm_caught() -> Iterator[None]:
    """SIGTERM as the CLI takes it (``magbench`` raises ``Terminated`` for it)."""
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    yield
    signal.signal(signal.SIGTERM, previous)


def interrupted_sweep(bench: BenchHandles, store: Store, raise_it: rec.Subscriber,
                      expected: type[BaseException]) -> tuple[rec.RunEnded, bool]:
    """A one-turn sweep with the signal raised by ``raise_it``; the run's end record and
    whether the simulated table moved at it."""
    end = AtTheEnd(bench)
    with pytest.raises(expected):
        run(bench, store, "azimuth-sweep", *SWEEP, subscribers=[raise_it, end])
    assert end.ended is not None and end.moving is not None
    return end.ended, end.moving


def the_clock_still_runs(bench: BenchHandles, store: Store) -> None:
    """The next run on the same bench (the same lock-step clock) takes its samples."""
    summary = run(bench, store, "noise-check", "samples=10")
    assert summary.status == "finished", summary.outcome
    assert len(store.samples(summary.run, segments=["at rest"])) >= 10


@pytest.mark.parametrize("signum, expected, words", [
    (signal.SIGINT, KeyboardInterrupt, "interrupted by Ctrl-C"),
    (signal.SIGTERM, Terminated, "terminated (SIGTERM)")])
def test_a_signal_mid_turn_stops_the_table_and_records_the_run_aborted(
        bench, store, sigterm_caught, signum, expected, words) -> None:
    raise_it = when_recorded("rev 1", MID_TURN, lambda: signal.raise_signal(signum))
    ended, moving = interrupted_sweep(bench, store, raise_it, expected)
    assert (ended.status, ended.outcome) == ("aborted", words)
    assert ended.stop_confirmed and moving is False  # at rest when recorded ended
    stored = store.list_runs(1)[0]
    assert (stored.status, stored.outcome) == ("aborted", words)
    kept = len(store.sample_rows(stored.ref, ["rev 1"]))
    assert MID_TURN <= kept < FULL_TURN  # kept, and the turn cut short by the stop
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    assert signal.getsignal(signal.SIGTERM) is _raise_terminated
    the_clock_still_runs(bench, store)


def on_the_run_thread(step: str, action: Callable[[], object]) -> rec.Subscriber:
    """A subscriber that runs ``action`` as the run's own thread starts ``step``."""
    def on_record(record: rec.Record) -> None:
        if isinstance(record, rec.StepStarted) and record.name == step:
            action()
    return on_record


def test_ctrl_c_does_not_raise_where_it_lands(bench, store) -> None:
    """Raised in the run's own thread, amid other code (here: a subscriber's), a Ctrl-C
    lets that code run on; the run stops at its next step."""
    reached: list[str] = []

    def ctrl_c_then_go_on() -> None:
        signal.raise_signal(signal.SIGINT)  # the handler runs here, in this thread
        reached.append("the code after the Ctrl-C")

    raise_it = on_the_run_thread("rev 1: outer axis to 0°", ctrl_c_then_go_on)
    ended, moving = interrupted_sweep(bench, store, raise_it, KeyboardInterrupt)
    assert reached == ["the code after the Ctrl-C"]
    assert (ended.status, ended.outcome) == ("aborted", "interrupted by Ctrl-C")
    assert ended.stop_confirmed and moving is False
    the_clock_still_runs(bench, store)
