"""The sync through faults: each ends with the lab copy equal to the journal table by
table, nothing twice, and the chain check agreeing on both."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import psycopg
import pytest
from helpers.lab_bench import (
    a_ca_file,
    assert_lab_equals_journal,
    past_the_guard,
    record_run,
    test_sealer,
    write_config,
)

from bench.app import cli
from bench.app.sync_commands import sync_once
from bench.config import load_config
from bench.errors import LabConflict, LabUnreachable
from bench.integrity.verification import verify_run
from bench.lab.reader import LabStore, stations
from bench.store import Store

pytestmark = pytest.mark.postgres
SAMPLES, CHUNK = 2500, 500  # the first run goes over in several sample chunks


@pytest.fixture
def bench(tmp_path: Path, lab_url: str) -> dict[str, Any]:
    path = tmp_path / "b2.sqlite"
    sealer = test_sealer()
    with Store.open(path) as store:
        uids = [record_run(store, SAMPLES, sealer=sealer), record_run(store, 40, sealer=sealer)]
        store_uid = store.store_uid()
    config = write_config(tmp_path, path, "B2", lab_url)
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    return {"config": config, "path": path, "uids": uids, "store_uid": store_uid,
            "url": lab_url, "sealer": sealer}


def _cfg(bench: dict[str, Any]) -> Any:
    return load_config(bench["config"])


def assert_whole(bench: dict[str, Any]) -> None:
    """Equal to the journal, one arrival a run, and the chain check the same on both."""
    with psycopg.connect(bench["url"]) as conn:
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])
        [(arrivals,)] = conn.execute("SELECT count(*) FROM arrivals").fetchall()
        assert arrivals == len(bench["uids"])
        [station] = stations(conn, "B2")
        lab = LabStore(conn, station)
        with Store.open(bench["path"]) as store:
            for uid in bench["uids"]:
                here, there = verify_run(store, uid), verify_run(lab, uid)
                assert (here.state, here.records, here.head) == \
                    (there.state, there.records, there.head) and here.state == "sealed"


def _arrived(url: str) -> int:
    with psycopg.connect(url) as conn:
        return conn.execute("SELECT count(*) FROM arrivals").fetchone()[0]


KILL_AFTER_FIRST_SAMPLE_CHUNK = """
import os, signal, sys
from bench.app.sync_commands import sync_once
from bench.config import load_config

def kill(table, rows):
    if table == "samples":
        os.kill(os.getpid(), signal.SIGKILL)

sync_once(load_config(sys.argv[1]), chunk_rows=int(sys.argv[2]), on_chunk=kill)
"""


@pytest.mark.subprocess
def test_a_sync_killed_after_its_first_chunk_is_redone_whole(bench) -> None:
    done = subprocess.run([sys.executable, "-c", KILL_AFTER_FIRST_SAMPLE_CHUNK,
                           str(bench["config"]), str(CHUNK)], capture_output=True)
    assert done.returncode == -9
    with psycopg.connect(bench["url"]) as conn:
        [(n,)] = conn.execute("SELECT count(*) FROM samples").fetchall()
        assert n == CHUNK and _arrived(bench["url"]) == 0  # half a run: not shown
    before = _lab_rows(bench["url"])
    report = sync_once(_cfg(bench), chunk_rows=CHUNK)
    assert report.rows_inserted == _lab_rows(bench["url"]) - before  # none went in twice
    assert report.rows_sent - report.rows_inserted >= before  # what went in was sent again
    assert_whole(bench)


def _lab_rows(url: str) -> int:
    from bench.lab.schema import MIRRORED

    with psycopg.connect(url) as conn:
        return sum(conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in MIRRORED)


@pytest.mark.subprocess
def test_the_postmaster_stopped_immediately_mid_sync_then_restarted(bench, pg) -> None:
    def crash(table: str, rows: int) -> None:
        if table == "samples":
            pg.stop_immediate()

    with pytest.raises(LabUnreachable, match="lost the lab store"):
        sync_once(_cfg(bench), chunk_rows=CHUNK, on_chunk=crash)
    pg.start()
    sync_once(_cfg(bench), chunk_rows=CHUNK)
    assert_whole(bench)


def test_a_connection_terminated_mid_transaction(bench) -> None:
    def terminate(table: str, rows: int) -> None:
        if table == "samples":
            with psycopg.connect(bench["url"], autocommit=True) as admin:
                admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE "
                              "application_name = 'magbench' AND pid <> pg_backend_pid()")

    with pytest.raises(LabUnreachable):
        sync_once(_cfg(bench), chunk_rows=CHUNK, on_chunk=terminate)
    sync_once(_cfg(bench), chunk_rows=CHUNK)
    assert_whole(bench)


def test_a_run_recorded_while_the_lab_is_unreachable_syncs_later(bench, tmp_path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "down").mkdir()
    down = write_config(tmp_path / "down", bench["path"], "B2",
                        f"postgresql://bench@127.0.0.1:{port}/lab", ca_file=a_ca_file(tmp_path))
    with Store.open(bench["path"]) as store:  # the bench records regardless
        bench["uids"].append(record_run(store, 20, sealer=bench["sealer"]))
    assert cli.main(["sync", "--once", "--config", str(down)]) == 4
    assert cli.main(["sync", "--once", "--config", str(bench["config"])]) == 0
    assert_whole(bench)


@pytest.mark.realtime
def test_a_server_that_accepts_and_never_answers_is_given_up_on(bench, tmp_path,
                                                               capsys) -> None:
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    held: list[socket.socket] = []
    accepting = threading.Thread(target=lambda: held.append(silent.accept()[0]), daemon=True)
    accepting.start()
    (tmp_path / "silent").mkdir()
    config = write_config(tmp_path / "silent", bench["path"], "B2",
                          f"postgresql://bench@127.0.0.1:{silent.getsockname()[1]}/lab",
                          ca_file=a_ca_file(tmp_path))
    start = time.monotonic()
    try:
        assert cli.main(["sync", "--once", "--config", str(config)]) == 4
    finally:
        silent.close()
        for s in held:
            s.close()
    assert time.monotonic() - start < 30  # timeout_s = 3: well before any TCP timeout
    err = capsys.readouterr().err
    assert err.startswith("magbench: lab store unreachable:") and err.count("\n") == 1
    sync_once(_cfg(bench))  # the lab's own server: nothing was lost
    assert_whole(bench)


def test_two_syncs_at_once_give_one_arrival_each_run(bench) -> None:
    errors: list[BaseException] = []

    def sync() -> None:
        try:
            sync_once(_cfg(bench), chunk_rows=CHUNK)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=sync) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert_whole(bench)


def test_an_edited_lab_row_of_a_half_pushed_run_stops_the_sync(bench) -> None:
    def stop(table: str, rows: int) -> None:
        if table == "samples":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sync_once(_cfg(bench), chunk_rows=CHUNK, on_chunk=stop)
    with psycopg.connect(bench["url"], autocommit=True) as conn:
        past_the_guard(conn)
        [(sid,)] = conn.execute("SELECT min(id) FROM samples").fetchall()
        conn.execute("UPDATE samples SET mz = mz + 1e-9 WHERE id = %s", (sid,))
    with pytest.raises(LabConflict, match=rf"^samples \(store_uid {bench['store_uid']}, id "
                                          rf"{sid}\) of station B2: the lab store holds a "
                                          "different row"):
        sync_once(_cfg(bench), chunk_rows=CHUNK)
    assert cli.main(["sync", "--once", "--config", str(bench["config"])]) == 1
    assert _arrived(bench["url"]) == 0


def test_a_copy_of_the_store_that_diverged_is_stopped_by_the_first_differing_row(
        bench, tmp_path) -> None:
    sync_once(_cfg(bench))
    copy = tmp_path / "copy.sqlite"
    copy.write_bytes(bench["path"].read_bytes())
    with Store.open(bench["path"]) as a, Store.open(copy) as b:
        record_run(a, 10)
        record_run(b, 11)  # the same local ids, other rows
    (tmp_path / "copy").mkdir()
    twin = write_config(tmp_path / "copy", copy, "B2", bench["url"])
    sync_once(_cfg(bench))
    with pytest.raises(LabConflict, match=r"^run R-\d{8}-B2-0003 \(store_uid .*, id 3\) of "
                                          r"station B2: the lab's copy ends in another"):
        sync_once(load_config(twin))


def test_bench_clocks_a_day_off_still_arrive_verified(bench, monkeypatch) -> None:
    import datetime as dt

    import bench.store.files as files

    real = files._now
    for days in (1, -1):
        def skewed(days: int = days) -> str:
            t = dt.datetime.fromisoformat(real()) + dt.timedelta(days=days)
            return t.isoformat(timespec="milliseconds")
        for module in ("bench.store.files", "bench.store.runs", "bench.store.run_data"):
            monkeypatch.setattr(f"{module}._now", skewed)
        with Store.open(bench["path"]) as store:
            bench["uids"].append(record_run(store, 15, sealer=bench["sealer"]))
    monkeypatch.undo()
    sync_once(_cfg(bench))
    assert_whole(bench)
