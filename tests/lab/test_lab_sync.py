"""``magbench lab register``, ``sync --once`` and the lab's view, against a real PostgreSQL:
runs arrive whole and verified, exactly once, and the lab copy equals the journal."""

from __future__ import annotations

import json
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
from bench.store import Store

pytestmark = pytest.mark.postgres


@pytest.fixture
def bench(tmp_path: Path, lab_url: str) -> dict[str, Any]:
    """Bench B2: a journal with two sealed runs, one unsealed, one still running;
    registered with a fresh lab store."""
    path = tmp_path / "b2.sqlite"
    sealer = test_sealer()
    with Store.open(path) as store:
        uids = [record_run(store, 120, sealer=sealer), record_run(store, 30, sealer=sealer),
                record_run(store, 10), record_run(store, 5, end=False)]
        store_uid = store.store_uid()
    config = write_config(tmp_path, path, "B2", lab_url)
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    return {"config": config, "path": path, "uids": uids, "store_uid": store_uid,
            "url": lab_url, "sealer": sealer}


def magbench(capsys: Any, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sync_pushes_every_ended_run_whole_and_verified(bench, capsys) -> None:
    code, out, err = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    assert (code, err) == (0, "")
    a, b, c, running = bench["uids"]
    assert f"arrived {a} (sealed)" in out and f"arrived {b} (sealed)" in out
    assert f"arrived {c} (unsealed)" in out and running not in out
    assert "0 pending" in out
    with psycopg.connect(bench["url"]) as conn:
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])


def test_a_second_sync_inserts_nothing_and_one_arrival_stays(bench, capsys) -> None:
    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    code, out, _ = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    assert code == 0 and "synced 0 run(s)" in out and ", 0 new," in out
    with psycopg.connect(bench["url"]) as conn:
        [(n,)] = conn.execute("SELECT count(*) FROM arrivals").fetchall()
        [(beats,)] = conn.execute("SELECT count(*) FROM heartbeats").fetchall()
        assert (n, beats) == (3, 2)
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])


def test_rows_added_after_arrival_follow_and_the_running_run_arrives_once_ended(
        bench, capsys) -> None:
    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    with Store.open(bench["path"]) as store:
        store.export_csv(bench["uids"][0], bench["path"].parent / "a.csv")  # an audit row
        store.finish_run(bench["uids"][3], "aborted", "operator", sealer=bench["sealer"])
    code, out, _ = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    assert code == 0 and f"arrived {bench['uids'][3]} (sealed)" in out
    with psycopg.connect(bench["url"]) as conn:
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])


def test_the_lab_view_lists_and_shows_arrived_runs_with_their_station(bench, capsys) -> None:
    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    code, out, _ = magbench(capsys, "runs", "--station", "all", "--json", "--config",
                            str(bench["config"]))
    doc = json.loads(out)
    assert code == 0 and [r["uid"] for r in doc["runs"]] == bench["uids"][2::-1]
    assert {(r["station_code"], r["store_uid"], r["synced"], r["station"])
            for r in doc["runs"]} == {("B2", bench["store_uid"], True, "Bench B2")}
    code, out, _ = magbench(capsys, "show", bench["uids"][0], "--station", "all",
                            "--config", str(bench["config"]))
    assert code == 0 and "chain intact, sealed by bench test key" in out
    assert "lab store: station B2" in out
    code, _, err = magbench(capsys, "show", bench["uids"][3], "--station", "B2",
                            "--config", str(bench["config"]))
    assert code == 2 and "not synced yet?" in err  # still running: not in the lab


def test_an_edited_lab_row_shows_as_tampered(bench, capsys) -> None:
    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    with psycopg.connect(bench["url"], autocommit=True) as conn:
        past_the_guard(conn)
        conn.execute("UPDATE samples SET mx = mx + 1e-6 WHERE id = (SELECT min(id) FROM "
                     "samples)")
    code, out, _ = magbench(capsys, "show", bench["uids"][0], "--station", "B2",
                            "--config", str(bench["config"]))
    assert code == 0 and "TAMPERED at record" in out


def test_a_copied_store_is_refused(bench, capsys, tmp_path) -> None:
    copy = tmp_path / "copy.sqlite"
    copy.write_bytes(bench["path"].read_bytes())
    b3 = write_config(tmp_path, copy, "B3", bench["url"])
    code, _, err = magbench(capsys, "lab", "register", "--config", str(b3))
    assert code == 2 and "already registered to station B2" in err
    code, _, err = magbench(capsys, "sync", "--once", "--config", str(b3))
    assert code == 1 and "a copied store" in err


def test_a_refused_port_is_exit_4_in_one_line(bench, capsys, tmp_path) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "x").mkdir()
    config = write_config(tmp_path / "x", bench["path"], "B2",
                          f"postgresql://bench@127.0.0.1:{port}/lab",
                          ca_file=a_ca_file(tmp_path))
    code, out, err = magbench(capsys, "sync", "--once", "--config", str(config))
    assert code == 4 and out == "" and err.count("\n") == 1
    assert err.startswith("magbench: lab store unreachable: cannot reach the lab store at "
                          f"postgresql://bench@127.0.0.1:{port}/lab")
    for argv in (["runs", "--station", "all"], ["show", bench["uids"][0], "--station", "B2"]):
        code, out, err = magbench(capsys, *argv, "--config", str(config))
        assert code == 4 and out == "" and err.count("\n") == 1
    code, out, _ = magbench(capsys, "runs", "--config", str(config))  # the journal: no lab
    assert code == 0 and bench["uids"][0] in out


@pytest.mark.subprocess
def test_sync_watch_pushes_a_run_once_it_ends_and_stops_on_sigterm(bench) -> None:
    import signal
    import subprocess
    import sys
    import threading
    import time

    watch = subprocess.Popen([sys.executable, "-m", "bench.app.cli", "sync", "--watch",
                              "--interval", "0.2", "--config", str(bench["config"])],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(watch.stdout), daemon=True)
    reader.start()
    wanted = f"arrived {bench['uids'][3]} (sealed)\n"
    try:
        with Store.open(bench["path"]) as store:
            store.finish_run(bench["uids"][3], "finished", "done", sealer=bench["sealer"])
        deadline = time.monotonic() + 60  # a bound on a hang, not a speed figure
        while wanted not in lines:
            assert watch.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        watch.send_signal(signal.SIGTERM)
        watch.wait(timeout=30)
        reader.join(timeout=30)
    assert watch.returncode == 143
    with psycopg.connect(bench["url"]) as conn:
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])


def test_the_heartbeat_reports_the_bench_its_journal_and_its_key(bench, capsys,
                                                                 tmp_path) -> None:
    from cryptography.hazmat.primitives.serialization import Encoding

    keys = tmp_path / "keys"
    keys.mkdir()
    cert = bench["sealer"].certificate
    (keys / "bench.cert.pem").write_bytes(cert.public_bytes(Encoding.PEM))
    code, _, _ = magbench(capsys, "sync", "--once", "--keys", str(keys), "--config",
                          str(bench["config"]))
    assert code == 0
    with psycopg.connect(bench["url"]) as conn, Store.open(bench["path"]) as store:
        beat = conn.execute("SELECT last_run, pending, key_serial, key_expiry, journal_head, "
                            "bench_time FROM heartbeats").fetchone()
        head = store.audit()[-1].id
    assert beat[:5] == (bench["uids"][3], 0, f"{cert.serial_number:x}",
                        cert.not_valid_after_utc.isoformat(), head)


def test_the_lab_reader_gives_the_journals_records(bench, capsys) -> None:
    import dataclasses

    import numpy as np

    from bench.lab.reader import LabStore, stations
    from reports.run_report import result_json

    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    with psycopg.connect(bench["url"]) as conn, Store.open(bench["path"]) as store:
        [station] = stations(conn, "B2")
        lab = LabStore(conn, station)
        assert lab.store_uid() == store.store_uid()
        for uid in bench["uids"][:3]:
            here, there = store.get_run(uid), lab.get_run(uid)
            assert there == here
            a, b = store.samples(uid), lab.samples(uid, ["rest"])
            for f in dataclasses.fields(a):
                x, y = getattr(a, f.name), getattr(b, f.name)
                assert (x is None and y is None) or np.array_equal(x, y)
            assert lab.sample_rows(uid) == store.sample_rows(uid)
            assert lab.segments(uid) == store.segments(uid) == ["rest"]
            assert lab.events(uid) == store.events(uid)
            assert lab.measurements(uid) == store.measurements(uid)
            assert [result_json(here, r) for r in lab.results(uid)] == \
                [result_json(here, r) for r in store.results(uid)] != []
            assert lab.certificates(uid) == store.certificates(uid) == []


def test_certificates_their_files_and_actions_arrive_with_the_run_or_after_it(bench,
                                                                            capsys) -> None:
    from bench.lab.reader import LabStore, stations

    doc = {"as_left": {"checks": [{"verdict": "pass"}]}, "note": "a certificate's content"}
    files = {"MBL-2026-0001.pdf": b"%PDF-1.7 \x00\xff bytes", "MBL-2026-0001.dcc.xml": b"<x/>"}
    with Store.open(bench["path"]) as store:  # before the run's first sync
        store.add_certificate("MBL-2026-0001", bench["uids"][0], doc, files)
    magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    with Store.open(bench["path"]) as store:  # after it: an approval, another certificate
        store.add_certificate_action("MBL-2026-0001", "approve", None, {"by": "QM"},
                                     {"MBL-2026-0001.signed.pdf": b"%PDF signed"}, "qm")
        store.add_certificate("MBL-2026-0002", bench["uids"][1], doc, files)
    code, _, _ = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    assert code == 0
    with psycopg.connect(bench["url"]) as conn, Store.open(bench["path"]) as store:
        assert_lab_equals_journal(conn, bench["path"], bench["store_uid"])
        [station] = stations(conn, "B2")
        lab = LabStore(conn, station)
        for number in ("MBL-2026-0001", "MBL-2026-0002"):
            assert lab.certificate(number) == store.certificate(number)
        assert lab.certificate("MBL-2026-0001").state == "approved"


def test_while_the_bench_records_a_run_the_sync_works_a_quarter_of_the_time(
        bench, capsys, monkeypatch) -> None:
    """Each chunk is followed by a pause of 3 × its work while a run is in progress in the
    journal (its sample commits come first), and by none once nothing records; the clock
    is a counter here, so the pauses are exact."""
    import re
    import types

    import bench.lab.sync as lab_sync

    ticks = iter(range(10**6))
    slept: list[float] = []
    monkeypatch.setattr(lab_sync, "time", types.SimpleNamespace(
        perf_counter=lambda: float(next(ticks)), sleep=slept.append))
    code, out, _ = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    chunks = int(re.search(r"(\d+) chunks", out).group(1))
    assert code == 0 and chunks > 0
    assert slept == [1.0 / lab_sync.RECORDING_DUTY - 1.0] * chunks
    with Store.open(bench["path"]) as store:  # nothing records any more
        store.finish_run(bench["uids"][3], "aborted", "operator", sealer=bench["sealer"])
    slept.clear()
    code, out, _ = magbench(capsys, "sync", "--once", "--config", str(bench["config"]))
    assert code == 0 and f"arrived {bench['uids'][3]}" in out and slept == []
