"""The time left from the plan and the solver's iterations (``ProgressModel``), checked on
the records of real lock-step runs (the plan against what the run then took, in run-clock
seconds) and on hand-made records with a stepped wall clock for solving."""

from __future__ import annotations

import pytest
from conftest import run

from bench.app.console.progress import ProgressModel
from bench.run import records as rec
from bench.run.plan import Plan, PlannedSolve, PlannedStep, move_time
from procedures import get_procedure


def test_move_time_is_trapezoidal_or_triangular() -> None:
    assert move_time(360.0, 30.0, 60.0) == pytest.approx(12.5)  # 12 s cruise + 0.5 s
    assert move_time(-15.0, 30.0, 60.0) == pytest.approx(1.0)  # never reaches 30°/s
    assert move_time(0.0, 30.0, 60.0) == 0.0


@pytest.mark.parametrize("name", ["azimuth-sweep", "drilling-sim", "multi-position",
                                  "verification", "noise-check"])
def test_every_procedure_plans_its_defaults(name: str) -> None:
    procedure = get_procedure(name)
    plan = procedure.plan(procedure.resolve([]), 20)
    assert plan is not None and plan.steps and plan.motion_s > 0
    assert all(s.duration_s >= 0 for s in plan.steps)
    assert 0 < plan.acquisition_fraction <= 1


class Watch:
    """Subscribes after the model: at each step's start, the model's motion left."""

    def __init__(self, model: ProgressModel) -> None:
        self.model, self.records = model, []
        self.left: list[tuple[str, float, float]] = []  # step, t, predicted

    def __call__(self, record: rec.Record) -> None:
        self.records.append(record)
        if isinstance(record, rec.StepStarted):
            self.left.append((record.name, record.t_s,
                              self.model.state.motion_left_s(record.t_s)))


# The plan is the motion; the acquisition's end (the solving's start) follows the last move
# by the frames still in flight: up to 4 periods of the sub's 20 Hz (3 seen).
ACQUISITION_TAIL_S = 4 / 20


@pytest.mark.parametrize(("name", "overrides"), [
    pytest.param("azimuth-sweep", ("magnet_positions=2", "rate_deg_s=60", "methods=lm"),
                 marks=pytest.mark.slow),
    pytest.param("drilling-sim", ("duration_s=3", "methods=lm"), marks=pytest.mark.slow),
    ("noise-check", ("samples=40",)),
])
def test_the_plan_names_the_runs_steps_and_predicts_their_time(bench, store, name: str,
                                                                overrides: tuple) -> None:
    model = ProgressModel()  # lock-step: device and run clock are one
    watch = Watch(model)
    summary = run(bench, store, name, *overrides, subscribers=[model, watch])
    assert summary.status == "finished", summary.outcome
    plan = next(r.plan for r in watch.records if isinstance(r, rec.RunPlanned))
    names = {s.name for s in plan.steps}
    assert {n for n, _, _ in watch.left} - names <= {"home both axes"}
    solving = [r.t_s for r in watch.records if isinstance(r, rec.Progress) and r.method]
    end = solving[0] if solving else watch.records[-1].t_s  # the acquisition's end
    for step, t, predicted in watch.left:  # the lock-step bench does what was planned
        assert predicted == pytest.approx(end - t, abs=ACQUISITION_TAIL_S), step
    assert plan.solves == tuple(PlannedSolve(m) for m in get_procedure(name).resolve(
        list(overrides)).get("methods", ()))


class Wall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def progress(method: str, f: float, overall: float) -> rec.Progress:
    return rec.Progress("R", 50.0, f"solving with {method}", overall, method, f)


def test_solving_time_left_from_iterations_done_and_the_methods_done() -> None:
    wall = Wall()
    model = ProgressModel(speed=2.0, wall=wall)
    plan = Plan((PlannedStep("turn", 20.0),),
                (PlannedSolve("pso", 100), PlannedSolve("so", 100), PlannedSolve("lm")))
    model(rec.RunStarted("R", 0.0, "p", "1", {}, "s", "op", {}, {}, "v"))
    model(rec.RunPlanned("R", 0.0, plan))
    model(rec.StepStarted("R", 0.0, "turn", 1, 0.0))
    # the simulator at ×2: 20 s of its motion take 10 s of the host's clock
    assert model.state.time_left_s(5.0, wall.t) == pytest.approx(5.0)
    assert model.state.shown_fraction(5.0) == pytest.approx(0.5)  # the bar moves on too
    model(progress("pso", 0.0, 0.0))
    assert model.state.time_left_s(20.0, wall.t) is None  # nothing to estimate from yet
    wall.t += 1.0  # screening and the local fit, then the search's first call
    model(progress("pso", 0.1, 0.1 / 3))
    wall.t += 4.0
    model(progress("pso", 0.5, 1 / 6))
    # pso: 0.1 s an iteration, 5 s more; so: 200 units (an iteration costs two) at 0.1 s;
    # lm: nothing to go by, not counted
    assert model.time_left_s(20.0) == pytest.approx(5.0 + 20.0)
    wall.t += 5.0
    model(progress("pso", 1.0, 1 / 3))  # the search's last call
    wall.t += 1.0
    model(progress("pso", 1.0, 1 / 3))  # the method's end
    model(progress("so", 0.0, 1 / 3))
    # pso: its search began at its start (10 % in 1 s), 1 s of checks after it
    wall.t += 1.0
    assert model.time_left_s(20.0) == pytest.approx(20.0 + 1.0)
    wall.t += 1.0
    model(progress("so", 0.25, 5 / 12))
    assert model.time_left_s(20.0) == pytest.approx(0.75 * 20.0 + 1.0)
    assert model.state.step == "solving with so" and model.state.fraction > 1 / 3


@pytest.mark.slow
def test_solver_progress_goes_out_per_method_and_a_stop_ends_the_solve(bench, store) -> None:
    """The sweep's pso sends its iterations as progress records; a stop (STOP ALL) set
    halfway through ends the run there, aborted, instead of after the last method."""
    import threading

    from bench.app.bench_factory import sim_operator
    from bench.app.runner import execute_on

    stop = threading.Event()
    seen: list[rec.Progress] = []

    def halfway(record: rec.Record) -> None:
        if isinstance(record, rec.Progress) and record.method:
            seen.append(record)
            if (record.method_fraction or 0.0) >= 0.5:
                stop.set()

    procedure = get_procedure("azimuth-sweep")
    params = procedure.resolve(["magnet_positions=1", "rate_deg_s=60", "methods=pso,lm",
                                "iterations=200"])
    summary = execute_on(bench, procedure, params, store, bench.config.reference_field(),
                         sim_operator(bench.sim), "test", lambda m, f: None, stop=stop,
                         subscribers=[halfway])
    assert summary.status == "aborted" and "operator abort" in summary.outcome
    assert {r.method for r in seen} == {"pso"} and store.results(summary.run) == []
    fractions = [r.method_fraction for r in seen]
    assert fractions[0] == 0.0 and fractions == sorted(fractions) and fractions[-1] == 0.5
    assert [r.fraction for r in seen] == sorted(r.fraction for r in seen)
