"""The seed paper's simulated drilling run: the sub vertical, spun at 20 rad/s about its
own axis, sampled at 20 Hz for 60 s, with a magnet fixed to the collar; then the methods
are compared as in the sweep."""

from __future__ import annotations

import math
from typing import Any

from pydantic import Field

from bench.ports import Axis
from bench.run.procedure import Procedure, RunContext
from procedures.common import SolverParameters, compare_methods, prepare_table

SPIN_ACCEL = 600.0  # deg/s²: 20 rad/s in about 2 s


class DrillingSim(Procedure):
    name = "drilling-sim"
    version = "1.0"
    summary = "the paper's drilling run: 20 rad/s spin, 20 Hz, 60 s, magnet on the collar"
    planned = True

    class Parameters(SolverParameters):
        spin_rad_s: float = Field(20.0, ge=0.1, le=20.9,
                                  description="spin rate of the outer axis, rad/s")
        duration_s: float = Field(60.0, ge=1.0, le=3600.0,
                                  description="recording time at rate, s")

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        methods = params["methods"]
        tt = ctx.turntable
        ctx.prompt("Fix the magnet to the collar of the sub", kind="fix_magnet")
        prepare_table(ctx, inner_deg=0.0)
        rate = math.degrees(params["spin_rad_s"])

        def spin_up() -> None:
            tt.rotate(Axis.OUTER, rate, SPIN_ACCEL)
            tt.wait_at_rate(Axis.OUTER, ctx.timeout(rate / SPIN_ACCEL + 10.0))

        ctx.step(f"spin up to {params['spin_rad_s']:g} rad/s", spin_up, 0.1)
        wanted = int(round(params["duration_s"] * ctx.acquisition.rate_hz))
        attempts = 0

        def record() -> None:
            # a fault stops the table: a retried recording spins up again first, and its
            # samples are kept apart from the partial ones
            nonlocal attempts
            attempts += 1
            if attempts > 1:
                spin_up()
            label = "spin" if attempts == 1 else f"spin (attempt {attempts})"
            with ctx.recording(label):
                ctx.acquisition.wait_samples(label, wanted, ctx.timeout(params["duration_s"]))
            segments[:] = [label]

        segments = ["spin"]
        ctx.step(f"record {params['duration_s']:g} s at rate", record, 0.2)

        def spin_down() -> None:
            tt.stop(Axis.OUTER)
            tt.wait_stopped(Axis.OUTER, ctx.timeout(rate / SPIN_ACCEL + 10.0))

        ctx.step("spin down", spin_down, 0.8)
        ctx.prompt("Take the magnet off the collar", kind="remove_magnet")
        samples = ctx.samples(segments)
        ctx.log(f"{len(samples)} samples at {params['spin_rad_s']:g} rad/s; comparing "
                f"{', '.join(methods)}", 0.85)
        # No encoder heading check here: at 20 rad/s a millisecond of timing is 1.1°, so it
        # would measure the pairing, not the calibration (docs/timing.md).
        ctx.results = compare_methods(ctx, samples, methods, params["seed"],
                                      params["population"], params["iterations"])
