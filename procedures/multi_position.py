"""Full-attitude calibration on both turntable axes: a plan of tilts, each with one
azimuth revolution, and re-clamping at other roll angles (the operator is asked).  The
coverage of the field directions is checked before solving, and ``auto`` gives the lab's
result (the other methods are stored beside it for comparison when asked for).
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from bench.calibration.observability import rotation_axis
from bench.reference.coverage import (  # in the core: reports use it
    SECTIONS,
    field_direction_coverage,
)
from bench.run.procedure import FITTED_SEGMENTS, Procedure, RunContext, number_list
from procedures.common import (
    Methods,
    SolverParameters,
    compare_methods,
    prepare_table,
    revolution,
    set_tilt,
)


class CoverageError(Exception):
    """The plan did not turn the sub through enough field directions."""


class MultiPosition(Procedure):
    name = "multi-position"
    version = "1.0"
    summary = "full-attitude calibration: tilts × azimuth revolutions × roll re-clamps"
    planned = True

    class Parameters(SolverParameters):
        tilts_deg: number_list(-180, 180) = Field(  # type: ignore[valid-type]
            (0.0, 45.0, 90.0, 135.0, 180.0), description="tilts at roll 0, deg")
        reclamp_rolls_deg: number_list(-180, 180, min_length=0) = Field(  # type: ignore[valid-type]
            (90.0,), description="further clamp rolls (each asks the operator), deg")
        reclamp_tilts_deg: number_list(-180, 180) = Field(  # type: ignore[valid-type]
            (45.0, 90.0, 135.0), description="tilts after each re-clamp, deg")
        rate_deg_s: float = Field(30.0, ge=0.1, le=120.0,
                                  description="outer-axis rate during a revolution, deg/s")
        min_coverage: float = Field(0.25, ge=0.0, le=1.0,
                                    description="fraction of sphere sections the field must "
                                                "visit")
        methods: Methods = Field(("auto",), description="methods to compare, comma-separated "
                                                         "(auto, the lab's result, always runs)")

    @staticmethod
    def _methods(params: dict[str, Any]) -> tuple[str, ...]:
        methods = tuple(params["methods"])
        return methods if "auto" in methods else (*methods, "auto")

    @staticmethod
    def _attitudes(params: dict[str, Any]) -> list[tuple[float, float]]:
        """(roll, tilt) of each revolution, in order."""
        plan = [(0.0, tilt) for tilt in params["tilts_deg"]]
        for roll in params["reclamp_rolls_deg"]:
            plan += [(roll, tilt) for tilt in params["reclamp_tilts_deg"]]
        return plan

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        methods = self._methods(params)
        plan = self._attitudes(params)
        ctx.prompt("Clamp the sub at roll 0°", kind="reclamp", roll_deg=0.0)
        prepare_table(ctx, inner_deg=plan[0][1] if plan else 0.0)
        roll_now = 0.0
        segments = []
        for i, (roll, tilt) in enumerate(plan):
            if roll != roll_now:
                set_tilt(ctx, 0.0)
                ctx.prompt(f"Re-clamp the sub at roll {roll:g}°", kind="reclamp",
                           roll_deg=roll)
                roll_now = roll
            set_tilt(ctx, tilt)
            segment = f"roll {roll:g} tilt {tilt:g}"
            segments.append(revolution(ctx, segment, params["rate_deg_s"],
                                       fraction=i / (len(plan) + 1)))
        set_tilt(ctx, 0.0)
        ctx.prompt("Clamp the sub back at roll 0°", kind="reclamp", roll_deg=0.0)
        samples = ctx.samples(segments)
        coverage = field_direction_coverage(samples)
        planar = rotation_axis(samples.m, samples.g) is not None
        ctx.log(f"coverage: the field visited {100 * coverage:.0f} % of {SECTIONS} sphere "
                f"sections ({len(samples)} samples)", len(plan) / (len(plan) + 1),
                data={FITTED_SEGMENTS: list(segments), "coverage": coverage})
        if coverage < params["min_coverage"] or planar:
            raise CoverageError(
                f"coverage {100 * coverage:.0f} % is below {100 * params['min_coverage']:.0f} %"
                + (" and the data rotate about one axis" if planar else "")
                + "; add tilts or re-clamps to the plan")
        ctx.results = compare_methods(ctx, samples, methods, params["seed"],
                                      params["population"], params["iterations"])
        ctx.results["coverage"] = coverage
        auto = ctx.results["auto"]
        if "error" in auto:
            raise CoverageError(f"auto found no solution: {auto['error']}")
        if not auto["identifiable"]:
            raise CoverageError("the data do not identify all 12 parameters; see the "
                                "observability notes of the auto result")
