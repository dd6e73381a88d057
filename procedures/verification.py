"""Verification pass: stations at known tilts and azimuths after calibration.  At each
station the table stands still, the sub is averaged, and inclination, azimuth, total field
and dip computed with the calibration are compared with the encoders and the reference
field; each is stored as a measurement with its limit and verdict.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from pydantic import Field

from bench.calibration.params import apply
from bench.outcomes import Verdict, overall
from bench.reference.stations import CHECKS, station_errors, station_name
from bench.run import procedure
from bench.run.plan import Plan
from bench.run.procedure import (
    AppliedCalibration,
    Procedure,
    RunContext,
    RunLookup,
    number_list,
)
from procedures.common import Planner, move_outer, prepare_table, set_tilt

AS_FOUND = "none"  # measure with no calibration applied (a certificate's "as found")
CALIBRATION_PATTERN = r"^(|none|[0-9]{1,18}|R-[0-9]{8}-[0-9]{4,})$"


class Verification(Procedure):
    name = "verification"
    version = "1.0"
    summary = "stations at known attitudes checked against the encoders and the reference"

    class Parameters(procedure.Parameters):
        calibration: str = Field(
            "", pattern=CALIBRATION_PATTERN,
            description="the run whose auto result to apply (id or uid R-YYYYMMDD-NNNN), "
                        "'none' to measure as found; default: the latest finished "
                        "multi-position run of the sub on the bench")
        tilts_deg: number_list(-180, 180) = Field(  # type: ignore[valid-type]
            (30.0, 60.0, 90.0), description="station tilts (inclinations), deg")
        azimuths_deg: number_list(0, 360) = Field(  # type: ignore[valid-type]
            (0.0, 90.0, 180.0, 270.0), description="station outer angles, deg")
        samples_per_station: int = Field(20, ge=1, le=10_000,
                                         description="samples averaged at each station")

    def preflight(self, lookup: RunLookup, params: dict[str, Any]) -> None:
        if params["calibration"] != AS_FOUND:
            lookup.find_calibration(sensor=lookup.sensor_serial,
                                    run=params["calibration"] or None)

    def plan(self, params: dict[str, Any], rate_hz: float) -> Plan:
        p = Planner()
        p.prepare(params["tilts_deg"][0])
        n = params["samples_per_station"]
        for tilt, azimuth in itertools.product(params["tilts_deg"], params["azimuths_deg"]):
            name = station_name(tilt, azimuth)
            p.tilt(tilt)
            p.outer_to(f"station {name}: outer to {azimuth:g}°", azimuth)
            p.add(f"station {name}: record {n} samples", n / rate_hz)
        p.tilt(0.0)
        return p.plan()

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        if params["calibration"] == AS_FOUND:
            applied = AppliedCalibration.as_found()
            ctx.log("measuring as found: no calibration applied (K = I, b = 0)")
        else:
            cal = ctx.find_calibration(sensor=ctx.sensor_serial,
                                       run=params["calibration"] or None)
            applied = AppliedCalibration.of(cal)
            ctx.log(f"verifying the auto calibration of run {cal.run} "
                    f"(sub {cal.sensor_serial})")
        ctx.apply_calibration(applied)
        source, K, b = applied.run, np.asarray(applied.K), np.asarray(applied.b)
        tol = ctx.config.tolerances
        ref = ctx.reference
        bearing = ctx.config.turntable.outer_zero_bearing_deg
        ctx.prompt("Clamp the sub at roll 0°", kind="reclamp", roll_deg=0.0)
        prepare_table(ctx, inner_deg=params["tilts_deg"][0])
        stations = list(itertools.product(params["tilts_deg"], params["azimuths_deg"]))
        verdicts = []
        n = params["samples_per_station"]
        for i, (tilt, azimuth) in enumerate(stations):
            name = station_name(tilt, azimuth)
            set_tilt(ctx, tilt)

            ctx.step(f"station {name}: outer to {azimuth:g}°",
                     lambda azimuth=azimuth: move_outer(ctx, azimuth, 40.0), i / len(stations))

            def hold(name: str = name) -> None:
                with ctx.recording(f"station {name}"):
                    ctx.acquisition.wait_samples(f"station {name}", n,
                                                 ctx.timeout(n / ctx.acquisition.rate_hz))

            ctx.step(f"station {name}: record {n} samples", hold)
            data = ctx.samples([f"station {name}"])
            g = data.g.mean(axis=0)
            B = apply(K, b, data.m.mean(axis=0)[None])[0]
            errors = station_errors(g, B, tilt, azimuth, ref.total_uT, ref.dip_deg,
                                    ref.declination_deg, bearing)
            checks = [(c.name, getattr(errors, c.attribute), c.unit, getattr(tol, c.attribute))
                      for c in CHECKS]
            for label, value, unit, limit in checks:
                verdicts.append(ctx.measure(label, value, unit, -limit, limit, station=name))
            ctx.log(f"station {name}: " + ", ".join(
                f"{label} {float(value):+.3f} {unit}" for label, value, unit, _ in checks))
        set_tilt(ctx, 0.0)
        failed = verdicts.count(Verdict.FAIL)
        verdict = overall(verdicts)
        ctx.results = {"verdict": verdict, "stations": len(stations),
                       "checks": len(verdicts), "failed": failed, "calibration_run": source}
        ctx.log(f"verification {verdict.upper()}: {len(verdicts) - failed} of "
                f"{len(verdicts)} checks within limits", 1.0)
