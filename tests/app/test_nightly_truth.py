"""The nightly's truth tap pairs each stored sample with the noise-free field the simulator
computed for it, by the sub's own timestamp: µs since the sub's clock origin (its last
reset), which the tap reads as ``SensorSubSimulator.clock_origin_s``."""

from __future__ import annotations

import pytest
from conftest import run

from sim_drivers.truth_tap import TruthTap

OFF_THE_GRID_S = 0.317  # not a multiple of the 50 ms sample period: no stamp lines up by luck


def test_the_truth_tap_matches_every_sample_of_a_sub_whose_clock_was_reset(bench, store):
    bench.clock.sleep(OFF_THE_GRID_S)
    bench.sim.sensor.reset()  # the sub's clock now counts from here
    assert bench.sim.sensor.clock_origin_s == pytest.approx(OFF_THE_GRID_S, abs=1e-6)
    tap = TruthTap(bench.sim)
    summary = run(bench, store, "noise-check", "samples=10")
    assert summary.status == "finished", summary.outcome
    samples = store.samples(summary.run)
    matched, B_true = tap.field_for(samples)
    assert len(samples) >= 10 and len(matched) == len(samples)
    assert B_true.shape == (len(samples), 3)
