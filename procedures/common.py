"""Steps several procedures share: getting the table ready, one revolution, comparing the
calibration methods, and the encoder-referenced heading check."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import Field

from bench.calibration import calibrate
from bench.errors import UserInputError
from bench.ports import Axis
from bench.reference.samples import SampleSet
from bench.reference.survey import heading_vs_encoder_rms  # in the core: reports compute it too
from bench.run.operator import OperatorAbort
from bench.run.plan import PlannedSolve
from bench.run.procedure import SEED_MAX, Parameters, RunContext, choice_list

ALL_METHODS = ("pso", "so", "iso", "lm", "auto")


Methods = choice_list(*ALL_METHODS)


class SolverParameters(Parameters):
    """The parameters of the method comparison, shared by the procedures that solve."""

    methods: Methods = Field(ALL_METHODS, description="methods to compare, comma-separated")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="seed of the population optimisers")
    population: int = Field(20, ge=4, le=500, description="population of pso/so/iso")
    iterations: int = Field(600, ge=1, le=100_000, description="iterations of pso/so/iso")


OUTER_ACCEL = 60.0  # deg/s², gentle for the sub and its cable
POPULATION_METHODS = ("pso", "so", "iso")
# The positioning profile (rate, acceleration) of every move between recordings: the
# table's power-on limits.  Each move commands it: the device keeps RATE_LIMIT and
# ACCEL_LIMIT from the last command, so a move that gave none would run at whatever the
# previous step or run left (a 120°/s revolution at 60°/s², a 1146°/s spin), and the plan
# (which assumes this profile) would be off by the difference.
INNER_POSITIONING = (30.0, 60.0)  # deg/s, deg/s²
OUTER_POSITIONING = (360.0, 720.0)


def prepare_table(ctx: RunContext, inner_deg: float = 0.0) -> None:
    """Enable and home both axes, then set the tilt."""
    tt = ctx.turntable
    ctx.step("enable the turntable", lambda: tt.enable(None))
    if not tt.status().all_homed:
        ctx.step("home both axes", lambda: tt.home(None, timeout_s=ctx.timeout(120)))
    set_tilt(ctx, inner_deg)


def set_tilt(ctx: RunContext, inner_deg: float) -> None:
    tt = ctx.turntable

    def tilt() -> None:
        tt.move_to(Axis.INNER, inner_deg, *INNER_POSITIONING)
        tt.wait_in_position(Axis.INNER, ctx.timeout(abs(inner_deg) / 20.0 + 10.0))

    ctx.step(tilt_step(inner_deg), tilt)


def move_outer(ctx: RunContext, angle_deg: float, timeout_s: float = 30.0) -> None:
    """The outer axis to ``angle_deg`` the shortest way, at the positioning profile."""
    ctx.turntable.move_to(Axis.OUTER, angle_deg, *OUTER_POSITIONING)
    ctx.turntable.wait_in_position(Axis.OUTER, ctx.timeout(timeout_s))


def tilt_step(inner_deg: float) -> str:
    return f"tilt to {inner_deg:g}°"


def to_start_step(segment: str) -> str:
    return f"{segment}: outer axis to 0°"


def revolution_step(segment: str, rate_deg_s: float) -> str:
    return f"{segment}: one revolution at {rate_deg_s:g}°/s"


def revolution(ctx: RunContext, segment: str, rate_deg_s: float,
               fraction: float | None = None) -> str:
    """One full turn of the outer axis at ``rate_deg_s``, recorded as ``segment``.

    A retried turn is recorded as ``segment (attempt N)`` so that the partial turn before
    the fault stays apart; returns the label of the turn that completed.
    """
    tt = ctx.turntable
    attempts = 0

    def turn() -> str:
        nonlocal attempts
        attempts += 1
        label = segment if attempts == 1 else f"{segment} (attempt {attempts})"
        with ctx.recording(label):
            tt.move_by(Axis.OUTER, 360.0, rate_deg_s, OUTER_ACCEL)
            tt.wait_in_position(Axis.OUTER, ctx.timeout(360.0 / rate_deg_s + 20.0))
        return label

    ctx.step(to_start_step(segment), lambda: move_outer(ctx, 0.0), fraction)
    return ctx.step(revolution_step(segment, rate_deg_s), turn, fraction)


def compare_methods(ctx: RunContext, samples: SampleSet, methods: Sequence[str],
                    seed: int, population: int, iterations: int,
                    revolutions: Sequence[SampleSet] = ()) -> dict[str, Any]:
    """Every method on the same samples; each result stored with the run.

    ``revolutions`` (turns about the sensor z axis) get the encoder-referenced heading
    check, each with its own reference direction (a magnet moved between turns shifts it).
    Each method's iterations go out as progress records; a stop (STOP ALL) ends the
    comparison at the next one instead of after the last method.
    """
    ctx.solving([PlannedSolve(m, iterations if m in POPULATION_METHODS else None)
                 for m in methods])
    ref = ctx.reference
    summary: dict[str, Any] = {}
    n = max(len(methods), 1)
    for i, method in enumerate(methods):
        def iterated(done: int, total: int, i: int = i, method: str = method) -> None:
            if ctx.stop.is_set():
                raise OperatorAbort("stopped by the operator")
            ctx.progress(f"solving with {method}: iteration {done} of {total}",
                         (i + done / total) / n, method=method, method_fraction=done / total)

        if ctx.stop.is_set():
            raise OperatorAbort("stopped by the operator")
        ctx.progress(f"solving with {method}", i / n, method=method, method_fraction=0.0)
        try:
            result = calibrate(samples, method, field_uT=ref.total_uT, dip_deg=ref.dip_deg,
                               seed=seed, population=population, iterations=iterations,
                               progress=iterated)
        except UserInputError as exc:  # one method failing must not end the comparison
            summary[method] = {"error": str(exc)}
            ctx.log(f"{method}: no solution: {exc}", kind="warning")
            continue
        finally:
            if not ctx.stop.is_set():
                ctx.progress(f"{method} done", (i + 1) / n, method=method, method_fraction=1.0)
        ctx.record_result(result)
        row = {"field_error_rms_uT": result.metrics["field_error_rms_uT"],
               "identifiable": result.observability.identifiable, "model": result.model,
               "runtime_s": result.runtime_s}
        if revolutions:
            row["heading_vs_encoder_rms_deg"] = heading_vs_encoder_rms(revolutions, result.K,
                                                                       result.b)
        summary[method] = row
        ctx.log(f"{method}: field rms {row['field_error_rms_uT']:.3f} µT, "
                f"{'identified' if row['identifiable'] else 'not identifiable'}"
                + (f", heading vs encoder {row['heading_vs_encoder_rms_deg']:.3f}° rms"
                   if "heading_vs_encoder_rms_deg" in row else ""))
    return summary


def paired_samples(ctx: RunContext, segment: str) -> SampleSet:
    """A segment's samples that have their table angles (a sample the encoder polls did
    not bracket, e.g. while the table link hiccuped, is stored without them)."""
    rows = [r for r in ctx.sample_records([segment])
            if r.outer_deg is not None and r.inner_deg is not None]
    a = np.array([(r.device_time_s, *r.g_ms2, *r.m_uT, r.outer_deg, r.inner_deg)
                  for r in rows], float).reshape(-1, 9)
    return SampleSet(a[:, 0], a[:, 1:4], a[:, 4:7], outer_deg=a[:, 7], inner_deg=a[:, 8])
