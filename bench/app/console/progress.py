"""The run's progress: one fraction that never goes back, the current step, time left.

Steps and log lines carry the fraction of the whole run; a ``progress`` record's fraction
is of the long step it belongs to (the method comparison: methods done of methods), so it
is placed between the fraction reached before it and the end.

The time left comes from what the run still has to do:

* acquisition: the procedure's plan (``RunPlanned``: each step's planned duration) from the
  current step on: what is left of the current step (its planned duration less the run
  clock's time since it started; a prompt ends it) plus the planned steps after it. The
  plan is in the devices' time; ``speed`` turns it into the run clock's: the simulated
  bench runs ``--speed`` times faster than the host's clock, which is the wall clock, so
  the planned seconds are divided by it; on hardware and in lock-step (host and simulator
  share one clock) it is 1. The time left is then run-clock seconds: wall seconds, but
  simulated seconds in lock-step. The operator's answers and homing are not in the plan.
* solving: the current search's wall time since its first iteration call over the
  fraction of its iterations done since, plus the methods still to come, each estimated
  from the methods done (their searches per iteration, an iteration of ``so`` costing two
  of ``pso`` or ``iso``; the work around a search, screening and the checks, as measured
  on those; lm and auto as those done) or from the current search's rate. Wall time,
  because solving does not move the bench's clock in lock-step.

A run without a plan falls back to the elapsed run-clock time scaled by what is left.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.widgets import ProgressBar, Static

from bench.outcomes import RunStatus
from bench.run import records as rec
from bench.run.plan import Plan, PlannedSolve

WORK = {"pso": 1.0, "iso": 1.0, "so": 2.0}  # objective calls per iteration, per member


@dataclass(frozen=True)
class Finished:
    method: str
    iterations: int | None
    seconds: float  # wall, start to end
    search_s: float | None = None  # of which the population search (first to last call)
    before_s: float = 0.0  # before the search's first call (screening, the local fit)


@dataclass(frozen=True)
class SolveState:
    """The method being solved: its fraction of iterations and the wall times of its
    start, its search's first iteration call and its search's end."""

    method: str
    iterations: int | None
    fraction: float
    started_wall: float
    last_wall: float
    to_come: tuple[PlannedSolve, ...] = ()
    finished: tuple[Finished, ...] = ()
    first_wall: float | None = None  # the first call with iterations done
    first_fraction: float = 0.0
    search_end_wall: float | None = None

    def ended(self) -> Finished:
        search = None
        if self.first_wall is not None and self.search_end_wall is not None and \
                self.first_fraction < 1.0:
            search = (self.search_end_wall - self.first_wall) / (1.0 - self.first_fraction)
        before = 0.0  # the search's iterations before its first call were not overhead
        if self.first_wall is not None:
            before = max(0.0, self.first_wall - self.started_wall
                         - self.first_fraction * (search or 0.0))
        return Finished(self.method, self.iterations, self.last_wall - self.started_wall,
                        search, before)

    def seconds_left(self, wall: float | None) -> float | None:
        """The current method's time left plus the methods' to come (None: no basis)."""
        wall = self.last_wall if wall is None else wall
        done = self.finished
        rate = _per_unit(done)  # wall seconds per iteration × cost
        units = _units(self.method, self.iterations)
        searching = self.first_wall is not None and self.search_end_wall is None
        own = None  # this search's own rate, from its first call to its last
        if self.first_wall is not None and self.fraction > self.first_fraction and units:
            end = self.search_end_wall if self.search_end_wall is not None else self.last_wall
            own = (end - self.first_wall) / ((self.fraction - self.first_fraction) * units)
            rate = own if rate is None else rate
        before, after = _overheads(done)
        if self.search_end_wall is not None or units is None:  # after the search, or lm
            if units is None and self.fraction < 1.0:
                estimate = _estimate(PlannedSolve(self.method), done, rate)
                current = None if estimate is None else \
                    max(0.0, estimate - (wall - self.started_wall))
            else:
                end = self.search_end_wall if self.search_end_wall is not None else wall
                current = max(0.0, after - (wall - end))
        elif searching:
            per = own if own is not None else rate
            current = None if per is None else per * units * (1.0 - self.fraction) + after
            if own is not None:  # count down between the calls
                current = max(0.0, current - (wall - self.last_wall))
        else:  # not searching yet
            current = None if rate is None else \
                max(0.0, before - (wall - self.started_wall)) + rate * units + after
        later = [_estimate(s, done, rate) for s in self.to_come]
        if current is None and all(x is None for x in later):
            return None
        return (current or 0.0) + sum(x for x in later if x is not None)


def _units(method: str, iterations: int | None) -> float | None:
    return iterations * WORK[method] if method in WORK and iterations else None


def _per_unit(finished: tuple[Finished, ...]) -> float | None:
    """Wall seconds per (iteration × cost) of the population searches done."""
    done = [(f.search_s, _units(f.method, f.iterations)) for f in finished
            if f.search_s is not None and _units(f.method, f.iterations)]
    units = sum(u for _, u in done if u)
    return sum(s for s, _ in done if s is not None) / units if units else None


def _overheads(finished: tuple[Finished, ...]) -> tuple[float, float]:
    """Mean wall seconds before and after a population search (0 before one is done)."""
    done = [f for f in finished if f.search_s is not None]
    if not done:
        return 0.0, 0.0
    before = sum(f.before_s for f in done) / len(done)
    after = sum(f.seconds - f.before_s - (f.search_s or 0.0) for f in done) / len(done)
    return before, max(0.0, after)


def _estimate(solve: PlannedSolve, finished: tuple[Finished, ...],
              per_unit: float | None) -> float | None:
    """A method to come: overheads plus its iterations at the searches' rate; a method
    without a search (lm, auto) as those done (a search says nothing about it)."""
    before, after = _overheads(finished)
    units = _units(solve.method, solve.iterations)
    if units:
        return None if per_unit is None else before + per_unit * units + after
    others = [f.seconds for f in finished if f.method not in WORK]
    return sum(others) / len(others) if others else None  # lm's time is its own


@dataclass(frozen=True)
class ProgressState:
    running: bool = False
    fraction: float = 0.0
    step: str = ""
    started_t: float | None = None
    last_t: float | None = None
    ended: str | None = None  # the run's status once it ended
    planned: bool = False  # the run published a plan
    motion_after_s: float = 0.0  # planned run-clock seconds after the current step
    step_planned_s: float = 0.0  # the current step's planned duration
    step_started_t: float | None = None  # None: the current step is done (or not planned)
    solve: SolveState | None = None
    motion_total_s: float = 0.0  # the plan's
    acquisition_fraction: float = 1.0  # the plan's: the run's fraction at its end

    def motion_left_s(self, now: float | None) -> float:
        """Planned motion still to come, in run-clock seconds."""
        left = self.motion_after_s
        if self.step_started_t is not None:
            t = now if now is not None else self.last_t or 0.0
            left += max(0.0, self.step_planned_s - (t - self.step_started_t))
        return left

    def shown_fraction(self, now: float | None) -> float:
        """The fraction, moved on through the planned steps by their planned time (a
        procedure counts a whole revolution as one step)."""
        if not (self.running and self.planned and self.motion_total_s > 0) or \
                self.solve is not None:
            return self.fraction
        done = 1.0 - self.motion_left_s(now) / self.motion_total_s
        return max(self.fraction, min(1.0, self.acquisition_fraction * done))

    def time_left_s(self, now: float | None, wall: float | None = None) -> float | None:
        """Seconds left (see the module's docstring); ``now`` is the run clock's time,
        ``wall`` the wall clock's (``time.monotonic``)."""
        if not self.running:
            return None
        if self.planned:
            motion = self.motion_left_s(now)
            solving = self.solve.seconds_left(wall) if self.solve is not None else None
            if self.solve is not None and solving is None:
                return None  # solving and nothing to estimate it from yet
            return motion + (solving or 0.0)
        if self.started_t is None or self.fraction <= 0.01:
            return None
        elapsed = (now if now is not None else self.last_t or 0.0) - self.started_t
        return max(0.0, elapsed * (1.0 - self.fraction) / self.fraction)


class ProgressModel:
    """A run-record subscriber; the UI reads ``state`` on its tick.

    ``speed``: device seconds per run-clock second (the simulated bench's ``--speed``; 1 on
    hardware and in lock-step); ``wall``: the wall clock, stamped on each solver record as
    it arrives (a test gives its own).
    """

    def __init__(self, speed: float = 1.0,
                 wall: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self.speed, self.wall = speed, wall
        self.state = ProgressState()
        self._base = 0.0  # the run fraction before the current step's inner progress
        self._inner = False
        self._plan = Plan()
        self._at = -1  # index of the current step in the plan
        self._solve_at = -1  # index of the current method in the plan's methods

    def time_left_s(self, now: float | None) -> float | None:
        return self.state.time_left_s(now, self.wall())

    def __call__(self, record: rec.Record) -> None:
        with self._lock:
            self._on(record)

    def _on(self, record: rec.Record) -> None:
        s = self.state
        fraction, step = s.fraction, s.step
        match record:
            case rec.RunStarted():
                self.state = ProgressState(True, 0.0, "starting", record.t_s, record.t_s)
                self._base, self._inner = 0.0, False
                self._plan, self._at, self._solve_at = Plan(), -1, -1
                return
            case rec.RunPlanned(plan=plan):
                plan = replace(plan, steps=tuple(replace(p, duration_s=p.duration_s /
                                                         self.speed) for p in plan.steps))
                self._plan, self._at = plan, -1  # in run-clock seconds from here
                self.state = replace(s, planned=True, motion_after_s=plan.motion_s,
                                     step_started_t=None, motion_total_s=plan.motion_s,
                                     acquisition_fraction=plan.acquisition_fraction)
                return
            case rec.StepStarted(name=name, fraction=f):
                step, self._inner = name, False
                fraction = max(fraction, f) if f is not None else fraction
                s = self._follow_plan(s, name, record.t_s)
            case rec.Prompted(message=message):
                s = replace(s, step_started_t=None)  # a step is done when a prompt comes
                step = f"asked: {message}"
            case rec.LogLine(fraction=f) if f is not None:
                fraction, self._inner = max(fraction, f), False
            case rec.Progress(message=message, fraction=f):
                if not self._inner:
                    self._base, self._inner = fraction, True
                step = message
                if f is not None:
                    fraction = max(fraction, self._base + (1.0 - self._base) * f)
                if record.method is not None:
                    s = self._follow_solve(s, record.method, record.method_fraction or 0.0)
            case rec.RunEnded(status=status):
                self.state = replace(s, running=False, fraction=1.0 if status == RunStatus.FINISHED
                                     else fraction, last_t=record.t_s, ended=status)
                return
            case _:
                return
        self.state = replace(s, running=True, fraction=min(fraction, 1.0), step=step,
                             last_t=record.t_s)

    def _follow_plan(self, s: ProgressState, name: str, t: float) -> ProgressState:
        """The plan's step of this name (the current one again: a retry; else the next
        one of that name); a step the plan does not have (homing) leaves it where it is."""
        steps = self._plan.steps
        if not (0 <= self._at < len(steps) and steps[self._at].name == name):
            found = next((j for j in range(self._at + 1, len(steps))
                          if steps[j].name == name), None)
            if found is None:
                return replace(s, step_started_t=None,
                               motion_after_s=sum(p.duration_s for p in
                                                  steps[self._at + 1:]))
            self._at = found
        return replace(s, step_planned_s=steps[self._at].duration_s, step_started_t=t,
                       motion_after_s=sum(p.duration_s for p in steps[self._at + 1:]),
                       solve=None)

    def _follow_solve(self, s: ProgressState, method: str, f: float) -> ProgressState:
        wall = self.wall()
        solves = self._plan.solves
        cur = s.solve
        if cur is not None and cur.method == method and f >= cur.fraction:
            more: dict = {"fraction": f, "last_wall": wall}
            if f > 0.0 and cur.first_wall is None and f < 1.0:
                more.update(first_wall=wall, first_fraction=f)
            if f >= 1.0 and cur.search_end_wall is None and cur.first_wall is not None:
                more["search_end_wall"] = wall
            return replace(s, step_started_t=None, solve=replace(cur, **more))
        finished = cur.finished if cur is not None else ()
        if cur is not None:  # the previous method ended (its last record was its end)
            finished = (*finished, cur.ended())
        found = next((j for j in range(self._solve_at + 1, len(solves))
                      if solves[j].method == method), None)
        iterations = None
        if found is not None:
            self._solve_at, iterations = found, solves[found].iterations
        to_come = solves[self._solve_at + 1:] if self._solve_at >= 0 else ()
        return replace(s, step_started_t=None, solve=SolveState(
            method, iterations, f, wall, wall, tuple(to_come), finished))


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "--:--"
    seconds = int(round(seconds))
    return f"{seconds // 60:d}:{seconds % 60:02d}"


class ProgressPanel(Horizontal):
    """The bar, the percentage, the time left and the step, on one line (the step cut
    with an ellipsis where the line ends)."""

    DEFAULT_CSS = """
    ProgressPanel { height: 1; width: 1fr; }
    ProgressPanel ProgressBar { width: auto; }
    ProgressPanel ProgressBar Bar { width: 14; }
    ProgressPanel #progress-text { width: 1fr; height: 1; text-wrap: nowrap;
                                   text-overflow: ellipsis; }
    """

    def __init__(self, **kwargs: str) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self._run: float | None = None
        self._shown = 0.0

    def compose(self) -> ComposeResult:
        yield ProgressBar(total=100, show_eta=False, show_percentage=True, id="progress")
        yield Static("", id="progress-text", markup=False)

    def show(self, state: ProgressState, now: float | None, wall: float | None = None
             ) -> None:
        if state.started_t != self._run:  # a new run: the bar may start again
            self._run, self._shown = state.started_t, 0.0
        self._shown = max(self._shown, state.shown_fraction(now))  # it never goes back
        self.query_one(ProgressBar).update(progress=100.0 * self._shown)
        if state.ended:
            text = Text(f" {state.ended} · {state.step}")
        elif state.running:
            left = format_duration(state.time_left_s(now, wall))
            text = Text(f" {left} left · {state.step}")
        else:
            text = Text(" no run")
        text.no_wrap, text.overflow = True, "ellipsis"
        self.query_one("#progress-text", Static).update(text)
