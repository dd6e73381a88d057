"""Paired table angles during a 20 rad/s spin, in real time: how far off they come out.

    .venv/bin/python benchmarks/pairing_spin.py [--runs 3]

The simulated sub streams at 100 Hz on a real pty, its table a ``MotionModel`` spun up to
1146°/s at 1200°/s²; the encoder recorder polls every 20 ms on the host's wall clock, and
every sample is paired (``bench.acquisition.pairing.pair``) and compared with the model's true
angle at
the sample's own time.  The error depends on how late the machine's load makes the polls
and the reads, so it is a figure of the machine, not a test's verdict: the tests assert only
that the truth lies inside each sample's own bound
(``tests/acquisition/test_driver_pairing.py``), and the figure without load, in lock-step.
TARGET lines (``benchmarks/targets.py``): the worst error over the runs against
docs/timing.md's 2°, and the truth inside every bound.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.acquisition.pairing import AngleRecorder, pair  # noqa: E402
from bench.geomag import ReferenceField  # noqa: E402
from bench.reference.angles import wrap180  # noqa: E402
from drivers.sensor_sub import Sample, SensorSub  # noqa: E402
from sim_drivers.clock import SimClock, device_ticks  # noqa: E402
from sim_drivers.motion import AxisId, Command, Mode, MotionModel  # noqa: E402
from sim_drivers.sensor_physics import SensorPhysics  # noqa: E402
from sim_drivers.sensor_sub import SensorSubSimulator  # noqa: E402

REF = ReferenceField(total_uT=52.84, dip_deg=53.83, declination_deg=-5.44, source="bench")
RATE_DEG_S = 1146.0  # 20 rad/s
STREAM_S = 1.6  # the spin-up takes 0.95 s
ERROR_LIMIT_DEG = 2.0


def one_spin(seed: int) -> tuple[float, float, float]:
    """(worst error °, worst bound °, fraction of samples inside their bound) of one run."""
    clock = SimClock(1.0)
    motion = MotionModel(clock)
    motion.enable(AxisId.OUTER)
    sim = SensorSubSimulator(clock, motion, SensorPhysics(reference=REF, seed=seed),
                             rate_hz=100)
    sub = SensorSub(sim.start())

    def read_table() -> tuple[float, float, float]:  # one Modbus read of the map
        s = motion.snapshot()
        return s.outer.position_deg, s.inner.position_deg, device_ticks(s.t, 1000) / 1000.0

    try:
        with AngleRecorder(read_table, 0.02, time_resolution_s=0.001) as rec:
            samples = stream(sub, motion, rec)
    finally:
        sub.close()
        sim.stop()
    p = pair(samples, rec)
    truth = np.array([motion.angles_at(s.device_time_s)[0] for s in samples])
    err = np.abs(wrap180(p.outer_deg - truth))
    inside = float(np.mean(err <= p.angle_uncertainty_deg))
    return float(np.nanmax(err)), float(np.nanmax(p.angle_uncertainty_deg)), inside


def stream(sub: SensorSub, motion: MotionModel, rec: AngleRecorder) -> list[Sample]:
    """Spin up at once and stream for ``STREAM_S`` (a poll before the first sample and one
    after the last, so that every sample lies inside the recording)."""
    wait_polls(rec, 2)
    sub.start_streaming()
    assert motion.command(AxisId.OUTER, Command(
        Mode.RATE, rate_deg_s=RATE_DEG_S, rate_limit_deg_s=RATE_DEG_S,
        accel_limit_deg_s2=1200.0)) == 0
    samples: list[Sample] = []
    end = time.monotonic() + STREAM_S
    while time.monotonic() < end:
        samples += sub.get_samples(timeout_s=0.02)
    sub.stop_streaming()
    samples += sub.get_samples()
    wait_polls(rec, len(rec) + 2)
    return samples


def wait_polls(rec: AngleRecorder, n: int) -> None:
    deadline = time.monotonic() + 5.0
    while len(rec) < n:
        if time.monotonic() > deadline:
            raise RuntimeError("the encoder recorder stopped polling")
        time.sleep(rec.period_s / 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args(argv)
    worst, inside_all = 0.0, 1.0
    for seed in range(args.runs):
        err, bound, inside = one_spin(seed)
        worst, inside_all = max(worst, err), min(inside_all, inside)
        print(f"run {seed + 1}: worst paired-angle error {err:.3f}°, worst bound "
              f"{bound:.3f}°, {100 * inside:.1f} % of samples inside their bound")
    target("pairing_spin_max_error_deg", worst if math.isfinite(worst) else 1e9, "<=",
           ERROR_LIMIT_DEG)
    target("pairing_spin_inside_bound_fraction", inside_all, ">=", 1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
