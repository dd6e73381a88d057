"""A run's plan: the acquisition steps a procedure will take, each with its duration, and
the methods it will solve with, from its parameters alone (``Procedure.plan``: the
procedure's own ``run()`` on a dry run, ``bench.run.dry_run``).

The engine publishes it once at the start (``records.RunPlanned``), so a progress display
gives the time left from what the run still has to do rather than from how long it took
so far.  Durations are run-clock seconds: the table's motion profile (accelerate, cruise,
decelerate) and recording at the sensor's rate.  What no parameter says is left out: the
operator's answers, homing (it depends on where the axes powered up), settling and the
links' latency; a display corrects itself as each step starts.  Step names are exactly
those ``RunContext.step`` records, so a display follows the plan step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PlannedStep:
    name: str  # as ``RunContext.step`` records it
    duration_s: float  # run-clock seconds


@dataclass(frozen=True)
class PlannedSolve:
    method: str
    iterations: int | None = None  # the population methods' (pso, so, iso)


@dataclass(frozen=True)
class Plan:
    steps: tuple[PlannedStep, ...] = ()
    solves: tuple[PlannedSolve, ...] = ()
    # the run's fraction (as the procedure's own steps count it) when the steps are done:
    # a display moves its bar through the steps by their planned time up to there
    acquisition_fraction: float = 1.0

    @property
    def motion_s(self) -> float:
        return sum(s.duration_s for s in self.steps)


def move_time(distance_deg: float, rate_deg_s: float, accel_deg_s2: float) -> float:
    """Seconds of a trapezoidal (or, if too short to reach the rate, triangular) move."""
    d = abs(distance_deg)
    if d == 0.0:
        return 0.0
    if d >= rate_deg_s**2 / accel_deg_s2:
        return d / rate_deg_s + rate_deg_s / accel_deg_s2
    return 2.0 * math.sqrt(d / accel_deg_s2)
