"""Benchmark: the verification stations' propagated uncertainty against a GUM-S1 Monte Carlo
(issue 11, item 5).

    .venv/bin/python benchmarks/uncertainty_mc.py [--samples 400] [--draws 2000] [--seed 0]
                                                  [--start solution|ellipsoid]

Data: a full-attitude calibration of the simulator's default sub (``--samples``, seeded)
fitted with ``calibrate(method="auto")``, and 12 stations (tilts 30/60/90°, outer
0/90/180/270°, 20 samples each) in the lab's field with a declination.  For the WMM2025
error model and for a site survey (10 nT, 0.01°, 0.02°), per quantity: the largest
propagated U (k = 2) over the stations, the largest Monte Carlo 95 % half-width, their
ratio, and the draws and wall time of the Monte Carlo.  Targets (printed as ``TARGET``
lines, ``benchmarks/targets.py``; exit 0 either way): every ratio within 15 % of 1, at the
largest station and at every station; 2000 draws in at most 30 s.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.calibration import calibrate  # noqa: E402
from bench.calibration.params import pack  # noqa: E402
from bench.certification import uncertainty as unc
from bench.geomag import ReferenceField  # noqa: E402
from sim_drivers.datasets import full_attitude, verification_stations  # noqa: E402
from sim_drivers.physics import (  # noqa: E402
    SensorErrors,
)

F_UT, DIP_DEG, DECL_DEG = 52.84, 53.83, -5.44
REFERENCE = ReferenceField(F_UT, DIP_DEG, DECL_DEG, "WMM2025 (pygeomag) at the lab")
SURVEY = unc.ReferenceUncertainty.survey(10.0, 0.01, 0.02, source="site survey")
TILTS, OUTERS = (30.0, 60.0, 90.0), (0.0, 90.0, 180.0, 270.0)


def stations(truth: SensorErrors, n: int, seed: int) -> list[unc.Station]:
    return [unc.Station(s.name, s.tilt_deg, s.outer_deg, s.g, s.m)
            for s in verification_stations(truth, TILTS, OUTERS, F_UT, DIP_DEG, DECL_DEG, n,
                                           seed)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--draws", type=int, default=unc.MC_DRAWS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--per-station", type=int, default=20)
    parser.add_argument("--start", choices=("solution", "ellipsoid"), default="solution")
    args = parser.parse_args()

    data_set = full_attitude(args.samples, seed=args.seed, field_uT=F_UT, dip_deg=DIP_DEG)
    result = calibrate(data_set.samples, "auto", field_uT=F_UT, dip_deg=DIP_DEG)
    data = unc.CalibrationData.from_result(data_set.samples, result)
    theta = pack(result.K, result.b)
    st = stations(data_set.truth, args.per_station, args.seed + 1)
    fit = unc.fit_covariance(data, theta)
    print(f"calibration: {fit.samples} samples, residual {fit.residual_uT:.4f} µT rms, "
          f"condition {fit.condition:.3g}; {len(st)} stations × {args.per_station} samples")

    walls = []
    for label, reference_u in (("wmm", None), ("survey", SURVEY)):
        budget = unc.uncertainty_budget(data, theta, st, REFERENCE, reference_u, fit=fit)
        mc = unc.monte_carlo(data, theta, st, REFERENCE, reference_u, draws=args.draws,
                             seed=args.seed, start=args.start, fit=fit)
        walls.append(mc.runtime_s)
        print(f"\n{label}: reference {budget.reference.source}: F {budget.reference.total_nT:g} "
              f"nT, I {budget.reference.dip_deg:g}°, D {budget.reference.declination_deg:.3g}°; "
              f"lack of fit {budget.lack_of_fit_uT:.4f} µT, noise {budget.noise_uT:.4f} µT")
        print(f"  Monte Carlo: {mc.draws} draws (start {mc.start}), {mc.runtime_s:.2f} s wall "
              f"({mc.fit_runtime_s:.2f} s in the fits), {mc.failed_fits} fits not converged")
        print(f"  {'quantity':<12} {'unit':<4} {'U prop':>10} {'U MC':>10} {'ratio':>7} "
              f"{'stated U':>9} {'worst station ratio':>20}")
        top, mc_top = budget.U.max(axis=0), mc.maximum()
        per_station = budget.U / mc.half_width
        for q, (quantity, unit) in enumerate(zip(unc.QUANTITIES, unc.UNITS, strict=True)):
            ratio = top[q] / mc_top[q]
            worst = per_station[:, q][np.argmax(np.abs(per_station[:, q] - 1.0))]
            print(f"  {quantity:<12} {unit:<4} {top[q]:>10.4g} {mc_top[q]:>10.4g} "
                  f"{ratio:>7.3f} {unc.format_uncertainty(top[q]):>9} {worst:>20.3f}")
            target(f"uncertainty_mc_{label}_{quantity}_ratio_dev", abs(ratio - 1.0), "<=", 0.15)
            target(f"uncertainty_mc_{label}_{quantity}_station_ratio_dev",
                   abs(worst - 1.0), "<=", 0.15)
    if args.draws >= unc.MC_DRAWS:
        target("uncertainty_mc_wall_s", max(walls), "<=", 30.0)
    return 0  # a missed target is a MISS line; run_all.py judges


if __name__ == "__main__":
    sys.exit(main())
