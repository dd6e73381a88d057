"""The real engine (``bench.run.engine.run_procedure``) on in-process fakes of the ports
(``tests/fakes.py``), in lock-step: how runs end, the retry prompt, the records, the stored
verdict, the calibration lookup.  No sockets, no pty, no simulator: each run takes a
fraction of a second and every count is exact.

Faults are injected at a point of the run's own record stream (``when_recorded``), so
they fall at the same instant of the run on any machine.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import when_recorded
from fakes import SUB_CLOCK0_S, TRUE_B, TRUE_K, FakeBench, acting, fake_bench
from pydantic import Field

from bench.acquisition.loop import Acquisition
from bench.app import runner
from bench.app.answerers import AutoOperator
from bench.calibration.api import CalibrationResult
from bench.calibration.observability import Observability
from bench.clock import LockstepClock
from bench.config import BenchConfig, Station
from bench.errors import UserInputError
from bench.geomag import ReferenceField
from bench.ports import Axis, Direction, SensorStream, Turntable
from bench.reference.angles import wrap180
from bench.run import procedure
from bench.run import records as rec
from bench.run.engine import RunSummary, run_procedure
from bench.run.operator import Operator
from bench.run.procedure import Procedure
from bench.store import Store
from drivers.sensor_sub import SensorLinkLost, SensorTimeout
from drivers.turntable_errors import DeviceFrozen, EStopActive
from procedures import get_procedure

FIELD_UT, DIP_DEG = 50.0, 55.0  # what the fake sensor sees, and the run's reference
REFERENCE = ReferenceField(FIELD_UT, DIP_DEG, 0.0, "test survey")
CONFIG = BenchConfig(station=Station(name="fake bench"))
SWEEP = ("magnet_positions=1", "methods=lm", "rate_deg_s=60")  # one 6 s revolution
DRILL = ("duration_s=2", "methods=lm")


class Recorder:
    """A subscriber that keeps every record (and checks nothing)."""

    def __init__(self) -> None:
        self.records: list[rec.Record] = []

    def __call__(self, record: rec.Record) -> None:
        self.records.append(record)

    def of(self, cls: type[rec.Record]) -> list[Any]:
        return [r for r in self.records if isinstance(r, cls)]


def run_on(fb: FakeBench, store: Store, name: str | Procedure, *overrides: str,
           operator: Operator | None = None,
           subscribers: Sequence[rec.Subscriber] = ()) -> RunSummary:
    procedure = get_procedure(name) if isinstance(name, str) else name
    try:
        return run_procedure(procedure, procedure.resolve(list(overrides)), store=store,
                             devices=fb.devices, operator=operator or AutoOperator(),
                             config=CONFIG, reference=REFERENCE, operator_name="test",
                             subscribers=subscribers)
    finally:
        fb.stop_threads()  # a run that leaves the encoder poller behind must not spin on


def fault_prompts(store: Store, summary: RunSummary) -> list[Any]:
    return [e for e in store.events(summary.run, kind="prompt") if e.data["kind"] == "fault"]


def steps(store: Store, summary: RunSummary, name: str) -> list[int]:
    return [e.data["attempt"] for e in store.events(summary.run, kind="step")
            if e.message == name]


# --- the fakes themselves ----------------------------------------------------------------

def test_the_fakes_implement_the_ports_and_move_in_clock_time() -> None:
    fb = fake_bench()
    tt, clock = fb.turntable, fb.clock
    assert isinstance(tt, Turntable) and isinstance(fb.sensor, SensorStream)
    with clock.actor():
        tt.enable(None)
        tt.home(None, timeout_s=10)
        homed = clock.now()
        assert homed == pytest.approx(37.0 / 60.0, abs=2e-2)  # 37° at the homing rate
        tt.move_to(Axis.OUTER, 350.0, 50.0)  # shortest way: 10° back through 0°
        st = tt.wait_in_position(Axis.OUTER, 5.0)
        assert clock.now() - homed == pytest.approx(0.2, abs=2e-2)
        assert st.outer.position_deg == pytest.approx(350.0)
        tt.move_to(Axis.OUTER, 10.0, 50.0, direction=Direction.NEGATIVE)  # 340° the long way
        tt.wait_in_position(Axis.OUTER, 10.0)
        outer, inner, uptime = tt.read_positions()
        assert outer == pytest.approx(10.0) and inner == pytest.approx(0.0)
        assert tt.angles_at(clock.now())[0] == pytest.approx(10.0 - 360.0)
        assert uptime == pytest.approx(1000.0 + clock.now())


def test_the_fake_sensor_streams_on_the_clock_with_the_table_physics() -> None:
    fb = fake_bench(rate_hz=20, mag_noise_uT=0.0, accel_noise_ms2=0.0)
    clock, sensor = fb.clock, fb.sensor
    with clock.actor():
        sensor.start_streaming()
        clock.sleep(1.0)
        batch = sensor.get_samples()
    assert [s.host_time_s for s in batch] == pytest.approx([k / 20 for k in range(1, 21)])
    assert [s.seq for s in batch] == list(range(1, 21))
    g, m = np.array(batch[0].g_ms2), np.array(batch[0].m_uT)
    B = (m - TRUE_B) @ TRUE_K.T  # what a perfect calibration gives
    assert np.linalg.norm(B) == pytest.approx(FIELD_UT)
    assert np.degrees(np.arcsin(g @ B / (np.linalg.norm(g) * FIELD_UT))) == \
        pytest.approx(DIP_DEG)
    assert np.degrees(np.arccos(g[2] / np.linalg.norm(g))) == pytest.approx(3.0)  # the tilt


# --- a procedure end to end --------------------------------------------------------------

def test_a_sweep_runs_to_the_end_with_paired_samples_and_ordered_records(store: Store) -> None:
    fb, seen = fake_bench(), Recorder()
    summary = run_on(fb, store, "azimuth-sweep", *SWEEP, subscribers=[seen])
    assert summary.status == "finished" and summary.outcome == "completed"
    assert summary.verdict == "none"
    stored = store.get_run(summary.run.uid)
    assert (stored.status, stored.verdict, stored.station) == ("finished", "none", "fake bench")
    assert stored.devices["sensor"]["serial"] == "FAKE-0001"
    assert [r.method for r in store.results(summary.run)] == ["lm"]

    # records: in order, versioned, the run's own, on a clock that never goes back
    records = seen.records
    assert isinstance(records[0], rec.RunStarted) and isinstance(records[-1], rec.RunEnded)
    assert sum(isinstance(r, rec.RunStarted | rec.RunEnded) for r in records) == 2
    assert all(r.run == summary.run.uid for r in records)
    assert all(r.to_dict()["schema_version"] == rec.SCHEMA_VERSION for r in records)
    assert records[0].to_dict()["record"] == "run_started"
    times = [r.t_s for r in records]
    assert times == sorted(times)
    started = records[0]
    assert started.sensor["serial"] == "FAKE-0001" and started.station == "fake bench"
    assert started.turntable["endpoint"] == "fake://turntable"
    assert records[-1].status == "finished" and records[-1].stop_confirmed
    assert [r.name for r in seen.of(rec.StepStarted)] == [
        "enable the turntable", "home both axes", "tilt to 0°", "rev 1: outer axis to 0°",
        "rev 1: one revolution at 60°/s"]

    # samples: every one handed on is stored, the revolution's paired within its bound
    handed_on = [s for batch in seen.of(rec.SampleBatch) for s in batch.samples]
    rows = store.sample_rows(summary.run)
    assert len(rows) == len(handed_on) == stored.sample_count
    assert [r.seq for r in rows] == sorted(r.seq for r in rows)
    rev = store.sample_rows(summary.run, ["rev 1"])
    assert 118 <= len(rev) <= 122  # 6 s at 20 Hz
    assert all(r.outer_deg is not None and r.inner_deg is not None for r in rev)
    bounds = np.array([r.pair_bound_s for r in rev])
    assert np.all((bounds > 0) & (bounds < 0.005))
    truth = np.array([fb.turntable.angles_at(r.host_time_s)[0] % 360.0 for r in rev])
    error = np.abs(wrap180(np.array([r.outer_deg for r in rev]) - truth))
    assert np.median(error) < 1e-6  # interpolation is exact at a constant rate
    assert np.all(error <= 60.0 * bounds + 60.0 * 0.02 / 4)  # a kink: rate × poll / 4
    assert summary.results["lm"]["heading_vs_encoder_rms_deg"] < 0.3
    assert fb.turntable.at_rest() and fb.turntable.called("stop_all") >= 1


def _sample_digest(path: Path, seed: int, delay_s: float = 0.0) -> str:
    def slow_consumer(record: rec.Record) -> None:  # wall time only: lock-step ignores it
        if isinstance(record, rec.SampleBatch):
            time.sleep(delay_s)

    with Store.open(path) as s:
        summary = run_on(fake_bench(seed=seed), s, "drilling-sim", *DRILL, "duration_s=1",
                         subscribers=[slow_consumer])
        assert summary.status == "finished", summary.outcome
        rows = [tuple(r) for r in s.sample_rows(summary.run)]
    return hashlib.sha256(repr(rows).encode()).hexdigest()


def test_the_same_seed_gives_the_same_samples_bit_for_bit(tmp_path: Path) -> None:
    first = _sample_digest(tmp_path / "a.sqlite", 3)
    assert _sample_digest(tmp_path / "b.sqlite", 3, delay_s=0.003) == first
    assert _sample_digest(tmp_path / "c.sqlite", 4) != first


# --- how a run ends ----------------------------------------------------------------------

def _frozen() -> DeviceFrozen:
    return DeviceFrozen("waiting for outer in position", "the heartbeat stopped counting")


def test_a_frozen_table_ends_the_run_as_a_lost_link_after_a_stop(store: Store) -> None:
    fb, seen = fake_bench(), Recorder()
    tt = fb.turntable
    freeze = when_recorded("rev 1", 40, lambda: tt.fail_now(_frozen(), "wait_in_position"))
    summary = run_on(fb, store, "azimuth-sweep", *SWEEP, subscribers=[freeze, seen])
    assert summary.status == "failed"
    assert summary.outcome.startswith("lost link: link lost while waiting for outer")
    [(frozen_at, method, _)] = tt.fault_plan.raised
    assert method == "wait_in_position"
    assert tt.called("stop_all", since_s=frozen_at) >= 1 and tt.at_rest()
    assert seen.of(rec.RunEnded)[0].stop_confirmed
    assert not seen.of(rec.Faulted) and not fault_prompts(store, summary)  # no retry offered
    stored = store.get_run(summary.run.uid)
    assert (stored.status, stored.verdict) == ("failed", "none")
    assert 30 <= len(store.sample_rows(summary.run, ["rev 1"])) < 110  # kept, cut short


def test_a_dead_table_link_is_recorded_with_the_stop_unconfirmed(store: Store) -> None:
    fb = fake_bench()
    tt = fb.turntable
    dead = when_recorded("rev 1", 40, lambda: tt.fail_now(_frozen(), sticky=True))
    summary = run_on(fb, store, "azimuth-sweep", *SWEEP, subscribers=[dead])
    assert summary.status == "failed" and summary.outcome.startswith("lost link")
    assert tt.called("stop_all") >= 1  # tried
    assert "stop not confirmed" in store.get_run(summary.run.uid).outcome


def test_an_estop_aborts_the_run(store: Store) -> None:
    fb = fake_bench()
    estop = when_recorded("rev 1", 40, fb.turntable.press_estop)
    summary = run_on(fb, store, "azimuth-sweep", *SWEEP, subscribers=[estop])
    assert summary.status == "aborted"
    assert summary.outcome == f"safety stop: {EStopActive(True)}"
    assert summary.verdict == "none"
    assert store.get_run(summary.run.uid).status == "aborted"
    assert fb.turntable.at_rest() and not fault_prompts(store, summary)


def test_a_table_fault_is_retried_after_a_reset_and_the_turn_recorded_apart(store) -> None:
    fb = fake_bench()
    tt = fb.turntable
    fault = when_recorded("rev 1", 40, lambda: tt.latch_fault(Axis.OUTER))
    summary = run_on(fb, store, "azimuth-sweep", *SWEEP, subscribers=[fault])
    assert summary.status == "finished", summary.outcome
    assert steps(store, summary, "rev 1: one revolution at 60°/s") == [1, 2]
    [prompt] = fault_prompts(store, summary)
    assert prompt.data["options"] == ["retry", "abort"]
    [fault_event] = store.events(summary.run, kind="fault")
    assert fault_event.data["type"] == "DeviceFault" and fault_event.data["kind"] == "fault"
    assert tt.called("fault_reset") == 1 and tt.called("enable") == 2  # the engine's reset
    assert 118 <= len(store.sample_rows(summary.run, ["rev 1 (attempt 2)"])) <= 122


# --- the sensor: timeouts and the retry prompt -------------------------------------------

def _answer(answer: str, before: Callable[[], object] = lambda: None) -> AutoOperator:
    def on_fault(data: Any) -> str:
        before()
        return answer
    return AutoOperator({"fault": on_fault})


def test_a_stalled_stream_asks_the_operator_and_a_retry_finishes_the_run(store) -> None:
    fb, seen = fake_bench(), Recorder()
    stall = when_recorded("spin", 10, fb.sensor.stall)
    summary = run_on(fb, store, "drilling-sim", *DRILL, subscribers=[stall, seen],
                     operator=_answer("retry", fb.sensor.unstall))
    assert summary.status == "finished", summary.outcome
    [fault] = seen.of(rec.Faulted)
    assert (fault.error_type, fault.error_kind, fault.attempt) == ("StreamTimeout", "timeout", 1)
    [prompt] = [p for p in seen.of(rec.Prompted) if p.prompt_kind == "fault"]
    assert prompt.options == ("retry", "abort")
    assert [r.attempt for r in seen.of(rec.Recovered)] == [2]
    assert steps(store, summary, "record 2 s at rate") == [1, 2]
    assert fb.sensor.stats["frames_lost"] > 0
    # the retry spins up again and records apart from the partial first attempt
    assert len(store.sample_rows(summary.run, ["spin (attempt 2)"])) >= 40
    assert len(store.sample_rows(summary.run, ["spin"])) < 40


def test_a_stalled_stream_answered_with_abort_fails_the_step(store: Store) -> None:
    fb = fake_bench()
    stall = when_recorded("spin", 10, fb.sensor.stall)
    summary = run_on(fb, store, "drilling-sim", *DRILL, subscribers=[stall],
                     operator=_answer("abort"))
    assert summary.status == "failed"
    assert summary.outcome.startswith("step failed: record 2 s at rate: ")
    assert "samples of 'spin' within 13.0 s" in summary.outcome  # the StreamTimeout
    assert len(fault_prompts(store, summary)) == 1
    assert steps(store, summary, "record 2 s at rate") == [1]
    assert fb.turntable.at_rest()


def test_a_sensor_timeout_from_the_stream_gives_the_retry_prompt(store: Store) -> None:
    fb = fake_bench()
    timeout = when_recorded("spin", 10, lambda: fb.sensor.fail_next(
        "get_samples", SensorTimeout("no frames from the fake sub")))
    summary = run_on(fb, store, "drilling-sim", *DRILL, subscribers=[timeout],
                     operator=_answer("abort"))
    assert summary.status == "failed"
    assert summary.outcome == "step failed: record 2 s at rate: no frames from the fake sub"
    [prompt] = fault_prompts(store, summary)
    assert prompt.data["options"] == ["retry", "abort"]
    [fault] = store.events(summary.run, kind="fault")
    assert fault.data == {"type": "SensorTimeout", "kind": "timeout", "attempt": 1}


def test_a_sensor_timeout_from_the_stream_can_be_retried(store: Store) -> None:
    fb = fake_bench()
    timeout = when_recorded("spin", 10, lambda: fb.sensor.fail_next(
        "get_samples", SensorTimeout("no frames from the fake sub")))
    summary = run_on(fb, store, "drilling-sim", *DRILL, subscribers=[timeout],
                     operator=_answer("retry"))
    assert summary.status == "finished", summary.outcome


def test_a_lost_sensor_link_leaves_no_poller_running(store: Store) -> None:
    fb = fake_bench()
    lost = when_recorded("spin", 10, lambda: fb.sensor.fail_at(
        fb.clock.now(), SensorLinkLost("cable pulled"), method=None, sticky=True))
    procedure = get_procedure("drilling-sim")
    summary = run_procedure(procedure, procedure.resolve(list(DRILL)), store=store,
                            devices=fb.devices, operator=AutoOperator(), config=CONFIG,
                            reference=REFERENCE, subscribers=[lost])
    polling = fb.devices.recorder._thread is not None
    fb.stop_threads()
    assert summary.status == "failed" and summary.outcome == "lost link: cable pulled"
    assert not polling


# --- verification: the stored verdict, the calibration lookup, the exit code ------------

class StubCalibration(Procedure):
    """A finished "multi-position" run whose auto result is a given K and b."""

    name = "multi-position"
    version = "test"
    summary = "records a given calibration"

    def __init__(self, K: np.ndarray, b: np.ndarray) -> None:
        self.K, self.b = K, b

    def run(self, ctx: Any, params: dict[str, Any]) -> None:
        ctx.record_result(CalibrationResult(
            "auto", "full", self.K, self.b, FIELD_UT, DIP_DEG, {"field_error_rms_uT": 0.0},
            Observability(True, 12, 1.0), 0.0, 0, None))


def calibrate(store: Store, serial: str = "FAKE-0001", scale: float = 1.0) -> str:
    """A stored calibration of the sub ``serial``: the fake's truth, K scaled by ``scale``."""
    summary = run_on(fake_bench(serial=serial), store, StubCalibration(TRUE_K * scale, TRUE_B))
    assert summary.status == "finished", summary.outcome
    return summary.run.uid


VERIFY = ("tilts_deg=90", "azimuths_deg=0,90,180,270", "samples_per_station=5")  # 4 stations


@pytest.mark.parametrize(("scale", "verdict"), [(1.0, "pass"), (1.05, "fail")])
def test_a_verification_stores_its_verdict_apart_from_how_it_ended(store, scale, verdict):
    source = calibrate(store, scale=scale)
    summary = run_on(fake_bench(seed=1), store, "verification", *VERIFY)
    assert summary.status == "finished", summary.outcome
    assert summary.verdict == verdict and summary.results["verdict"] == verdict
    assert summary.results["calibration_run"] == source
    stored = store.get_run(summary.run.uid)
    assert (stored.status, stored.verdict) == ("finished", verdict)
    assert stored.state == f"finished {verdict.upper()}"
    measurements = store.measurements(summary.run)
    assert len(measurements) == 4 * 4
    failed = {m.name for m in measurements if m.verdict == "fail"}
    if verdict == "pass":
        assert not failed
    else:  # a 5 % scale error: the total field is 2.5 µT off (limit 300 nT)
        assert "total field error" in failed
        assert all(abs(m.value) > 2000 for m in measurements if m.name == "total field error")


@pytest.mark.parametrize(("scale", "code"), [(1.0, 0), (1.05, 1)])
def test_the_cli_exits_1_for_a_failed_verification(tmp_path, monkeypatch, capsys, scale, code):
    path = tmp_path / "cli.sqlite"
    with Store.open(path) as store:
        calibrate(store, scale=scale)

    def execute(procedure: Any, params: Any, store: Store, config: Any, reference: Any,
                *args: Any, **kwargs: Any) -> RunSummary:  # the bench: fakes, not the sim
        return run_procedure(procedure, params, store=store, devices=fake_bench().devices,
                             operator=AutoOperator(), config=config, reference=reference,
                             operator_name="test")

    config = tmp_path / "bench.toml"
    config.write_text(f'[store]\npath = "{path}"\n[reference]\nsource = "survey"\n'
                      f"field_uT = {FIELD_UT}\ndip_deg = {DIP_DEG}\ndeclination_deg = 0.0\n")
    monkeypatch.setattr(runner, "execute", execute)
    args = argparse.Namespace(config=config, procedure="verification", set=list(VERIFY),
                              sim=False, scenario=None, speed=None, interactive=False,
                              lockstep=False, operator="test")
    assert runner.run_from_cli(args) == code
    assert f"finished {'PASS' if code == 0 else 'FAIL'}" in capsys.readouterr().out
    with Store.open(path) as store:
        [run] = [r for r in store.list_runs() if r.procedure == "verification"]
        assert run.state == f"finished {'PASS' if code == 0 else 'FAIL'}"


class LookUp(Procedure):
    """Looks up a calibration from inside a run and keeps what happened."""

    name = "look-up"
    version = "test"
    summary = "ctx.find_calibration mid-run"

    class Parameters(procedure.Parameters):
        calibration: str = Field("", description="run to look up")


    def run(self, ctx: Any, params: dict[str, Any]) -> None:
        try:
            self.found: Any = ctx.find_calibration(sensor=ctx.sensor_serial,
                                                   run=params["calibration"] or None)
        except UserInputError as exc:
            self.found = exc


def test_a_calibration_of_another_sub_is_refused(store: Store) -> None:
    other = calibrate(store, serial="OTHER-7")
    fb = fake_bench(serial="FAKE-0001")
    latest = ("no finished multi-position run of sub FAKE-0001 to verify; run "
              "multi-position first or give --set calibration=RUN")
    given = (f"run {other} calibrated sub OTHER-7, but sub FAKE-0001 is on the bench; "
             "give a run of this sub")
    # verification checks it before the run is recorded and before anything moves
    with pytest.raises(UserInputError) as refused:
        run_on(fb, store, "verification", *VERIFY)
    assert str(refused.value) == latest
    with pytest.raises(UserInputError) as refused:
        run_on(fb, store, "verification", f"calibration={other}", *VERIFY)
    assert str(refused.value) == given
    assert [r.procedure for r in store.list_runs()] == ["multi-position"]
    assert fb.turntable.calls == [] or {m for _, m in fb.turntable.calls} == {"identity"}
    # and so does the run context, inside a run
    for overrides, message in (((), latest), ((f"calibration={other}",), given)):
        procedure = LookUp()
        summary = run_on(fake_bench(serial="FAKE-0001"), store, procedure, *overrides)
        assert summary.status == "finished", summary.outcome
        assert isinstance(procedure.found, UserInputError) and str(procedure.found) == message
    mine = calibrate(store, serial="FAKE-0001")
    procedure = LookUp()
    run_on(fake_bench(serial="FAKE-0001"), store, procedure, f"calibration={mine}")
    assert procedure.found.run == mine and procedure.found.sensor_serial == "FAKE-0001"
    np.testing.assert_allclose(procedure.found.K, TRUE_K)


def test_a_run_leaves_no_thread_on_the_clock(store: Store) -> None:
    fb = fake_bench()
    procedure = get_procedure("drilling-sim")
    summary = run_procedure(procedure, procedure.resolve(list(DRILL)), store=store,
                            devices=fb.devices, operator=AutoOperator(), config=CONFIG,
                            reference=REFERENCE)
    assert summary.status == "finished", summary.outcome
    assert isinstance(fb.clock, LockstepClock)
    assert not fb.clock._actors  # the poller and the acquisition have ended


def test_outcomes_name_what_happened_not_the_exception_class() -> None:
    from bench.run.engine import StepFailed, classify
    from drivers.turntable_errors import DeviceFault, MotionAborted

    outcomes = [classify(MotionAborted(Axis.OUTER, "in position", "stopped"))[1],
                classify(StepFailed("spin: stalled"))[1],
                classify(DeviceFault(3, Axis.INNER, "following error"))[1]]
    assert outcomes[0] == "device fault: outer: gave up waiting for in position: stopped"
    assert outcomes[1] == "step failed: spin: stalled"
    assert outcomes[2].startswith("device fault on inner")
    assert not any(name in text for text in outcomes
                   for name in ("MotionAborted", "StepFailed", "DeviceFault", "fault_reset()"))


def test_a_sample_belongs_to_the_segment_of_its_sampling_not_of_its_arrival() -> None:
    """Frames sampled before a segment starts but delivered after it (buffered on a busy
    link, e.g. while the table still moved) stay out of it."""
    fb = fake_bench(rate_hz=20)
    out: list = []
    with acting(fb.clock):
        fb.sensor.delay(1.0, 3.0)  # sampled in [1 s, 3 s), all arrive at 3 s
        acq = Acquisition(fb.sensor, fb.devices.recorder, 20, fb.clock)
        acq.start(out.extend)
        try:
            fb.clock.sleep(2.0)
            acq.set_segment("station")  # from 2 s: what is sampled from now on
            acq.wait_samples("station", 40, 30.0)
        finally:
            acq.stop()
            fb.stop_threads()
    sampled = {s.seq: s.device_time_s - SUB_CLOCK0_S for s in out}
    late = [s for s in out if 1.0 <= sampled[s.seq] < 1.99]
    assert len(late) == 20 and all(s.host_time_s == 3.0 for s in late)  # they came late
    assert all(s.segment is None for s in late)
    assert all(s.segment == "station" for s in out if sampled[s.seq] > 2.01)
