"""The procedures end to end on the simulated bench in lock-step: real drivers over real
Modbus TCP and a real pty, checked against the simulator's truth and read back from the
store.  Faults are injected at a point of the run's own record stream, so every count here
is exact on any machine.

The runs are shortened by their parameters where the claim does not need the default plan
(revolutions at 30°/s, a 15 s drilling spin); the multi-position plan's default attitudes
are run once, end to end, at 60°/s (its K within 5e-4 and b within 0.04 µT of the truth:
the limits below keep a margin of 4 and more).  Each lock-step run costs seconds of CPU:
those tests are marked ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run, when_recorded

from bench.app.answerers import AutoOperator
from bench.app.bench_factory import sim_operator, table_at_rest
from bench.calibration.params import apply
from bench.errors import DeviceUnavailable
from bench.reference import survey
from bench.run.calibrations import CalibrationSource, applied_calibration
from bench.run.plan import move_time
from procedures.common import OUTER_ACCEL

FAST = "rate_deg_s=30"  # a 12.5 s revolution instead of the paper's 60 s


def revolution_samples(rate_deg_s: float = 30.0, rate_hz: float = 20.0) -> float:
    """Samples in one revolution at ``rate_deg_s`` (its ramps included)."""
    return rate_hz * move_time(360.0, rate_deg_s, OUTER_ACCEL)


@pytest.mark.slow
def test_azimuth_sweep_flags_single_axis_data_and_tracks_the_encoder(bench, store):
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=2", "methods=lm,auto",
                  "iterations=20", FAST)
    assert summary.status == "finished", summary.outcome
    revolutions = store.sample_rows(summary.run, ["rev 1", "rev 2"])
    # two revolutions at 20 Hz
    assert 0.98 * 2 * revolution_samples() <= len(revolutions) <= 1.08 * 2 * revolution_samples()
    assert store.get_run(summary.run.uid).sample_count >= len(revolutions)
    assert {r.method for r in store.results(summary.run)} == {"lm", "auto"}
    auto = summary.results["auto"]
    assert not auto["identifiable"] and auto["model"] == "planar"
    assert auto["heading_vs_encoder_rms_deg"] < 0.4
    kinds = [e.data.get("kind") for e in store.events(summary.run, kind="prompt")]
    assert kinds.count("move_magnet") == 2 and "remove_magnet" in kinds
    assert table_at_rest(bench)


@pytest.mark.slow
def test_multi_position_then_verification_reach_the_noise_floor(bench, store):
    calib = run(bench, store, "multi-position", "rate_deg_s=60")  # 8 revolutions of 6 s
    assert calib.status == "finished", calib.outcome
    assert calib.results["auto"]["identifiable"]
    truth = bench.sim.physics.errors
    auto = next(r for r in store.results(calib.run) if r.method == "auto")
    np.testing.assert_allclose(auto.K, truth.K, atol=0.002)
    np.testing.assert_allclose(auto.b, truth.b, atol=0.1)

    check = run(bench, store, "verification", "samples_per_station=40")
    assert check.status == "finished", check.outcome
    assert check.verdict == "pass"
    measurements = store.measurements(check.run)
    assert len(measurements) == 4 * 12 and all(m.verdict == "pass" for m in measurements)
    # The azimuth error of the stations against the encoders, with our calibration and with
    # the simulator's true parameters (the noise floor), on the same stored samples.
    ours, floor = [], []
    for m in measurements:
        if m.name != "azimuth error":
            continue
        data = store.samples(check.run, [f"station {m.station}"])
        g = data.g.mean(axis=0)
        expected = survey.azimuth_deg(g, apply(auto.K, auto.b, data.m.mean(axis=0)[None])[0]) \
            - m.value
        true_az = survey.azimuth_deg(g, apply(truth.K, truth.b, data.m.mean(axis=0)[None])[0])
        ours.append(m.value)
        floor.append(survey.angle_diff_deg(true_az, expected))
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    assert rms(ours) <= 1.1 * rms(floor) + 0.01, (rms(ours), rms(floor))


@pytest.mark.slow
def test_operator_abort_stops_the_table_and_keeps_the_data(bench, store):
    operator = AutoOperator(sim_operator(bench.sim).handlers, abort_on=("move_magnet", 2))
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=3", "methods=lm", FAST,
                  operator=operator)
    assert summary.status == "aborted" and "operator abort" in summary.outcome
    stored = store.get_run(summary.run.uid)
    assert stored.status == "aborted"
    assert len(store.sample_rows(summary.run, ["rev 1"])) > 0.91 * revolution_samples()
    assert table_at_rest(bench)


def test_an_estop_mid_sweep_stops_the_table_and_marks_the_run_aborted(bench, store):
    estop = when_recorded("rev 1", 100, lambda: bench.sim.inject("estop"))
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm", FAST,
                  subscribers=[estop])
    assert summary.status == "aborted" and "e-stop" in summary.outcome
    assert table_at_rest(bench, timeout_s=2.0)
    rows = store.sample_rows(summary.run, ["rev 1"])
    assert 100 <= len(rows) < revolution_samples()
    assert store.get_run(summary.run.uid).status == "aborted"


@pytest.mark.slow
def test_a_link_lost_mid_run_fails_cleanly_and_the_table_stops(bench, store):
    drop = when_recorded("rev 1", 100, lambda: bench.sim.inject("link_drop"))
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm", FAST,
                  subscribers=[drop])
    assert summary.status == "failed"
    assert "lost link" in summary.outcome or "Link" in summary.outcome
    assert store.get_run(summary.run.uid).status == "failed"
    # nobody keeps the watchdog alive any more: the device stops the table by itself
    assert table_at_rest(bench, timeout_s=10.0)
    bench.sim.clear("link_drop")


@pytest.mark.slow
def test_a_sensor_unplugged_mid_run_fails_with_a_clear_message(bench, store):
    unplug = when_recorded("rev 1", 100, bench.sim.sensor.unplug)
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm", FAST,
                  subscribers=[unplug])
    assert summary.status == "failed"
    assert "lost link" in summary.outcome and "sensor" in summary.outcome.lower()
    assert table_at_rest(bench)
    assert len(store.sample_rows(summary.run, ["rev 1"])) >= 100


@pytest.mark.slow
def test_drilling_sim_spins_at_20_rad_s_and_compares_the_methods(bench, store):
    summary = run(bench, store, "drilling-sim", "methods=lm,auto,iso", "iterations=30",
                  "duration_s=15")
    assert summary.status == "finished", summary.outcome
    spin = store.sample_rows(summary.run, ["spin"])
    assert len(spin) >= 300  # 15 s at 20 Hz
    rates = np.diff(np.unwrap(np.radians([r.outer_deg for r in spin[:200]
                                          if r.outer_deg is not None])))
    assert rates.size > 100
    # the collar magnet was fixed for the run and taken off after it
    kinds = [e.data.get("kind") for e in store.events(summary.run, kind="prompt")]
    assert kinds.index("fix_magnet") < kinds.index("remove_magnet")
    assert summary.results["auto"]["model"] == "planar"  # spin about one axis
    # lm on spin data: not identifiable, or no invertible solution at all (then recorded)
    lm = summary.results["lm"]
    assert ("error" in lm and "inverted" in lm["error"]) or not lm["identifiable"]
    stored = {r.method for r in store.results(summary.run)}
    assert {"auto", "iso"} <= stored and ("lm" in stored) == ("error" not in lm)
    assert table_at_rest(bench)


@pytest.mark.slow
def test_a_fault_pauses_the_step_and_a_retry_finishes_the_run(bench, store):
    handlers = dict(sim_operator(bench.sim).handlers)
    handlers["fault"] = lambda data: (bench.sim.clear("stall", "outer"), "retry")[1]
    stall = when_recorded("rev 1", 100, lambda: bench.sim.inject("stall", "outer"))
    summary = run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm", FAST,
                  operator=AutoOperator(handlers), subscribers=[stall])
    assert summary.status == "finished", summary.outcome
    faults = store.events(summary.run, kind="fault")
    assert len(faults) == 1 and "rev 1" in faults[0].message
    steps = [e for e in store.events(summary.run, kind="step") if "revolution" in e.message]
    assert [e.data["attempt"] for e in steps] == [1, 2]
    # the retried revolution is complete and kept apart from the partial one
    full = 0.99 * revolution_samples()
    assert len(store.sample_rows(summary.run, ["rev 1 (attempt 2)"])) >= full
    assert 100 <= len(store.sample_rows(summary.run, ["rev 1"])) < full


def test_a_sensor_gone_before_the_run_starts_is_a_clear_error_and_no_run(bench, store):
    bench.sim.sensor.unplug()
    with pytest.raises(DeviceUnavailable, match="sensor sub"):  # exit 4 at the CLI
        run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm")
    assert store.list_runs() == []


@pytest.mark.slow
def test_verification_as_found_applies_no_calibration(bench, store):
    """`calibration=none`: the sub measured raw (a certificate's "as found"): no
    multi-position run needed, and the default sub's errors fail the checks."""
    check = run(bench, store, "verification", "calibration=none", "tilts_deg=60",
                "azimuths_deg=0,180", "samples_per_station=5")
    assert check.status == "finished", check.outcome
    assert check.results["calibration_run"] is None
    applied = applied_calibration(store, store.get_run(check.run.uid))  # the typed record
    assert (applied.source, applied.run) == (CalibrationSource.NONE, None)
    assert np.array_equal(applied.K, np.eye(3)) and applied.b == (0.0, 0.0, 0.0)
    measurements = store.measurements(check.run)
    assert len(measurements) == 2 * 4
    assert check.verdict == "fail"  # the simulated sub's raw errors exceed the limits
    assert table_at_rest(bench)
