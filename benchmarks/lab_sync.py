"""Benchmark: the lab sync (issue 24) against a throwaway PostgreSQL on this machine.

    .venv/bin/python benchmarks/lab_sync.py [--runs 50] [--samples 100000]

1. Throughput: one run of ``--samples`` samples pushed by ``Sync.once`` (rows/s over every
   table the run has).
2. Faults: 2 benches × ``--runs`` runs (each 400 samples, sealed) plus the big run, synced
   by two benches at once while the server is killed twice (``pg_ctl stop -m immediate``,
   restarted a second later) and 5 connections are cut (``pg_terminate_backend``); each
   bench retries until every run arrived.  Then: rows lost (journal rows not in the lab),
   duplicates, and runs whose chain and seal do not verify on the lab copy.
3. Lag: ``magbench sync --watch --interval 1`` (once it is up) beside a bench ending a run
   every 0.4 s; the time from a run's end to its arrival (both on this machine's clock),
   p95.
4. The bench's sample-commit latency: batches of 50 rows flushed through a SampleWriter
   (what the engine does), p95 alone and while ``magbench sync --once`` (a process of its
   own, as in service) pushes a run of ``--samples`` samples from the same journal, three
   times (each into a fresh lab database), alternating with the bench alone.

The server comes from Debian's binaries (``tests/helpers/postgres.py``, the tests'
harness; MAGBENCH_PG_BIN or /usr/lib/postgresql/*/bin).  In service the lab's server is
another machine; here it shares the bench's cores, so for part 4 it runs at
``--server-nice`` (19, like the sync itself; 0 measures it competing with the bench at
equal priority).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from targets import target  # benchmarks/targets.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import psycopg  # noqa: E402
from helpers.lab_bench import record_run, test_sealer, write_config  # noqa: E402
from helpers.postgres import pg_bin, pg_server  # noqa: E402

from bench.app import cli  # noqa: E402
from bench.app.sync_commands import sync_once  # noqa: E402
from bench.config import load_config  # noqa: E402
from bench.errors import LabUnreachable  # noqa: E402
from bench.integrity.verification import verify_run  # noqa: E402
from bench.lab.reader import LabStore, stations  # noqa: E402
from bench.lab.schema import MIRRORED, migrate  # noqa: E402
from bench.ports import Sample  # noqa: E402
from bench.store import Store  # noqa: E402


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def new_bench(folder: Path, code: str, url: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    config = write_config(folder, folder / f"{code}.sqlite", code, url)
    with Store.open(folder / f"{code}.sqlite"):
        pass
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    return config


def sync(config: Path, **options: Any) -> Any:
    return sync_once(load_config(config), **options)


def throughput(folder: Path, url: str, samples: int) -> Path:
    config = new_bench(folder / "big", "BIG", url)
    with Store.open(load_config(config).store.path) as store:
        record_run(store, samples, code="BIG", sealer=test_sealer(), batch=5000)
    report = sync(config)
    rate = report.rows_sent / report.seconds
    print(f"throughput: {report.rows_sent} rows of a {samples}-sample run in "
          f"{report.seconds:.2f} s ({report.chunks} chunks)")
    target("lab_sync_rows_per_s", rate, ">=", 20_000)
    return config


def faults(folder: Path, url: str, pg: Any, runs: int, big: Path) -> None:
    sealer = test_sealer()
    benches = [new_bench(folder / code, code, url) for code in ("B1", "B2")]
    for config in benches:
        with Store.open(load_config(config).store.path) as store:
            for _ in range(runs):
                record_run(store, 400, code=load_config(config).station.code, sealer=sealer)
    benches.append(big)
    with Store.open(load_config(big).store.path) as store:  # a second big-store run
        record_run(store, 2000, code="BIG", sealer=sealer)
    plan = iter(["kill", "cut", "cut", "kill", "cut", "cut", "cut"])
    chunks, lock, done = [0], threading.Lock(), {"kill": 0, "cut": 0}

    def fault(table: str, rows: int) -> None:
        with lock:
            chunks[0] += 1
            if chunks[0] % 6:
                return
            what = next(plan, None)
        if what == "kill":
            pg.stop_immediate()
            threading.Timer(1.0, pg.start).start()
        elif what == "cut":
            with psycopg.connect(url, autocommit=True) as admin:
                admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                              "WHERE application_name = 'magbench' AND pid <> "
                              "pg_backend_pid()")
        if what:
            done[what] += 1

    retries = [0]

    def until_arrived(config: Path) -> None:
        while True:
            try:
                sync(config, chunk_rows=2000, on_chunk=fault)
                return
            except LabUnreachable:
                retries[0] += 1
                time.sleep(0.5)

    start = time.perf_counter()
    threads = [threading.Thread(target=until_arrived, args=(c,)) for c in benches]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    lost = duplicates = unverified = total = 0
    with psycopg.connect(url) as conn:
        for config in benches:
            path = Path(load_config(config).store.path)
            with Store.open(path) as store:
                uid = store.store_uid()
                for table in MIRRORED:
                    [(n_journal,)] = store._rows(f"SELECT count(*) FROM {table}")
                    [(n_lab, n_distinct)] = conn.execute(
                        f"SELECT count(*), count(DISTINCT id) FROM {table} WHERE "
                        "store_uid = %s", (uid,)).fetchall()
                    total += n_journal
                    lost += n_journal - n_distinct
                    duplicates += n_lab - n_distinct
                [station] = stations(conn, load_config(config).station.code)
                lab = LabStore(conn, station)
                for run in store.list_runs(10_000):
                    here, there = verify_run(store, run.uid), verify_run(lab, run.uid)
                    unverified += not (there.state == here.state == "sealed"
                                       and there.head == here.head)
    print(f"faults: {total} rows in 3 journals, {done['kill']} server kills and "
          f"{done['cut']} cut connections, {retries[0]} retries, {wall:.1f} s")
    target("lab_sync_server_kills", done["kill"], ">=", 2)
    target("lab_sync_cut_connections", done["cut"], ">=", 5)
    target("lab_sync_lost_rows", lost, "<=", 0)
    target("lab_sync_duplicate_rows", duplicates, "<=", 0)
    target("lab_sync_unverified_runs", unverified, "<=", 0)


def lag(folder: Path, url: str, runs: int = 20) -> None:
    config = new_bench(folder / "lag", "LAG", url)
    sealer = test_sealer()
    watch = subprocess.Popen([sys.executable, "-m", "bench.app.cli", "sync", "--watch",
                              "--interval", "1", "--config", str(config)],
                             stdout=subprocess.DEVNULL, cwd=ROOT)
    try:
        with psycopg.connect(url, autocommit=True) as conn:  # the service is up: it synced
            while not conn.execute("SELECT count(*) FROM heartbeats h JOIN stations s USING "
                                   "(store_uid) WHERE s.code = 'LAG'").fetchone()[0]:
                time.sleep(0.1)
        with Store.open(load_config(config).store.path) as store:
            for _ in range(runs):
                record_run(store, 200, code="LAG", sealer=sealer)
                time.sleep(0.4)
        deadline = time.monotonic() + 120
        with psycopg.connect(url, autocommit=True) as conn:
            while conn.execute("SELECT count(*) FROM arrivals a JOIN stations s USING "
                               "(store_uid) WHERE s.code = 'LAG'").fetchone()[0] < runs \
                    and time.monotonic() < deadline:
                time.sleep(0.2)
            rows = conn.execute("SELECT r.ended_at, a.arrived_at FROM arrivals a JOIN runs r "
                                "ON r.store_uid = a.store_uid AND r.id = a.run_id JOIN "
                                "stations s ON s.store_uid = a.store_uid WHERE s.code = "
                                "'LAG'").fetchall()
    finally:
        watch.terminate()
        watch.wait(30)
    lags = [(arrived - dt.datetime.fromisoformat(ended)).total_seconds()
            for ended, arrived in rows]
    print(f"lag: {len(lags)} runs under sync --watch --interval 1: median "
          f"{percentile(lags, 0.5):.2f} s, max {max(lags):.2f} s")
    target("lab_sync_lag_p95_s", percentile(lags, 0.95), "<=", 5.0)


def commit_latency(folder: Path, pg: Any, samples: int, rounds: int = 3) -> None:
    """Flushes of 50 rows every 10 ms, alone and while a sync pushes the same journal (a
    run of ``samples`` samples) into a fresh lab database, alternating ``rounds`` times so
    that a drift in the machine's other load weighs on both alike."""
    path = folder / "lat" / "LAT.sqlite"
    path.parent.mkdir(parents=True, exist_ok=True)
    alone: list[float] = []
    during: list[float] = []
    with Store.open(path) as store:
        record_run(store, samples, code="LAT", batch=5000)  # what each sync pushes
        ref = store.create_run("benchmark", "1", {}, {"station": {"code": "LAT"}}, {}, "b")
        with store.sample_writer(ref) as writer:
            def flushes(into: list[float], busy: Any) -> None:
                while busy():
                    k = len(alone) + len(during)
                    writer.add([Sample(float(i), float(i), i, (0.0, 0.0, 9.81),
                                       (1.0, 2.0, 3.0)) for i in range(k * 50, k * 50 + 50)])
                    t0 = time.perf_counter()
                    writer.flush()
                    into.append(time.perf_counter() - t0)
                    time.sleep(0.01)

            def for_s(seconds: float) -> Any:
                end = time.monotonic() + seconds
                return lambda: time.monotonic() < end

            for n in range(rounds):
                url = pg.new_database()
                migrate(url)
                config = write_config(path.parent, path, "LAT", url, name=f"round {n}")
                assert cli.main(["lab", "register", "--config", str(config)]) == 0
                flushes(alone, for_s(2.0))
                # the sync is a process of its own beside the bench, as in service
                syncing = subprocess.Popen([sys.executable, "-m", "bench.app.cli", "sync",
                                            "--once", "--config", str(config)],
                                           stdout=subprocess.DEVNULL, cwd=ROOT)
                flushes(during, lambda: syncing.poll() is None)  # noqa: B023 (called here)
                assert syncing.returncode == 0, "the sync failed"
            flushes(alone, for_s(2.0))
        store.finish_run(ref, "finished", "benchmark")
    p_alone, p_during = percentile(alone, 0.95), percentile(during, 0.95)
    print(f"sample commit p95: {p_alone * 1e3:.2f} ms alone ({len(alone)} flushes), "
          f"{p_during * 1e3:.2f} ms while a sync pushes {samples} samples from the same "
          f"journal ({len(during)} flushes, {rounds} syncs)")
    target("lab_sync_commit_p95_ratio", p_during / p_alone, "<=", 1.5)


def renice(pg: Any, nice: int) -> None:
    """The server's priority; its backends, forked from the postmaster, inherit it.  pg_ctl
    starts it in a session of its own, and with the kernel's autogroups a nice value counts
    only inside its session's group: the group's own nice is set too."""
    if pg.pid is None:
        return
    os.setpriority(os.PRIO_PROCESS, pg.pid, nice)
    group = Path(f"/proc/{pg.pid}/autogroup")
    if group.exists():
        with contextlib.suppress(OSError):
            group.write_text(str(nice))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--server-nice", type=int, default=19)
    args = parser.parse_args()
    bin_dir = pg_bin()
    if bin_dir is None:
        print("no PostgreSQL server binaries (apt-get install postgresql); skipped")
        return 0
    with pg_server(bin_dir) as pg, tempfile.TemporaryDirectory() as tmp:
        os.environ.pop("MAGBENCH_LAB_URL", None)
        url = pg.new_database()
        migrate(url)
        folder = Path(tmp)
        big = throughput(folder, url, args.samples)
        faults(folder, url, pg, args.runs, big)
        lag(folder, url)
        renice(pg, args.server_nice)  # only here: the bench's PC does not run the lab's server
        commit_latency(folder, pg, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
