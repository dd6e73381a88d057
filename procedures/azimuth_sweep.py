"""The seed paper's turntable test: the sub turns at 6°/s about the azimuth axis, one
revolution per magnet position, the operator moving the magnet between revolutions; then
PSO, SO, ISO, lm and auto are compared on the data.

The sub stands vertical (tilt 0), so this is a single-axis rotation about its z axis: the
calibrator is expected to say the full model is not identified, and the honest measure is
the heading against the table's encoder.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from bench.run.procedure import Procedure, RunContext
from procedures.common import (
    SolverParameters,
    compare_methods,
    paired_samples,
    prepare_table,
    revolution,
)


class AzimuthSweep(Procedure):
    name = "azimuth-sweep"
    version = "1.0"
    summary = "the paper's 6°/s sweep with a magnet moved between revolutions"
    planned = True

    class Parameters(SolverParameters):
        rate_deg_s: float = Field(6.0, ge=0.1, le=60.0,
                                  description="outer-axis rate during a revolution, deg/s")
        magnet_positions: int = Field(3, ge=1, le=12,
                                      description="revolutions, one per magnet position")

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        methods = params["methods"]
        prepare_table(ctx, inner_deg=0.0)
        n = params["magnet_positions"]
        segments = []
        for i in range(n):
            ctx.prompt(f"Place the magnet at position {i + 1} of {n} near the sub",
                       kind="move_magnet", position=i)
            segment = f"rev {i + 1}"
            segments.append(revolution(ctx, segment, params["rate_deg_s"],
                                       fraction=i / (n + 1)))
        samples = ctx.samples(segments)
        ctx.log(f"{len(samples)} samples in {n} revolutions; comparing {', '.join(methods)}",
                n / (n + 1))
        ctx.prompt("Take the magnet away from the sub", kind="remove_magnet")
        revolutions = [paired_samples(ctx, segment) for segment in segments]
        ctx.results = compare_methods(ctx, samples, methods, params["seed"],
                                      params["population"], params["iterations"], revolutions)
