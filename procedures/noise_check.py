"""A quick self-check before a calibration: with the table standing still, the sensor's
reading noise per axis must lie below its limit.  A noisy magnetometer (a loose cable, a
motor drive nearby) would put its noise into every later result; this names it first.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from bench.run import procedure
from bench.run.procedure import Procedure, RunContext
from procedures.common import prepare_table


class NoiseCheck(Procedure):
    name = "noise-check"
    version = "1.0"
    summary = "the sensor's reading noise with the table at rest, per axis, against a limit"
    planned = True

    class Parameters(procedure.Parameters):
        samples: int = Field(100, ge=10, le=100_000, description="samples recorded at rest")
        limit_uT: float = Field(0.2, ge=0.001, le=100.0,
                                description="largest allowed standard deviation per "
                                            "magnetometer axis, µT")

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        prepare_table(ctx, inner_deg=0.0)
        n = params["samples"]

        def record() -> None:
            with ctx.recording("at rest"):
                ctx.acquisition.wait_samples("at rest", n,
                                             ctx.timeout(n / ctx.acquisition.rate_hz))

        ctx.step(f"record {n} samples at rest", record, 0.5)
        data = ctx.samples(["at rest"])
        noise = np.std(data.m, axis=0, ddof=1)
        for axis, value in zip("xyz", noise, strict=True):
            ctx.measure(f"magnetometer noise {axis}", float(value), "µT", 0.0,
                        params["limit_uT"])
        ctx.results = {"noise_uT": noise.tolist(), "samples": len(data)}
        ctx.log("magnetometer noise " + ", ".join(f"{a} {v:.3f} µT"
                                                 for a, v in zip("xyz", noise, strict=True)),
                1.0)
