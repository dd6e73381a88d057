"""However a run ends, the table is at rest when the run is recorded ended: the engine stops
it and waits on the device's own state (bounded, on the run's clock); a lost link cannot be
waited on, and the record says so (``test_engine``'s dead link: "stop not confirmed").  On
the lock-step bench the moment of ``RunEnded`` is exact, so "at rest then" is a
deterministic check, read from the simulator itself."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from conftest import when_recorded
from helpers.table_at_rest import AtTheEnd

from bench.app.bench_factory import BenchHandles, sim_operator
from bench.app.runner import execute_on
from bench.ports import Axis
from bench.run.engine import RunSummary
from bench.run.procedure import Procedure, RunContext
from bench.store import Store
from procedures import get_procedure
from procedures.common import prepare_table

# one revolution at 60°/s and 60°/s²: a stop takes a second to bring the table to rest
SWEEP = ("magnet_positions=1", "methods=lm", "rate_deg_s=60")
MID_TURN = 40  # samples of "rev 1" (2 s at 20 Hz): the table turns at full rate


def sweep(bench: BenchHandles, store: Store, action: Callable[[threading.Event], object]
          ) -> tuple[RunSummary, AtTheEnd]:
    """One revolution with ``action(stop)`` run mid-turn, on the run's own record stream."""
    procedure = get_procedure("azimuth-sweep")
    stop = threading.Event()
    end = AtTheEnd(bench)
    summary = execute_on(bench, procedure, procedure.resolve(list(SWEEP)), store,
                         bench.config.reference_field(), sim_operator(bench.sim), "test",
                         lambda m, f: None, stop=stop,
                         subscribers=[when_recorded("rev 1", MID_TURN, lambda: action(stop)),
                                      end])
    return summary, end


def stop_all(bench: BenchHandles) -> Callable[[threading.Event], None]:
    """The console's STOP ALL: the table stopped from another thread, then the run told."""
    def act(stop: threading.Event) -> None:
        bench.turntable.stop_all()
        stop.set()
    return act


def test_an_aborted_run_ends_with_the_table_at_rest(bench, store):
    summary, end = sweep(bench, store, stop_all(bench))
    assert summary.status == "aborted", summary.outcome
    assert end.ended is not None and end.ended.stop_confirmed
    assert end.moving is False  # read from the simulator at the RunEnded record
    assert "stop not confirmed" not in store.get_run(summary.run.uid).outcome


class SpinThenFail(Procedure):
    """A procedure with a bug: it raises while the table spins at 300°/s."""

    name = "spin-then-fail"
    version = "test"
    summary = "fails mid-spin"

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        prepare_table(ctx)

        def spin() -> None:
            ctx.turntable.rotate(Axis.OUTER, 300.0, 600.0)  # 0.5 s to rest after a stop
            ctx.turntable.wait_at_rate(Axis.OUTER, ctx.timeout(1.0))

        ctx.step("spin", spin)
        raise RuntimeError("a bug mid-spin")


def test_a_failed_run_ends_with_the_table_at_rest(bench, store):
    end = AtTheEnd(bench)
    summary = execute_on(bench, SpinThenFail(), {}, store, bench.config.reference_field(),
                         sim_operator(bench.sim), "test", lambda m, f: None,
                         subscribers=[end])
    assert summary.status == "failed" and "a bug mid-spin" in summary.outcome
    assert end.ended is not None and end.ended.stop_confirmed
    assert end.moving is False
