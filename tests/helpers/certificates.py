"""A representative certificate built by hand (no store, no bench): what the renderers'
tests (the DCC, the coefficient files) read."""

from __future__ import annotations

from bench.certification.model import (
    CERTIFICATE_SCHEMA_VERSION,
    UNITS,
    Approval,
    Certificate,
    Check,
    Coefficients,
    Conditions,
    DecisionRule,
    Item,
    Laboratory,
    Results,
    Traceability,
)

STATIONS = [f"S{i:02d}" for i in range(1, 13)]
LIMITS = {"total field": 300.0, "dip": 0.25, "inclination": 0.1, "azimuth": 0.5}
K = ((1.00234567891, -0.00123456789, 0.000456789123),
     (0.00111111111, 0.998765432101, -0.00222222222),
     (-0.000333333333, 0.00144444444, 1.00055555555))
B = (1.23456789012, -0.456789012345, 0.0789012345678)


def _checks(as_found: bool) -> tuple[Check, ...]:
    checks = []
    for i, station in enumerate(STATIONS):
        for j, quantity in enumerate(("total field", "dip", "inclination", "azimuth")):
            limit = LIMITS[quantity]
            error = limit * ((-1) ** (i + j)) * (0.05 + 0.01 * i + 0.02 * j)
            if as_found:
                error *= 6.0
            U = None if as_found else limit * (0.1 + 0.005 * i)
            verdict = "pass" if abs(error) <= limit else "fail"
            if not as_found and station == "S07" and quantity == "azimuth":
                error, verdict = 0.61, "fail"  # the one as-left failure
            if not as_found and station == "S03" and quantity == "dip":
                error, verdict = 0.24, "undecided"  # within the limit, U too large
            checks.append(Check(station, quantity, UNITS[quantity], error, limit, U, verdict))
    return tuple(checks)


def make_certificate(*, thermal: bool = True, as_found: bool = True,
                     approval: Approval | None = None) -> Certificate:
    """A representative certificate, built by hand: the full model, 12 stations × 4
    quantities as left (one fail, one undecided), as found without U."""
    as_left = Results("run-al-0003", "run-cal-0002", _checks(False))
    max_U = {q: max(c.U for c in as_left.checks if c.quantity == q and c.U is not None)
             for q in LIMITS}
    return Certificate(
        number="MBL-2026-0042",
        schema_version=CERTIFICATE_SCHEMA_VERSION,
        issued="2026-12-18",
        received="2026-12-10",
        calibrated="2026-12-16",
        laboratory=Laboratory("Magbench Calibration Laboratory", "1 Test Street, Aberdeen",
                              "UKAS 0000", "bench room 2, Aberdeen"),
        customer="Example Drilling Services Ltd",
        item=Item("MWD directional sensor sub", "DS-700", "SN-123456", "fw 4.2.1"),
        procedure="calibration-and-verification v1.3",
        calibration_run="run-cal-0002",
        operator="A. Operator",
        conditions=Conditions((19.5, 23.25), 49.876, 71.25, -1.5, "WMM2025 at the site",
                              135.0, 0.2, 0.3),
        traceability=Traceability("encoders calibrated by XYZ, cert 123", 0.01,
                                  "WMM2025 with the stated uncertainties"),
        decision_rule=DecisionRule("simple", 1.0, "Simple acceptance (ILAC-G8:09/2019)."),
        as_found=Results("run-af-0001", "none (as found)", _checks(True)) if as_found else None,
        as_left=as_left,
        coefficients=Coefficients(
            model="full", method="auto", K=K, b=B, handedness="right",
            thermal_model="linear" if thermal else "off",
            t_ref_c=21.375 if thermal else None,
            db_dT_uT_per_c=(0.0123, -0.00456, 0.000789) if thermal else None,
            dk_dT_per_c=(-1.5e-05, 2.25e-05, 3e-06) if thermal else None,
            field_error_rms_uT=0.0421, notes=("solver: classical ellipsoid fit",)),
        max_U=max_U,
        conformity="The sensor sub does not conform: 1 of 48 checks fails.",
        recommendation="A site survey would reduce U for the dip checks.",
        software_version="0.1.0",
        approval=approval or Approval(),
    )
