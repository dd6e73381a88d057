"""A procedure's plan is its own ``run()`` on a dry-run context (``bench.run.dry_run``): the
steps it names are the steps a lock-step run records, in order (homing aside: it is not
planned), the methods the ones it solves with, and the fraction it reports when its
acquisition ends the plan's ``acquisition_fraction``."""

from __future__ import annotations

import pytest
from conftest import run

from bench.ports import Axis
from bench.run import records as rec
from bench.run.dry_run import DryRun, DryTurntable, plan_of
from bench.run.plan import PlannedSolve, PlannedStep, move_time
from bench.run.procedure import Procedure, RunContext
from procedures import get_procedure


def recorded(records: list[rec.Record]) -> tuple[list[str], tuple[PlannedSolve, ...], float]:
    """The steps a run took (homing aside), the methods it solved with (population
    methods with their iterations) and its fraction when it began solving (1 if never)."""
    steps = [r.name for r in records if isinstance(r, rec.StepStarted)
             and r.name != "home both axes"]
    started = next(r for r in records if isinstance(r, rec.RunStarted))
    methods = list(dict.fromkeys(r.method for r in records
                                 if isinstance(r, rec.Progress) and r.method))
    iterations = started.parameters.get("iterations")
    solves = tuple(PlannedSolve(m, iterations if m in ("pso", "so", "iso") else None)
                   for m in methods)
    fraction = 0.0
    for r in records:
        if isinstance(r, rec.Progress) and r.method:
            return steps, solves, fraction
        if isinstance(r, rec.StepStarted | rec.LogLine) and r.fraction is not None:
            fraction = max(fraction, r.fraction)
    return steps, solves, 1.0


@pytest.mark.parametrize(("name", "overrides"), [
    ("noise-check", ("samples=40",)),
    ("verification", ("calibration=none", "tilts_deg=30", "azimuths_deg=180,0",
                      "samples_per_station=1")),
    pytest.param("azimuth-sweep", ("magnet_positions=2", "rate_deg_s=60", "methods=lm,pso",
                                   "iterations=5"), marks=pytest.mark.slow),
    pytest.param("drilling-sim", ("duration_s=2", "methods=lm"), marks=pytest.mark.slow),
    pytest.param("multi-position", ("tilts_deg=0,90", "reclamp_rolls_deg=90",
                                    "reclamp_tilts_deg=45", "rate_deg_s=120"),
                 marks=pytest.mark.slow),
])
def test_the_plan_is_the_steps_a_lockstep_run_records(bench, store, name: str,
                                                      overrides: tuple) -> None:
    seen: list[rec.Record] = []
    summary = run(bench, store, name, *overrides, subscribers=[seen.append])
    assert summary.status == "finished", summary.outcome
    [plan] = [r.plan for r in seen if isinstance(r, rec.RunPlanned)]
    steps, solves, fraction = recorded(seen)
    assert [s.name for s in plan.steps] == steps
    assert plan.solves == solves
    assert plan.acquisition_fraction == pytest.approx(fraction)


def test_the_sub_s_own_output_is_switched_on_in_a_step_of_its_own() -> None:
    procedure = get_procedure("verification")
    plan = procedure.plan(procedure.resolve(["source=tool"]), 20)
    assert plan is not None
    assert plan.steps[0] == PlannedStep("switch the sub to its corrected output", 0.0)
    bench = procedure.plan(procedure.resolve([]), 20)
    assert bench is not None and plan.steps[1:] == bench.steps


def test_moves_are_timed_from_where_the_last_ended_and_the_outer_goes_the_short_way(
        ) -> None:
    spent: list[float] = []
    table = DryTurntable(spent.append)
    table.move_to(Axis.OUTER, 350.0, 360.0, 720.0)  # -10°, not +350°
    table.move_by(Axis.OUTER, 360.0, 30.0, 60.0)
    table.move_to(Axis.OUTER, 20.0, 360.0, 720.0)  # +30° from 350°
    table.move_to(Axis.INNER, 90.0, 30.0, 60.0)
    table.move_to(Axis.INNER, -90.0, 30.0, 60.0)  # the tilt has no short way round
    table.rotate(Axis.OUTER, 600.0, 300.0)
    table.stop(Axis.OUTER)
    assert spent == [move_time(10.0, 360.0, 720.0), move_time(360.0, 30.0, 60.0),
                     move_time(30.0, 360.0, 720.0), move_time(90.0, 30.0, 60.0),
                     move_time(180.0, 30.0, 60.0), 2.0, 2.0]
    assert table.status().all_homed and not table.status().moving


class Unplanned(Procedure):
    name, version, summary = "unplanned", "1", "moves outside a step"

    def run(self, ctx: RunContext, params: dict) -> None:
        ctx.turntable.move_to(Axis.INNER, 10.0, 30.0, 60.0)


def test_a_procedure_is_dry_run_only_when_it_says_it_can_be() -> None:
    assert Unplanned().plan({}, 20) is None  # planned = False: no plan, as before
    with pytest.raises(ValueError, match="outside a step"):
        plan_of(Unplanned().run, {}, 20)


def test_a_dry_run_ends_where_the_run_starts_solving() -> None:
    ctx = DryRun({}, 20)
    ctx.step("turn", lambda: ctx.turntable.move_by(Axis.OUTER, 360.0, 30.0, 60.0), 0.25)
    ctx.log("done turning", 0.5)
    with pytest.raises(BaseException) as raised:
        ctx.solving([PlannedSolve("lm")])
    assert not isinstance(raised.value, Exception)  # no procedure's handler takes it
    assert ctx.plan().steps == (PlannedStep("turn", 12.5),)
    assert ctx.plan().solves == (PlannedSolve("lm"),)
    assert ctx.plan().acquisition_fraction == 0.5
