"""A run never depends on the rates the previous run left on the table: every move states
the rate and acceleration it needs (the device keeps ``RATE_LIMIT`` / ``ACCEL_LIMIT`` from
the last command, so a move that gives none inherits them).  On the lock-step bench the
durations are simulated seconds, the same on any machine."""

from __future__ import annotations

import pytest
from conftest import run

from bench.run import records as rec
from bench.run.plan import Plan

# verification stations: a tilt and two outer moves (180°, then back to 0°)
VERIFY = ("calibration=none", "tilts_deg=30", "azimuths_deg=180,0", "samples_per_station=1")
# one revolution at 120°/s and 60°/s² (the RATE_LIMIT and ACCEL_LIMIT it leaves behind);
# its outcome (one tilt covers too little of the sphere) is beside the point
SLOW_TURN = ("tilts_deg=0", "reclamp_rolls_deg=", "rate_deg_s=120", "methods=auto")
# a move ends at a poll of the table (20 ms): it takes its planned time to within that,
# whatever the bench did before
PER_STEP_S = 0.05
# a recording step waits for its samples to be taken (at 20 Hz, up to one sample period
# after the step starts), handed on (the acquisition's 50 ms tick) and paired (the next
# 20 ms encoder poll): it ends up to that long after its planned time, never before
RECORD_LAG_S = 0.05 + 0.05 + 0.02

def step_times(bench, store, name: str, *overrides: str
               ) -> tuple[list[tuple[str, float]], Plan]:
    """Each step's simulated seconds (to the next step or the run's end), in order (homing
    left out: it is not planned), and the run's plan."""
    seen: list[rec.Record] = []
    run(bench, store, name, *overrides, subscribers=[seen.append])
    marks = [r for r in seen if isinstance(r, rec.StepStarted | rec.RunEnded)]
    steps = [(a.name, b.t_s - a.t_s) for a, b in zip(marks, marks[1:], strict=False)
             if isinstance(a, rec.StepStarted) and a.name != "home both axes"]
    [plan] = [r.plan for r in seen if isinstance(r, rec.RunPlanned)]
    return steps, plan


@pytest.mark.slow
def test_verification_moves_take_as_long_after_a_multi_position_run_as_on_a_fresh_bench(
        bench, store) -> None:
    fresh, plan = step_times(bench, store, "verification", *VERIFY)
    run(bench, store, "multi-position", *SLOW_TURN)
    after, _ = step_times(bench, store, "verification", *VERIFY)
    planned = [(s.name, s.duration_s) for s in plan.steps]
    assert [n for n, _ in fresh] == [n for n, _ in after] == [n for n, _ in planned]
    for (name, t_fresh), (_, t_after), (_, t_plan) in zip(fresh, after, planned, strict=True):
        if "record" in name:  # the sample grid's phase decides it: only the plan's bound
            for t in (t_fresh, t_after):
                assert t_plan - 1e-9 <= t <= t_plan + RECORD_LAG_S, name
            continue
        assert t_after == pytest.approx(t_fresh, abs=PER_STEP_S), name
        assert t_after == pytest.approx(t_plan, abs=PER_STEP_S), name  # as planned, too
