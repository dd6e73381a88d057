"""bench.store: every record round-trips, samples survive a kill -9 up to the last commit,
and the writer commits on its own within a second.

Samples come from the synthetic data sets so that an exported CSV passes the unit checks of
``load_csv``.  Timing tests poll with a bound instead of sleeping a fixed time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers.store_content import made_result, new_run, rows_of, write

from bench import __version__
from bench.calibration.api import CalibrationResult
from bench.errors import UserInputError
from bench.outcomes import Measurement
from bench.reference.samples import load_csv
from bench.store import (
    INTERRUPTED_OUTCOME,
    Store,
    StoredResult,
    StoreError,
    default_store_path,
)
from sim_drivers.datasets import full_attitude

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def path(tmp_path: Path) -> Path:
    return tmp_path / "data" / "magbench.sqlite"


@pytest.fixture
def store(path: Path):
    with Store.open(path, actor="tester") as s:
        yield s


def wait_for(condition: Callable[[], bool], timeout_s: float) -> float:
    """Seconds until ``condition()`` held; fails the test after ``timeout_s``."""
    start = time.monotonic()
    while not condition():
        assert time.monotonic() - start < timeout_s, f"not within {timeout_s} s"
        time.sleep(0.01)
    return time.monotonic() - start


# --- the file ----------------------------------------------------------------------------
def test_open_creates_the_folders_and_uses_wal(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "store.sqlite"
    with Store.open(path) as store:
        assert path.is_file()
        conn = store._conn
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    other = sqlite3.connect(path)
    assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # kept in the file
    other.close()


def test_default_path_is_under_the_working_folder(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    assert default_store_path() == Path("magbench-data/magbench.sqlite")
    monkeypatch.chdir(tmp_path)
    Store.open().close()
    assert (tmp_path / "magbench-data" / "magbench.sqlite").is_file()


def test_a_folder_is_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(UserInputError, match="is a folder"):
        Store.open(tmp_path)


# --- runs --------------------------------------------------------------------------------
def test_a_run_records_who_what_and_where(store: Store) -> None:
    ref = new_run(store)
    run = store.get_run(ref.uid)
    assert (run.id, run.uid) == (ref.id, ref.uid)
    assert (run.procedure, run.procedure_version, run.operator) == ("multi-position", "2",
                                                                     "alice")
    assert run.parameters == {"rate_deg_s": 10.0, "tilts": [0, 30]}
    assert run.bench_config == {"station": {"name": "bay 1"}}
    assert run.devices["sensor"] == {"serial": "SN-123", "firmware": "4.2"}
    assert run.software_version == __version__
    assert (run.status, run.outcome, run.ended_at) == ("running", None, None)
    assert (run.pid, run.hostname, run.sample_count) == (os.getpid(), socket.gethostname(), 0)
    assert run.started_at.endswith("+00:00")


def test_uids_are_typeable_and_count_up_within_a_day(store: Store) -> None:
    refs = [new_run(store) for _ in range(3)]
    day = refs[0].uid[2:10]
    assert [r.uid for r in refs] == [f"R-{day}-000{i}" for i in (1, 2, 3)]
    assert re.fullmatch(r"R-20\d{6}-0001", refs[0].uid)


def test_a_run_is_found_by_id_digits_or_uid(store: Store) -> None:
    new_run(store)
    ref = new_run(store)
    for key in (ref.id, str(ref.id), f" {ref.id} ", ref.uid, ref.uid.lower(), ref):
        assert store.get_run(key).uid == ref.uid


def test_an_unknown_run_is_a_clear_user_error(store: Store) -> None:
    new_run(store)
    with pytest.raises(UserInputError) as info:
        store.get_run("r-20990101-0001")
    assert str(info.value) == "no run R-20990101-0001; `magbench runs` lists them"
    with pytest.raises(UserInputError, match=r"^no run 99; `magbench runs` lists them$"):
        store.get_run(99)
    with pytest.raises(UserInputError, match=r"^no run 99999999999999999999999; "):
        store.get_run("99999999999999999999999")  # beyond SQLite's integers
    with pytest.raises(UserInputError, match="no run 99"):
        store.samples(99)


def test_list_runs_newest_first_with_sample_counts(store: Store) -> None:
    data = full_attitude(n=40).samples
    refs = [new_run(store, p) for p in ("a", "b", "c")]
    write(store, refs[1], rows_of(data))
    listed = store.list_runs()
    assert [r.uid for r in listed] == [r.uid for r in reversed(refs)]
    assert [r.sample_count for r in listed] == [0, 40, 0]
    assert [r.uid for r in store.list_runs(limit=2)] == [refs[2].uid, refs[1].uid]
    store.finish_run(refs[0], "finished", "completed")
    assert store.latest_run("a", "finished").uid == refs[0].uid
    assert store.latest_run("b", "finished") is None
    assert store.latest_run().uid == refs[2].uid
    assert store.latest_run("a", "finished", sensor_serial="SN-123").uid == refs[0].uid
    assert store.latest_run("a", "finished", sensor_serial="SN-999") is None


def test_finish_records_the_end_once(store: Store) -> None:
    ref = new_run(store)
    store.finish_run(ref, "aborted", "operator abort: magnet on the bench")
    run = store.get_run(ref)
    assert (run.status, run.outcome) == ("aborted", "operator abort: magnet on the bench")
    assert run.ended_at is not None and run.ended_at >= run.started_at
    with pytest.raises(UserInputError, match=r"already ended \(aborted: operator abort"):
        store.finish_run(ref, "finished", "completed")
    assert store.get_run(ref).status == "aborted"
    with pytest.raises(ValueError, match="status must be one of"):
        store.finish_run(new_run(store), "interrupted", "no")


def test_finishing_a_run_commits_its_buffered_samples(store: Store) -> None:
    ref = new_run(store)
    writer = store.sample_writer(ref, max_delay_s=60.0, max_rows=10**6)
    writer.add(rows_of(full_attitude(n=40).samples))
    store.finish_run(ref, "finished", "completed")
    assert store.get_run(ref).sample_count == 40
    with pytest.raises(StoreError, match="closed"):
        writer.add(rows_of(full_attitude(n=1).samples))
    with pytest.raises(UserInputError, match="has ended"):
        store.sample_writer(ref)


# --- samples -----------------------------------------------------------------------------
def test_samples_round_trip_with_segments(store: Store) -> None:
    data = full_attitude(n=60).samples
    first, second = rows_of(data.subset(np.arange(60) < 30), "rev 1"), \
        rows_of(data.subset(np.arange(60) >= 30), "tilt 30 roll 90", seq0=30)
    ref = new_run(store)
    write(store, ref, first + second)
    assert store.sample_rows(ref) == first + second
    got = store.samples(ref)
    assert np.array_equal(got.t_s, data.t_s) and np.array_equal(got.g, data.g)
    assert np.array_equal(got.m, data.m)
    assert np.array_equal(got.temp_c, [r.temp_c for r in first + second])
    assert store.segments(ref) == ["rev 1", "tilt 30 roll 90"]
    assert store.sample_rows(ref, "tilt 30 roll 90") == second
    assert len(store.samples(ref, ["rev 1", "tilt 30 roll 90"])) == 60
    assert len(store.samples(ref, [])) == 0


def test_an_optional_column_missing_on_any_row_is_left_out(store: Store) -> None:
    rows = rows_of(full_attitude(n=40).samples)
    rows[7] = rows[7]._replace(temp_c=None)
    rows[8] = rows[8]._replace(outer_deg=float("nan"))
    ref = new_run(store)
    write(store, ref, rows)
    got = store.samples(ref)
    assert got.temp_c is None and got.outer_deg is None
    assert np.array_equal(got.inner_deg, [30.0] * 40)


def test_a_non_finite_reading_is_refused_before_it_is_buffered(store: Store) -> None:
    ref = new_run(store)
    good = rows_of(full_attitude(n=3).samples)
    with store.sample_writer(ref) as writer:
        with pytest.raises(ValueError, match="seq=1: non-finite"):
            writer.add([good[0], good[1]._replace(m_uT=(float("nan"), 0.0, 0.0)), good[2]])
        writer.add(good[2])
    assert [r.seq for r in store.sample_rows(ref)] == [2]


@pytest.mark.realtime  # the commit delay in wall time is the point
def test_samples_are_committed_within_a_second_without_flush(store: Store, path: Path) -> None:
    ref = new_run(store)
    writer = store.sample_writer(ref)  # defaults: the engine's settings
    writer.add(rows_of(full_attitude(n=10).samples))
    with Store.open(path) as other:  # a second connection sees only committed rows
        seen = wait_for(lambda: other.get_run(ref.id).sample_count == 10, timeout_s=1.5)
    assert seen < 1.0
    writer.close()


@pytest.mark.realtime  # the commit delay in wall time is the point
def test_a_full_buffer_is_committed_at_once(store: Store, path: Path) -> None:
    ref = new_run(store)
    writer = store.sample_writer(ref, max_delay_s=60.0, max_rows=50)
    rows = rows_of(full_attitude(n=50).samples)
    with Store.open(path) as other:
        writer.add(rows[:49])
        time.sleep(0.3)
        assert other.get_run(ref.id).sample_count == 0  # below max_rows, long before due
        writer.add(rows[49])
        wait_for(lambda: other.get_run(ref.id).sample_count == 50, timeout_s=1.0)
    writer.close()
    assert writer.stats.commits == 1 and writer.stats.rows_committed == 50


def test_a_failed_commit_is_reported_and_its_rows_retried(store: Store,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    ref = new_run(store)
    insert = store._insert_samples

    def broken(run: object, rows: list) -> None:
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(store, "_insert_samples", broken)
    writer = store.sample_writer(ref, max_delay_s=0.05)
    rows = rows_of(full_attitude(n=20).samples)
    writer.add(rows[:10])
    wait_for(lambda: writer._error is not None, timeout_s=30.0)  # only a hang fails
    with pytest.raises(StoreError, match="disk I/O error"):
        writer.add(rows[10:])
    with pytest.raises(StoreError, match="disk I/O error"):
        writer.flush()
    monkeypatch.setattr(store, "_insert_samples", insert)  # the disk is back
    wait_for(lambda: writer._error is None, timeout_s=30.0)
    writer.add(rows[10:])
    writer.close()
    assert store.sample_rows(ref) == rows  # each row once, in order


def test_a_writer_thread_and_main_thread_events_together(store: Store) -> None:
    ref = new_run(store)
    rows = rows_of(full_attitude(n=3000).samples)
    errors: list[BaseException] = []
    writer = store.sample_writer(ref, max_delay_s=0.02, max_rows=100)

    def acquire() -> None:
        try:
            for row in rows:
                writer.add(row)
        except BaseException as exc:  # reported below
            errors.append(exc)

    reader = threading.Thread(target=acquire)
    reader.start()
    for i in range(300):
        store.add_event(ref, "step", f"step {i}", {"i": i})
        if i % 50 == 0:
            store.list_runs()
    reader.join()
    writer.close()
    assert errors == []
    assert store.sample_rows(ref) == rows
    assert [e.data["i"] for e in store.events(ref)] == list(range(300))
    assert writer.stats.commits > 1


# --- kill -9 ------------------------------------------------------------------------------
CHILD = """
import math, sys, time
from bench.ports import Sample
from bench.store import Store
store = Store.open(sys.argv[1])
run = store.create_run("kill-test", "1", {}, {}, {}, "ci")
writer = store.sample_writer(run)
print(run.id, flush=True)
i = 0
while True:
    a = 0.05 * i
    writer.add(Sample(time.time(), 0.01 * i, i, (0.0, 0.1 * math.sin(a), 9.8),
                      (40 * math.cos(a), 40 * math.sin(a), 30.0), segment="rev 1"))
    i += 1
    time.sleep(0.005)  # 200 rows/s: max_rows alone would commit only every 5 s
"""


@pytest.mark.realtime
@pytest.mark.subprocess
def test_a_killed_run_is_marked_interrupted_and_keeps_its_samples(path: Path) -> None:
    path.parent.mkdir(parents=True)
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=REPO,
                             stdout=subprocess.PIPE, text=True)
    try:
        run_id = int(child.stdout.readline())
        with Store.open(path) as watcher:
            wait_for(lambda: watcher.get_run(run_id).sample_count >= 100, timeout_s=4.0)
        time.sleep(1.2)  # longer than the commit interval, so the bound below can fail
        killed_at = time.time()
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
        child.stdout.close()
    with Store.open(path) as store:
        assert store.get_run(run_id).status == "running"
        marked = store.mark_interrupted()
        assert [r.id for r in marked] == [run_id]
        run = store.get_run(run_id)
        assert (run.status, run.outcome) == ("interrupted", INTERRUPTED_OUTCOME)
        assert store.audit(run_id)[-1].action == "run.interrupted"
        assert store.mark_interrupted() == []
        rows = store.sample_rows(run_id)
        assert [r.seq for r in rows] == list(range(len(rows)))  # whole commits, in order
        assert killed_at - 1.0 <= rows[-1].host_time_s <= killed_at
        samples = store.samples(run_id)
        assert len(samples) == len(rows)
        out = path.parent / "killed.csv"
        assert store.export_csv(run_id, out) == len(rows)
        assert np.array_equal(load_csv(out).m, samples.m)


@pytest.mark.subprocess
def test_only_runs_whose_process_is_gone_are_marked(store: Store, path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    zombie = subprocess.Popen(["sleep", "30"])  # killed, and not reaped until the end
    zombie.send_signal(signal.SIGKILL)
    stat = Path(f"/proc/{zombie.pid}/stat")
    wait_for(lambda: stat.read_text().rsplit(")", 1)[1].split()[0] == "Z", timeout_s=2.0)
    live, dead, unreaped, reused, remote = (new_run(store) for _ in range(5))
    raw = sqlite3.connect(path)
    with raw:
        raw.execute("UPDATE runs SET pid=? WHERE id=?", (int(done.stdout), dead.id))
        raw.execute("UPDATE runs SET pid=?, process_start=NULL WHERE id=?",
                    (zombie.pid, unreaped.id))
        raw.execute("UPDATE runs SET process_start='another boot:1' WHERE id=?", (reused.id,))
        raw.execute("UPDATE runs SET hostname='bench-pc-2', pid=1 WHERE id=?", (remote.id,))
    raw.close()
    try:
        assert store.mark_interrupted() == [dead, unreaped, reused]
    finally:
        zombie.wait()
    assert store.get_run(live).status == "running"
    assert store.get_run(remote).status == "running"
    assert store.mark_interrupted(include_other_hosts=True) == [remote]


# --- events, results, measurements, audit -------------------------------------------------
def test_events_and_log_lines_round_trip(store: Store) -> None:
    ref = new_run(store)
    store.add_event(ref, "prompt", "turn the sub to the scribe line", {"kind": "info"})
    store.add_event(ref, "answer", "done")
    store.add_log(ref, "WARNING", "sensor frame gap", {"missing": 3})
    events = store.events(ref)
    assert [(e.kind, e.level, e.message, e.data) for e in events] == [
        ("prompt", None, "turn the sub to the scribe line", {"kind": "info"}),
        ("answer", None, "done", None),
        ("log", "warning", "sensor frame gap", {"missing": 3})]
    assert [e.message for e in store.events(ref, kind="log")] == ["sensor frame gap"]
    with pytest.raises(ValueError, match="event kind"):
        store.add_event(ref, "stepp", "typo")
    with pytest.raises(ValueError, match="needs a level"):
        store.add_event(ref, "log", "no level")


def test_a_result_round_trips_every_field(store: Store) -> None:
    names = {f.name for f in dataclasses.fields(CalibrationResult)}
    assert names <= {f.name for f in dataclasses.fields(StoredResult)}, \
        "CalibrationResult grew a field the store does not keep"
    ref = new_run(store)
    original = made_result()
    result_id = store.add_result(ref, original)
    [stored] = store.results(ref)
    assert (stored.id, stored.run_id) == (result_id, ref.id)
    back = stored.to_result()
    for name in names - {"observability"}:
        a, b = getattr(back, name), getattr(original, name)
        assert np.array_equal(a, b) if isinstance(b, np.ndarray) else a == b, name
    assert back.observability.to_dict() == original.observability.to_dict()
    assert np.array_equal(back.observability.rotation_axis, [0.0, 0.0, 1.0])
    assert back.observability.condition == float("inf")


def test_a_real_solver_result_round_trips(store: Store) -> None:
    from bench.calibration import calibrate

    data = full_attitude(n=200, seed=3)
    result = calibrate(data.samples, "lm", field_uT=data.field_uT, dip_deg=data.dip_deg)
    ref = new_run(store)
    store.add_result(ref, result)
    assert store.results(ref)[0].to_result().to_json() == result.to_json()


def test_measurements_are_stored_as_taken(store: Store) -> None:
    ref = new_run(store)
    store.add_measurement(ref, Measurement("total field error", 0.12, "uT", -0.3, 0.3, "pass",
                                           "inc 90 az 0"))
    store.add_measurement(ref, Measurement("dip error", 0.31, "deg", None, 0.25, "fail", None))
    got = store.measurements(ref)
    assert [(m.name, m.value, m.unit, m.low, m.high, m.verdict, m.station) for m in got] == [
        ("total field error", 0.12, "uT", -0.3, 0.3, "pass", "inc 90 az 0"),
        ("dip error", 0.31, "deg", None, 0.25, "fail", None)]
    with pytest.raises(ValueError, match="verdict"):
        store.add_measurement(ref, Measurement("x", 1.0, "uT", 0, 2, "ok", None))
    with pytest.raises(ValueError, match="not a finite number"):
        store.add_measurement(ref, Measurement("x", float("nan"), "uT", 0, 2, "fail", None))


def test_the_audit_trail_follows_the_run(store: Store, tmp_path: Path) -> None:
    ref = new_run(store)
    write(store, ref, rows_of(full_attitude(n=40).samples))
    store.add_result(ref, made_result())
    out = tmp_path / "run.csv"
    store.export_csv(ref, out)
    store.finish_run(ref, "finished", "completed")
    entries = store.audit(ref)
    assert [e.action for e in entries] == ["run.start", "result.add", "export.csv", "run.end"]
    assert entries[0].actor == "alice" and entries[-1].actor == "tester"
    assert entries[2].detail["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    assert entries[2].detail["rows"] == 40
    assert entries[3].detail == {"status": "finished", "outcome": "completed", "verdict": "none",
                                 "sealed_by": None}
    assert [e.action for e in store.audit()] == ["store.create"] + [e.action for e in entries]


def test_records_cannot_be_changed_afterwards(store: Store, path: Path) -> None:
    ref = new_run(store)
    write(store, ref, rows_of(full_attitude(n=5).samples))
    store.add_event(ref, "info", "x")
    store.finish_run(ref, "finished", "completed")
    raw = sqlite3.connect(path)
    for sql in ("UPDATE samples SET mx = 0", "DELETE FROM events", "DELETE FROM audit"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            raw.execute(sql)
    with pytest.raises(sqlite3.DatabaseError, match="ended run cannot be changed"):
        raw.execute("UPDATE runs SET status = 'running'")
    raw.close()


# --- export -------------------------------------------------------------------------------
def test_export_writes_what_calibrate_reads(store: Store, tmp_path: Path) -> None:
    ref = new_run(store)
    write(store, ref, rows_of(full_attitude(n=80).samples, "rev 1"))
    out = tmp_path / "run.csv"
    assert store.export_csv(ref.uid, out) == 80
    stored, loaded = store.samples(ref), load_csv(out)
    assert out.read_text().splitlines()[0] == \
        "t_s,gx,gy,gz,mx,my,mz,temp_c,outer_deg,inner_deg,pair_bound_s"
    for name in ("t_s", "g", "m", "temp_c", "outer_deg", "inner_deg"):
        assert np.array_equal(getattr(loaded, name), getattr(stored, name)), name


def test_export_refuses_a_run_without_samples(store: Store, tmp_path: Path) -> None:
    ref = new_run(store)
    with pytest.raises(UserInputError, match=r"has no samples; nothing to export"):
        store.export_csv(ref, tmp_path / "x.csv")
    write(store, ref, rows_of(full_attitude(n=40).samples, "rev 1"))
    with pytest.raises(UserInputError, match=r"segment\(s\) 'rev 9' \(its segments: rev 1\)"):
        store.export_csv(ref, tmp_path / "x.csv", "rev 9")
    with pytest.raises(UserInputError, match="cannot write the CSV"):
        store.export_csv(ref, tmp_path / "no such folder" / "x.csv")
    assert not (tmp_path / "x.csv").exists()
    assert "export.csv" not in [e.action for e in store.audit(ref)]
