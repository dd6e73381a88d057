"""Benchmark: certificate numbers from the lab store under contention (issue 25).

    .venv/bin/python benchmarks/lab_certificates.py [--benches 5] [--certificates 20]

``--benches`` benches (processes of their own, each with its own journal and station code,
registered with one lab store on a throwaway PostgreSQL) issue ``--certificates``
certificates each, back to back, all starting at one barrier: ``magbench certificate
issue`` in-process, which syncs, takes the lab's advisory lock of the (prefix, year)
series, reads max + 1, renders the PDF and its DCC and records it in one transaction.
The runs are one set of lock-step runs (as found, calibration, as left), made once and
copied into each bench's journal under a store identity of its own.

Reported: the numbers (unique, gapless from 1), issues that failed (a retry exhausted, or
anything else), the longest wait for the lock (each issue's audit entry in the lab records
its wait) and the longest issue end to end.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from targets import target  # benchmarks/targets.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import psycopg  # noqa: E402
from helpers.lab_certificates import issue_args, join_bench  # noqa: E402
from helpers.lab_runs import lab_runs, write_config  # noqa: E402
from helpers.postgres import pg_bin, pg_server  # noqa: E402

from bench.app import cli  # noqa: E402
from bench.config import load_config  # noqa: E402
from bench.lab.schema import migrate  # noqa: E402


def bench(lab: dict[str, Any], config: Path, out: Path, n: int, barrier: Any,
          results: Any) -> None:
    """One bench: ``n`` issues back to back; (exit code, seconds) of each to ``results``."""
    barrier.wait()
    for i in range(n):
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()) as err:
            code = cli.main(issue_args(lab, config, out / f"{i:03d}"))
        results.put((code, time.perf_counter() - start, err.getvalue().strip()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benches", type=int, default=5)
    parser.add_argument("--certificates", type=int, default=20)
    args = parser.parse_args()
    bin_dir = pg_bin()
    if bin_dir is None:
        print("no PostgreSQL server binaries (apt-get install postgresql); skipped")
        return 0
    os.environ.pop("MAGBENCH_LAB_URL", None)
    with pg_server(bin_dir) as pg, tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        url = pg.new_database()
        migrate(url)
        config_path = write_config(folder)
        lab = {"config": config_path, "store": load_config(config_path).store.path}
        lab["runs"] = lab_runs(config_path)
        configs = [join_bench(lab, folder / f"B{i}", f"B{i}", url)
                   for i in range(args.benches)]
        ctx = mp.get_context("fork")
        barrier, results = ctx.Barrier(args.benches), ctx.Queue()
        procs = [ctx.Process(target=bench, args=(lab, c, c.parent / "out", args.certificates,
                                                 barrier, results)) for c in configs]
        start = time.perf_counter()
        for p in procs:
            p.start()
        total = args.benches * args.certificates
        done = [results.get(timeout=600) for _ in range(total)]
        for p in procs:
            p.join()
        wall = time.perf_counter() - start
        with psycopg.connect(url) as conn:
            seqs = [s for (s,) in conn.execute("SELECT seq FROM lab_certificates ORDER BY seq")]
            waits = [json.loads(d)["lock_wait_s"] for (d,) in conn.execute(
                "SELECT data FROM lab_audit WHERE action = 'certificate.issue'")]
    failed = [(code, err) for code, _, err in done if code != 0]
    for code, err in failed[:5]:
        print(f"failed (exit {code}): {err}")
    seconds = sorted(s for _, s, _ in done)
    print(f"{len(seqs)} certificates from {args.benches} benches in {wall:.1f} s "
          f"({len(seqs) / wall:.2f}/s); an issue took {seconds[len(seconds) // 2]:.2f} s "
          f"median, {seconds[-1]:.2f} s at most; the longest lock wait {max(waits):.2f} s")
    target("lab_certificates_issued", len(seqs), ">=", total)
    target("lab_certificates_unique_gapless", int(seqs == list(range(1, total + 1))), ">=", 1)
    target("lab_certificates_failed_issues", len(failed), "<=", 0)
    # every issue holds the lock while it renders: a bench waits for the others' renders
    target("lab_certificates_longest_lock_wait_s", max(waits), "<=", 60.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
