"""Benchmark: what row-level security costs the lab sync (issue 26).

    .venv/bin/python benchmarks/lab_rls.py [--samples 200000] [--repeats 3]

One journal holds a run of ``--samples`` samples (sealed).  It is pushed by ``Sync.once``
under the bench's own login (``magbench_bench_rl``) into a fresh lab database, ``--repeats``
times with row-level security as ``lab migrate`` sets it and as many times with it
disabled on every table (the same login, grants and triggers), alternating, each into a
database cloned from one template.  The figure is the ratio of the median push times
(the whole sync: COPY, INSERT … ON CONFLICT, the verification on the lab copy, the
arrival), and of the one statement the policy checks row by row, timed alone: the run's
samples inserted again under new ids (``INSERT … SELECT``, rolled back) with the samples'
policy on and off, alternating, in one database and session (less exposed to the
machine's other load than whole pushes into different databases).  The
server is the tests' throwaway one (``tests/helpers/postgres.py``) on this machine,
sharing its cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from targets import target  # benchmarks/targets.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import psycopg  # noqa: E402
from helpers.lab_bench import record_run, test_sealer, write_config  # noqa: E402
from helpers.lab_logins import as_login  # noqa: E402
from helpers.postgres import pg_bin, pg_server  # noqa: E402

from bench.app import cli  # noqa: E402
from bench.app.sync_commands import sync_once  # noqa: E402
from bench.config import load_config  # noqa: E402
from bench.lab.roles import add_login  # noqa: E402
from bench.lab.schema import migrate  # noqa: E402
from bench.store import Store  # noqa: E402

CODE = "RL"
LOGIN = "magbench_bench_rl"


def push(pg: object, folder: Path, journal: Path, template: str, rls: bool, n: int) -> tuple[
        float, int, str]:
    """One push into a fresh lab database; (seconds, rows sent, the database's URL)."""
    admin_url = pg.new_database(template)  # type: ignore[attr-defined]
    if not rls:
        with psycopg.connect(admin_url, autocommit=True) as conn:
            for (table,) in conn.execute("SELECT tablename FROM pg_tables WHERE schemaname = "
                                         "'public'").fetchall():
                conn.execute(f"ALTER TABLE {table} DISABLE ROW LEVEL SECURITY")
    where = folder / f"{'rls' if rls else 'plain'}{n}"
    where.mkdir()
    config = write_config(where, journal, CODE, as_login(admin_url, LOGIN))
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    report = sync_once(load_config(config))
    assert len(report.arrived) == 1 and report.arrived[0][1] == "sealed"
    return report.seconds, report.rows_sent, admin_url


def paired_inserts(admin_url: str, repeats: int) -> dict[bool, list[float]]:
    """The run's samples inserted again under new ids by the bench's login (rolled back),
    ``repeats`` times with the samples' row-level security on and as many off, alternating
    in one database and one session: the statement the policy checks, timed alone."""
    times: dict[bool, list[float]] = {True: [], False: []}
    with psycopg.connect(admin_url, autocommit=True) as admin, \
            psycopg.connect(as_login(admin_url, LOGIN)) as conn:
        conn.execute("CREATE TEMP TABLE again AS SELECT * FROM samples")
        conn.execute("UPDATE again SET id = id + 1000000000")  # a temporary table's
        conn.commit()
        for n in range(2 * repeats):
            rls = n % 2 == 0
            admin.execute(f"ALTER TABLE samples {'ENABLE' if rls else 'DISABLE'} ROW LEVEL "
                          "SECURITY")
            start = time.perf_counter()
            inserted = conn.execute("INSERT INTO samples SELECT * FROM again").rowcount
            times[rls].append(time.perf_counter() - start)
            conn.rollback()
            assert inserted > 0
        admin.execute("ALTER TABLE samples ENABLE ROW LEVEL SECURITY")
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    bin_dir = pg_bin()
    if bin_dir is None:
        print("no PostgreSQL server binaries (/usr/lib/postgresql/*/bin): skipped")
        return 0
    with tempfile.TemporaryDirectory(prefix="mbrls") as tmp, pg_server(bin_dir) as pg:
        folder = Path(tmp)
        journal = folder / "rl.sqlite"
        with Store.open(journal) as store:
            record_run(store, args.samples, code=CODE, sealer=test_sealer(), batch=5000)
        with psycopg.connect(pg.url(), autocommit=True) as conn:
            conn.execute('CREATE DATABASE "rls_template"')
        migrate(pg.url("rls_template"))
        with psycopg.connect(pg.url("rls_template")) as conn:
            add_login(conn, "bench", CODE, folder / "rl.pgpass", "rls_template")
        times: dict[bool, list[float]] = {True: [], False: []}
        rows, last = 0, ""
        for n in range(args.repeats):
            for rls in (False, True):
                seconds, rows, last = push(pg, folder, journal, "rls_template", rls, n)
                times[rls].append(seconds)
                print(f"push {n + 1} {'with' if rls else 'without'} row-level security: "
                      f"{rows} rows in {seconds:.2f} s ({rows / seconds:.0f} rows/s)",
                      flush=True)
        inserts = paired_inserts(last, args.repeats)
        for rls in (True, False):
            print(f"the samples' INSERT {'with' if rls else 'without'} row-level security: "
                  + ", ".join(f"{t:.2f}" for t in inserts[rls]) + " s")
        with_rls, without = (statistics.median(times[k]) for k in (True, False))
        ins_rls, ins_plain = (statistics.median(inserts[k]) for k in (True, False))
        print(f"median push: {without:.2f} s without, {with_rls:.2f} s with row-level "
              f"security ({rows} rows, {args.samples} samples); the samples' INSERT: "
              f"{ins_plain:.2f} s without, {ins_rls:.2f} s with")
        target("lab_rls_push_time_ratio", with_rls / without, "<=", 1.10)
        target("lab_rls_insert_time_ratio", ins_rls / ins_plain, "<=", 1.10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
