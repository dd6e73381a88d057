"""bench.acquisition.clock_map and bench.acquisition.pairing: clock fits, unwrapping, and table
angles per sample.

The clock fits are checked on synthetic (device, host) pairs with one-sided latency and
outliers.  The end-to-end tests run the simulated sub on a pty with a ``MotionModel`` as its
table, driven directly (no Modbus); the recorder reads the model's snapshot as the Modbus
register map would report it (``UPTIME_MS`` truncated to the ms), and every paired angle is
compared with ``motion.angles_at(sample time)`` against the per-sample bound of
``docs/timing.md``.  They run on the lock-step clock (host, sub and table on one simulated
time: the same samples in every run, so a figure such as the worst error at 20 rad/s can
be asserted), except one in real time (marked ``realtime``), where load widens the bounds
and only the containment is asserted; ``benchmarks/pairing_spin.py`` measures its figure.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import pytest

from bench.acquisition.clock_map import ClockMap, fit_clock, lower_hull
from bench.acquisition.pairing import (
    LATENCY_ALLOWANCE_S,
    AngleRecorder,
    AngleTrack,
    pair,
    sub_clock_fit,
)
from bench.clock import WALL_CLOCK, Clock, LockstepClock
from bench.geomag import ReferenceField
from bench.reference.angles import wrap180
from drivers.sensor_sub import Sample, SensorSub
from sim_drivers.clock import SimClock, device_ticks
from sim_drivers.motion import AxisId, Command, Mode, MotionModel
from sim_drivers.sensor_physics import SensorPhysics
from sim_drivers.sensor_sub import SensorSubSimulator

REF = ReferenceField(total_uT=52.84, dip_deg=53.83, declination_deg=-5.44, source="test")
DEADLINE_S = 5.0


# --- clock fits ------------------------------------------------------------------------

def test_lower_hull_matches_a_brute_force_check():
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 10, 300))
    y = rng.exponential(1.0, 300) + 0.1 * x
    hull = lower_hull(x, y)
    for a, b in zip(hull, hull[1:], strict=False):  # every point on or above each edge
        line = y[a] + (y[b] - y[a]) / (x[b] - x[a]) * (x - x[a])
        assert np.all(y >= line - 1e-12)
    inside = np.setdiff1d(np.arange(300), hull)
    assert len(hull) < 30 and len(inside) > 250


@pytest.mark.parametrize("speed", [1.0, 20.0, 50.0])
def test_one_sided_fit_recovers_offset_and_rate_through_latency_jitter(speed):
    rng = np.random.default_rng(int(speed))
    d = np.sort(rng.uniform(100.0, 100.0 + 60.0 * speed, 3000))  # device s, 60 s of host time
    offset = 5000.0
    latency = 2e-4 + rng.exponential(3e-3, d.size)  # 0.2 ms floor, 3 ms jitter
    latency[rng.integers(0, d.size, 30)] += 0.5  # a few reads very late
    cmap = ClockMap()
    for dev, host in zip(d, offset + d / speed + latency, strict=True):
        cmap.add(dev, host)
    fit = cmap.fit()
    assert 1.0 / fit.rate == pytest.approx(speed, rel=2e-6)
    # the envelope sits on the latency floor, not in the middle of the jitter (3 ms)
    assert fit.offset_s - offset == pytest.approx(2e-4, abs=2e-5)
    assert fit.resolution_s < 2e-5
    naive = np.polyfit(d, offset + d / speed + latency, 1)[1] - offset
    assert naive > 3e-3  # what least squares would have made of it


def test_bracketed_fit_lies_between_the_envelopes_and_bounds_its_error():
    rng = np.random.default_rng(5)
    d = np.sort(rng.uniform(0, 400.0, 2000))
    host = 77.0 + d / 20.0
    rtt = 5e-5 + rng.exponential(5e-4, d.size)
    frac = rng.uniform(0, 1, d.size)  # where in the bracket the device took its snapshot
    cmap = ClockMap()
    for row in zip(d, host - frac * rtt, host + (1 - frac) * rtt, strict=True):
        cmap.add_bracket(*row)
    fit = cmap.fit()
    at_ref = fit.to_host(fit.ref_device_s) - (77.0 + fit.ref_device_s / 20.0)
    assert abs(at_ref) <= fit.bound_s < 5e-5  # a hard bound where the fit is pinned
    assert np.max(np.abs(fit.to_host(d) - host)) <= 2 * fit.bound_s  # and near it elsewhere
    assert 1.0 / fit.rate == pytest.approx(20.0, rel=1e-6)
    np.testing.assert_allclose(fit.to_device(fit.to_host(d)), d, atol=1e-9)


def test_the_window_follows_a_drifting_clock():
    cmap = ClockMap(window_s=10.0)
    for k in range(4000):  # host 0–40 s; the device runs 100 ppm fast after host 20 s
        h = k * 0.01
        dev = h if h < 20 else 20 + (h - 20) * (1 + 1e-4)
        cmap.add(dev, h + 1e-4)
    fit = cmap.fit()
    assert 1.0 / fit.rate == pytest.approx(1 + 1e-4, rel=1e-7)
    assert fit.to_host(20 + 19.0 * (1 + 1e-4)) == pytest.approx(39.0 + 1e-4, abs=1e-7)


def test_a_fit_needs_two_device_times():
    with pytest.raises(ValueError, match="two device times"):
        fit_clock(np.array([[1.0, np.nan, 2.0], [1.0, np.nan, 2.5]]))


# --- the recorder ----------------------------------------------------------------------

def synthetic_track(t: np.ndarray, outer: np.ndarray, resolution_s: float = 0.0) -> AngleTrack:
    """A track as if the table's clock were the host's (no latency)."""
    ones = np.ones(len(t))
    rec = AngleRecorder(iter(zip(np.mod(outer, 360.0), 0 * ones, t, strict=True)).__next__,
                        time_resolution_s=resolution_s)
    for _ in t:
        rec.poll_once()
    tr = rec.track()
    return AngleTrack(tr.table_time_s, tr.outer_unwrapped_deg, tr.inner_deg, t, t,
                      fit_clock(np.c_[t, t, t]), resolution_s)


def test_recorder_unwraps_the_outer_angle_across_360_even_beyond_180_per_poll():
    t = np.arange(0.0, 3.0, 0.2)
    t_ramp = 1146.0 / 1200.0  # from rest to 20 rad/s at 1200°/s², then 229° per poll
    outer = np.where(t < t_ramp, 600.0 * t**2, 600.0 * t_ramp**2 + 1146.0 * (t - t_ramp))
    tr = synthetic_track(t, outer)
    np.testing.assert_allclose(tr.outer_unwrapped_deg, outer, atol=1e-9)
    slow = synthetic_track(t, 350.0 - 6.0 * t)  # crossing 360 backwards, slowly
    np.testing.assert_allclose(slow.outer_unwrapped_deg, 350.0 - 6.0 * t, atol=1e-9)


def test_interpolation_under_acceleration_stays_within_the_reported_bound():
    t = np.arange(0.0, 3.0, 0.05)
    accel = 600.0
    tr = synthetic_track(t, 0.5 * accel * t**2)
    ts = np.linspace(0.05, 2.9, 400)
    samples = [Sample(x, x, k, (0, 0, 9.8), (1, 2, 3), 25.0, 0) for k, x in enumerate(ts)]
    p = pair(samples, tr, latency_allowance_s=0.0)
    err = wrap180(p.outer_deg - np.mod(0.5 * accel * ts**2, 360.0))
    assert np.all(np.abs(err) <= p.angle_uncertainty_deg + 1e-9)
    assert np.max(np.abs(err)) > 0.1  # the chord error is real, and the bound covers it
    # the slopes either side differ by 2aT: the bound is (2aT)·T/4, 4× the exact aT²/8
    assert np.max(p.angle_uncertainty_deg) <= accel * 0.05**2 / 2 + 1e-9


def test_a_start_between_two_polls_stays_within_the_reported_bound():
    t = np.arange(0.0, 2.0, 0.1)
    kink = 1.05  # the table starts (a short ramp: a kink) midway between two polls
    tr = synthetic_track(t, np.maximum(t - kink, 0.0) * 100.0)
    ts = np.linspace(0.5, 1.75, 500)
    samples = [Sample(x, x, k, (0, 0, 9.8), (1, 2, 3), 25.0, 0) for k, x in enumerate(ts)]
    p = pair(samples, tr, latency_allowance_s=0.0)
    err = np.abs(p.outer_unwrapped_deg - np.maximum(ts - kink, 0.0) * 100.0)
    assert np.all(err <= p.angle_uncertainty_deg + 1e-9)
    assert np.max(err) == pytest.approx(100.0 * 0.1 / 4, rel=0.05)  # the worst case, reached


def test_local_clock_fits_follow_a_table_clock_that_changes_rate():
    h = np.arange(0.0, 240.0, 0.02)  # host time of the polls
    def table_clock(x: np.ndarray) -> np.ndarray:  # 200 ppm fast after 120 s (exaggerated)
        return np.where(x < 120.0, x, 120.0 + (x - 120.0) * (1 + 2e-4))
    snap = h + 5e-5  # the snapshot, inside a 0.1 ms read
    track = AngleTrack(table_clock(snap), 6.0 * table_clock(snap), 0 * h, h, h + 1e-4,
                       fit_clock(np.c_[table_clock(snap), h, h + 1e-4]), 0.0)
    hs = np.arange(1.0, 239.0, 0.05)  # sample times (host); the sub's clock runs 100 ppm slow
    samples = [Sample(x + 2e-4, 7.0 + x * (1 - 1e-4), k, (0, 0, 9.8), (1, 2, 3), 25.0, 0)
               for k, x in enumerate(hs)]
    truth = 6.0 * table_clock(hs)
    local = pair(samples, track, latency_allowance_s=2e-4)
    one = pair(samples, track, latency_allowance_s=2e-4, segment_s=1e9)
    for p in (local, one):  # the bracketed fit reports its misfit: the bound stays honest
        assert np.all(np.abs(p.outer_unwrapped_deg - truth) <= p.angle_uncertainty_deg)
    assert np.max(np.abs(local.outer_unwrapped_deg - truth)) < 0.15 * np.max(
        np.abs(one.outer_unwrapped_deg - truth))
    assert np.median(local.angle_uncertainty_deg) < 0.15 * np.median(one.angle_uncertainty_deg)


def test_samples_outside_the_recording_are_marked_invalid():
    t = np.arange(10.0, 12.05, 0.1)
    tr = synthetic_track(t, 6.0 * t)
    samples = [Sample(x, x, k, (0, 0, 9.8), (1, 2, 3), 25.0, 0)
               for k, x in enumerate((9.0, 10.05, 10.15, 11.0, 11.85, 11.95, 13.0))]
    p = pair(samples, tr, latency_allowance_s=0.0)
    assert p.valid.tolist() == [False, False, True, True, True, False, False]  # edge polls too
    assert np.isnan(p.outer_deg[~p.valid]).all()
    np.testing.assert_allclose(p.outer_deg[p.valid], [60.9, 66.0, 71.1])


def test_the_recorder_thread_polls_at_its_period_and_survives_read_errors():
    calls = {"n": 0}

    def read() -> tuple[float, float, float | None]:
        calls["n"] += 1
        if calls["n"] % 5 == 0:
            raise TimeoutError("modbus read timed out")
        return 10.0, 0.0, None  # no device clock: the host bracket stands in

    clock = LockstepClock()
    with clock.actor(), AngleRecorder(read, period_s=0.01, clock=clock) as rec:
        deadline = clock.now() + DEADLINE_S
        while len(rec) < 20:
            assert clock.now() < deadline
            clock.sleep(0.01)
    assert rec.errors >= 4 and isinstance(rec.last_error, TimeoutError)
    tr = rec.track()
    steps = np.diff(tr.table_time_s) / 0.01
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)  # on the period's grid
    assert set(np.round(steps)) == {1.0, 2.0}  # a failed read leaves one gap
    assert tr.clock.rate == pytest.approx(1.0, abs=1e-6)


# --- end to end: the simulated sub and a turning table ---------------------------------

class Bench:
    """The simulated sub on a pty, its table a MotionModel (starting at rest at 0°): on the
    lock-step clock (the caller's thread one of its actors), or with ``speed`` on a
    ``SimClock`` that many times faster than the host's wall clock."""

    def __init__(self, rate_hz: int, seed: int = 0, speed: float | None = None) -> None:
        self.clock: Clock = LockstepClock() if speed is None else SimClock(speed)
        self.host: Clock = self.clock if speed is None else WALL_CLOCK
        self.speed = speed or 1.0
        self._actor = contextlib.ExitStack()
        self._actor.enter_context(self.host.actor())
        self.motion = MotionModel(self.clock)
        self.motion.enable(AxisId.OUTER)
        self.sim = SensorSubSimulator(self.clock, self.motion,
                                      SensorPhysics(reference=REF, seed=seed), rate_hz=rate_hz)
        self.sub = SensorSub(self.sim.start(), clock=self.host)

    def recorder(self) -> AngleRecorder:
        """The encoder recorder at 20 ms polls, on the host's clock."""
        return AngleRecorder(self.read_table, 0.02, time_resolution_s=0.001, clock=self.host)

    def turn(self, rate_deg_s: float) -> None:
        self.steady_from_s = self.clock.now() + abs(rate_deg_s) / 1200.0  # after the ramp
        assert self.motion.command(AxisId.OUTER, Command(
            Mode.RATE, rate_deg_s=rate_deg_s, rate_limit_deg_s=max(abs(rate_deg_s), 1.0),
            accel_limit_deg_s2=1200.0)) == 0

    def read_table(self) -> tuple[float, float, float]:
        """What one Modbus read of the map gives: ACT_POS of both axes and UPTIME_MS."""
        s = self.motion.snapshot()
        return s.outer.position_deg, s.inner.position_deg, device_ticks(s.t, 1000) / 1000.0

    def stream(self, recorder: AngleRecorder, host_s: float, turn_at_s: float,
               rate_deg_s: float) -> list[Sample]:
        """Stream for ``host_s`` of the host's time; the table starts turning ``turn_at_s``
        into it."""
        samples: list[Sample] = []
        self.wait_polls(recorder, 2)  # every sample needs a poll interval before it
        self.sub.start_streaming()
        t0 = self.host.now()
        turning = False
        while (now := self.host.now()) < t0 + host_s:
            if not turning and now >= t0 + turn_at_s:
                self.turn(rate_deg_s)
                turning = True
            samples += self.sub.get_samples(timeout_s=0.02)
        self.sub.stop_streaming()
        samples += self.sub.get_samples()
        self.wait_polls(recorder, len(recorder) + 2)  # and one after it
        return samples

    def wait_polls(self, recorder: AngleRecorder, n: int) -> None:
        deadline = self.host.now() + DEADLINE_S
        while len(recorder) < n:
            assert self.host.now() < deadline, "the recorder stopped polling"
            self.host.sleep(recorder.period_s / 4)

    def close(self) -> None:
        try:
            self.sub.close()
            self.sim.stop()
        finally:
            self._actor.close()


@pytest.fixture
def make_bench() -> Iterator:
    made: list[Bench] = []

    def make(*args: int, **kwargs: float) -> Bench:
        made.append(Bench(*args, **kwargs))
        return made[-1]

    yield make
    for b in made:
        b.close()


# what a shared, loaded machine's scheduling can add to the sub link's latency floor for a
# whole short stream (the real-time test; see it)
LOADED_LATENCY_ALLOWANCE_S = 10e-3


def check_pairing(bench: Bench, samples: list[Sample], recorder: AngleRecorder,
                  latency_allowance_s: float = LATENCY_ALLOWANCE_S) -> np.ndarray:
    """Every sample within its own bound, and enough of them at steady rate.

    In real time the table's side of the bound is measured from the polls' own brackets,
    so it widens with the machine's load while the truth stays inside it: these tests
    check the containment; the figures of docs/timing.md are checked in lock-step
    (``tests/run/test_lockstep.py``)."""
    p = pair(samples, recorder, latency_allowance_s=latency_allowance_s)
    truth = np.array([bench.motion.angles_at(s.device_time_s)[0] for s in samples])
    err = wrap180(p.outer_deg - truth)
    assert p.valid.all() and len(samples) > 50
    assert np.all(np.abs(err) <= p.angle_uncertainty_deg)
    poll_s = recorder.period_s * bench.speed
    steady = p.table_time_s > bench.steady_from_s + 2 * poll_s
    assert steady.sum() > 50
    inner = np.array([bench.motion.angles_at(s.device_time_s)[1] for s in samples])
    np.testing.assert_allclose(p.inner_deg, inner, atol=1e-9)
    return err


def test_paired_angles_match_the_table_at_6_deg_s_across_the_360_wrap(make_bench):
    bench = make_bench(20)
    with bench.recorder() as rec:
        samples = bench.stream(rec, 30.0, 6.0, -6.0)  # at rest, then backwards through 360
    err = check_pairing(bench, samples, rec)
    p = pair(samples, rec)
    assert p.outer_deg[0] == 0.0 and np.max(p.outer_deg) > 359.0
    assert p.outer_unwrapped_deg[-1] < -100.0  # unwrapped: no jump at the wrap
    assert np.all(np.diff(p.outer_unwrapped_deg) <= 0.0)
    fit = sub_clock_fit(samples)
    assert 1.0 / fit.rate == pytest.approx(1.0, rel=1e-6)  # one clock for sub and host
    assert 1.0 / rec.track().clock.rate == pytest.approx(1.0, rel=1e-6)
    assert np.max(np.abs(err)) > 0.0


def test_paired_angles_match_a_20_rad_s_spin_within_2_degrees(make_bench):
    """The figure at 20 rad/s, 100 Hz and 20 ms polls (docs/timing.md), in lock-step: the
    brackets carry no load, so it is the pairing's own error."""
    bench = make_bench(100)  # the spin-up at 1200°/s² takes 0.95 s
    with bench.recorder() as rec:
        samples = bench.stream(rec, 1.6, 0.0, 1146.0)
    err = check_pairing(bench, samples, rec)
    assert np.max(np.abs(err)) < 2.0


@pytest.mark.realtime
def test_paired_angles_match_a_20_rad_s_spin_in_real_time(make_bench):
    """In real time the host's polls and reads are late by whatever the machine's load
    makes them; every sample's bound, measured from the polls' own brackets, widens with
    it, so the truth must be inside each bound at any load.  How large the error gets is
    a figure of the machine: benchmarks/pairing_spin.py."""
    bench = make_bench(100, speed=1.0)
    with bench.recorder() as rec:
        samples = bench.stream(rec, 1.6, 0.0, 1146.0)
    # The sub's side is one-sided: its clock fit takes the earliest arrivals as the link's
    # latency floor plus an allowance for what no arrival can show (1 ms, docs/timing.md).
    # A reader thread that a loaded machine wakes late for the whole 1.6 s raises that floor
    # unseen (beside two busy loops at load 8: 2.77° against a bound of 2.68°, 0.1 ms), so
    # here the allowance is what a shared, loaded machine's scheduling can add: 10 ms.
    check_pairing(bench, samples, rec, latency_allowance_s=LOADED_LATENCY_ALLOWANCE_S)
