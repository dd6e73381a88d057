"""Verification pass: stations at known tilts and azimuths after calibration.  At each
station the table stands still, the sub is averaged, and inclination, azimuth, total field
and dip computed with the calibration are compared with the encoders and the reference
field; each is stored as a measurement with its limit and verdict.

``source=bench`` (the default) applies a calibration run's K, b to the sub's raw readings;
``source=tool`` checks the sub's own corrected output instead: the sub is switched to it for
the stations (and back to raw however the run ends), and the run records the calibration
it verified as the one in the sub's active block (refused when it holds none that is valid).
"""

from __future__ import annotations

import contextlib
import itertools
from typing import Any, Literal

import numpy as np
from pydantic import Field

from bench.calibration.params import apply
from bench.config import RUN_UID_PATTERN
from bench.errors import UserInputError
from bench.outcomes import Verdict, overall
from bench.ports import DeviceError, ToolBlock, ToolMemory
from bench.reference.stations import CHECKS, station_errors, station_name
from bench.run import procedure
from bench.run.procedure import (
    AppliedCalibration,
    CalibrationSource,
    Procedure,
    RunContext,
    RunLookup,
    number_list,
)
from procedures.common import move_outer, prepare_table, set_tilt

AS_FOUND = "none"  # measure with no calibration applied (a certificate's "as found")
CALIBRATION_PATTERN = rf"^(|none|[0-9]{{1,18}}|{RUN_UID_PATTERN})$"
TOOL = "tool"  # source=tool: the sub's own corrected output


class UncorrectedSample(DeviceError):
    """A station sample without the corrected flag while the sub should be correcting."""


class Verification(Procedure):
    name = "verification"
    version = "1.0"
    summary = "stations at known attitudes checked against the encoders and the reference"
    planned = True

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
        source: Literal["bench", "tool"] = Field(
            "bench", description="bench: apply the calibration to the raw readings; tool: "
                                 "check the sub's own corrected output (its active block)")

    def preflight(self, lookup: RunLookup, params: dict[str, Any]) -> None:
        if params["source"] == TOOL:
            tool_block(lookup, params)
        elif params["calibration"] != AS_FOUND:
            lookup.find_calibration(sensor=lookup.sensor_serial,
                                    run=params["calibration"] or None)

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        if params["source"] != TOOL:
            self.stations(ctx, params, self.bench_calibration(ctx, params), None)
            return
        block = tool_block(ctx, params)
        assert ctx.tool is not None and ctx.sensor_serial is not None  # tool_block checked
        crc = f"{block.crc32:08X}"
        applied = AppliedCalibration(
            CalibrationSource.TOOL, block.run_uid, tuple(tuple(block.K[3 * i:3 * i + 3])
                                                         for i in range(3)),
            tuple(block.b), crc, block.binary32,
            ctx.find_load_run(ctx.sensor_serial, block.run_uid, crc))
        ctx.log(f"verifying the sub's own corrected output: calibration {block.run_uid} in "
                f"its block {crc}" + ("" if applied.load_run else
                                      " (no recorded tool-load run loaded it)"))
        tool = ctx.tool
        ctx.step("switch the sub to its corrected output", lambda: tool.set_corrected(True))
        try:
            self.stations(ctx, params, applied, tool)
        finally:
            back_to_raw(ctx, tool)

    def bench_calibration(self, ctx: RunContext, params: dict[str, Any]) -> AppliedCalibration:
        if params["calibration"] == AS_FOUND:
            applied = AppliedCalibration.as_found()
            ctx.log("measuring as found: no calibration applied (K = I, b = 0)")
        else:
            cal = ctx.find_calibration(sensor=ctx.sensor_serial,
                                       run=params["calibration"] or None)
            applied = AppliedCalibration.of(cal)
            ctx.log(f"verifying the auto calibration of run {cal.run} "
                    f"(sub {cal.sensor_serial})")
        return applied

    def stations(self, ctx: RunContext, params: dict[str, Any], applied: AppliedCalibration,
                 tool: ToolMemory | None) -> None:
        """The stations' checks; with ``tool`` the samples are the sub's corrected output."""
        ctx.apply_calibration(applied)
        source = applied.run
        K, b = (np.eye(3), np.zeros(3)) if tool else (np.asarray(applied.K),
                                                       np.asarray(applied.b))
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
            if tool is not None:
                check_corrected(ctx, f"station {name}", tool.corrected_flag)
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
                       "checks": len(verdicts), "failed": failed, "calibration_run": source,
                       "source": str(applied.source)}
        ctx.log(f"verification {verdict.upper()}: {len(verdicts) - failed} of "
                f"{len(verdicts)} checks within limits", 1.0)


def tool_block(lookup: RunLookup, params: dict[str, Any]) -> ToolBlock:
    """The sub's active block for ``source=tool``, refused (UserInputError) unless it is
    valid, of this sub's calibration run in this store (and the one given, if any)."""
    serial = lookup.sensor_serial
    if params["calibration"] == AS_FOUND:
        raise UserInputError("--set source=tool checks the sub's own calibration; it cannot "
                             "be combined with calibration=none")
    if lookup.tool is None:
        raise UserInputError(f"sub {serial}: this bench cannot reach its calibration memory; "
                             "--set source=tool needs a protocol-2 sub")
    block = lookup.tool.active_block()
    if block.state != "valid":
        why = {"none": "holds no calibration block (none was ever committed)",
               "invalid": "holds an invalid calibration block (its CRC fails)"}.get(
                   block.state, "cannot hold a calibration")
        detail = f" ({block.problem})" if block.problem else ""
        raise UserInputError(f"sub {serial} {why}{detail}: load one first with "
                             "`magbench tool load RUN`, then verify the tool")
    try:
        lookup.find_calibration(serial, block.run_uid)
    except UserInputError as exc:
        raise UserInputError(f"sub {serial} holds calibration {block.run_uid}: {exc}"
                             ) from None
    given = params["calibration"]
    if given and lookup.find_calibration(serial, given).run != block.run_uid:
        raise UserInputError(f"--set calibration={given}: sub {serial} holds calibration "
                             f"{block.run_uid}; load {given} first or leave calibration unset")
    return block


def check_corrected(ctx: RunContext, segment: str, flag: int) -> None:
    """Every sample of ``segment`` is the sub's corrected output (else the run fails)."""
    raw = sum(not (s.status & flag) for s in ctx.sample_records([segment]))
    if raw:
        raise UncorrectedSample(f"{segment}: {raw} sample(s) are raw readings, not the sub's "
                                "corrected output")


def back_to_raw(ctx: RunContext, tool: ToolMemory) -> None:
    """The sub back to raw output, however the run ends (a power-up does it too)."""
    try:
        tool.set_corrected(False)
        ctx.log("the sub is back to raw output")
    except DeviceError as exc:
        with contextlib.suppress(Exception):
            ctx.log(f"the sub could not be switched back to raw output ({exc}); it is "
                    "raw again after its next power-up", kind="warning")
