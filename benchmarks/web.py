"""Benchmark: ``magbench web`` on a real lab's history.

    .venv/bin/python benchmarks/web.py [--runs 100000] [--samples 10000000] [--big 600000]
                                        [--requests 200] [--dir /some/disk]

A journal of ``--runs`` runs and ``--samples`` samples: one run of ``--big`` samples
recorded through the store's own writer (chained, with a calibration result, so its page
checks its chain and its report draws every figure) and the rest generated as rows (SQL),
spread over the other runs with two procedures, four statuses, three verdicts, 50 subs and
a year of start dates.  The app is called in-process (Starlette's test client: the ASGI app,
the templates, the store; no socket).  After a warm-up (a 6000-sample run's page and report,
which loads matplotlib's fonts, and 20 runs pages), ``--requests`` each:

1. the runs page with filters (station, procedure, status, verdict, sub, a date range and a
   page, drawn at random, seeded): p95 ≤ 200 ms;
2. the big run's page and its report (drawn from one sample in 10) on first view ≤ 2 s,
   its chain and seal checked in the background meanwhile (the time until the result is
   there is printed), and once the report and the check are kept ≤ 200 ms (p95); the
   full-resolution report's download is timed once.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from targets import target

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.app.web.app import create_app  # noqa: E402
from bench.app.web.source import JournalSource  # noqa: E402
from bench.calibration.api import CalibrationResult  # noqa: E402
from bench.calibration.observability import Observability  # noqa: E402
from bench.ports import Sample  # noqa: E402
from bench.store import Store  # noqa: E402

PROCEDURES = ("verification", "multi-position")
STATUSES = ("finished", "failed", "aborted", "interrupted")
VERDICTS = ("pass", "fail", "none")


def big_run(store: Store, n: int) -> str:
    """A calibration-like run of ``n`` samples in six revolutions, through the writer."""
    rng = np.random.default_rng(1)
    config = {"station": {"code": "B1", "name": "Bench B1"}}
    ref = store.create_run("multi-position", "1", {"samples": n}, config,
                           {"sensor": {"serial": "SN-0000"}}, "bench")
    per = n // 6
    with store.sample_writer(ref, max_rows=20_000) as writer:
        for rev in range(6):
            a = np.linspace(0, 2 * np.pi, per, endpoint=False)
            tilt = np.radians(15 * rev)
            m = np.column_stack([np.cos(a) * np.cos(tilt), np.sin(a) * np.cos(tilt),
                                 np.full(per, np.sin(tilt))]) * 50 + rng.normal(0, 0.05, (per, 3))
            writer.add([Sample(1000.0 + rev * 100 + i * 0.01, rev * 100 + i * 0.01,
                               rev * per + i, (0.0, 0.0, 9.81), tuple(m[i]), 25.0, 0,
                               float(np.degrees(a[i])), 15.0 * rev, 1e-4, f"rev {rev + 1}")
                        for i in range(per)])
    obs = Observability(True, 12, 40.0, [], None)
    store.add_result(ref, CalibrationResult(
        "lm", "full", np.eye(3), np.zeros(3), 50.0, 60.0,
        {"field_error_rms_uT": 0.05, "dip_error_rms_deg": 0.01}, obs, 0.5, 100, 1))
    store.finish_run(ref, "finished", "done", "pass")
    return ref.uid


def generated(store: Store, runs: int, samples: int) -> None:
    """``runs`` runs and ``samples`` samples as rows, in one transaction each (SQL)."""
    conn = store._conn  # noqa: SLF001 (a benchmark's fixture, not the app's path)
    first = conn.execute("SELECT max(id) FROM runs").fetchone()[0] + 1
    conn.execute("BEGIN")
    conn.execute(
        "WITH RECURSIVE n(i) AS (SELECT 0 UNION ALL SELECT i + 1 FROM n WHERE i < ?) "
        "INSERT INTO runs (id, uid, procedure, procedure_version, parameters, bench_config, "
        "devices, operator, software_version, status, outcome, started_at, ended_at, pid, "
        "hostname, verdict, station) SELECT ? + i, printf('R-%s-B%d-%05d', "
        "strftime('%Y%m%d', '2026-01-01', '+' || (i % 365) || ' days'), 1 + i % 4, i), "
        "CASE i % 2 WHEN 0 THEN 'verification' ELSE 'multi-position' END, '1', '{}', "
        "json_object('station', json_object('code', 'B' || (1 + i % 4))), "
        "json_object('sensor', json_object('serial', printf('SN-%04d', i % 50))), 'tech', "
        "'0.1.0', CASE i % 7 WHEN 0 THEN 'failed' WHEN 1 THEN 'aborted' WHEN 2 THEN "
        "'interrupted' ELSE 'finished' END, 'done', "
        "strftime('%Y-%m-%dT%H:%M:%S+00:00', '2026-01-01', '+' || (i % 365) || ' days', "
        "'+' || (i % 86400) || ' seconds'), NULL, 1, 'gen', "
        "CASE i % 3 WHEN 0 THEN 'pass' WHEN 1 THEN 'fail' ELSE 'none' END, NULL FROM n",
        (runs - 1, first))
    conn.execute("COMMIT")
    conn.execute("BEGIN")
    conn.execute(
        "WITH RECURSIVE n(i) AS (SELECT 0 UNION ALL SELECT i + 1 FROM n WHERE i < ?) "
        "INSERT INTO samples (run_id, seq, t_host_s, t_device_s, gx, gy, gz, mx, my, mz, "
        "temp_c, segment) SELECT ? + i * ? / ?, i, i * 0.01, i * 0.01, 0, 0, 9.81, 50, 0, 0, 25, "
        "'rest' FROM n", (samples - 1, first, runs, samples))
    conn.execute("COMMIT")


def build(folder: Path, runs: int, samples: int, big: int) -> tuple[Path, str]:
    path = folder / "lab.sqlite"
    t0 = time.perf_counter()
    with Store.open(path, actor="bench") as store:
        small = big_run(store, 6000)  # the warm-up's: the first figures drawn (fonts, caches)
        uid = big_run(store, big)
        t1 = time.perf_counter()
        generated(store, runs - 1, samples - big)
    print(f"store: {runs} runs, {samples} samples ({big} in {uid}) built in "
          f"{time.perf_counter() - t0:.0f} s (the big run {t1 - t0:.0f} s); "
          f"{path.stat().st_size / 1e9:.2f} GB")
    return path, uid, small


def runs_query(rng: random.Random) -> str:
    q = {}
    for key, values in (("station", [f"B{i}" for i in range(1, 5)]),
                        ("procedure", PROCEDURES), ("status", STATUSES),
                        ("verdict", VERDICTS), ("sub", [f"SN-{i:04d}" for i in range(50)])):
        if rng.random() < 0.4:
            q[key] = rng.choice(values)
    if rng.random() < 0.3:
        month = rng.randint(1, 11)
        q["since"], q["until"] = f"2026-{month:02d}-01", f"2026-{month + 1:02d}-01"
    if rng.random() < 0.3:
        q["page"] = str(rng.randint(1, 3))
    return "/runs?" + "&".join(f"{k}={v}" for k, v in q.items())


def timed(client, path: str) -> float:
    t = time.perf_counter()
    r = client.get(path)
    if r.status_code not in (200, 404):  # 404: a page past the last of a narrow filter
        raise SystemExit(f"{path}: HTTP {r.status_code}")
    return time.perf_counter() - t


def p95(values: list[float]) -> float:
    return statistics.quantiles(values, n=20)[-1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100_000)
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--big", type=int, default=600_000)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--dir", type=Path)
    args = ap.parse_args()
    from starlette.testclient import TestClient

    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path, uid, small = build(Path(tmp), args.runs, args.samples, args.big)
        source = JournalSource(path, None)
        with TestClient(create_app(source)) as client:
            rng = random.Random(27)
            web = client.app.state.web
            cold = timed(client, f"/runs/{small}") + timed(client, f"/runs/{small}/report")
            for _ in range(20):  # the warm-up
                timed(client, runs_query(rng))
            first = timed(client, f"/runs/{uid}") + timed(client, f"/runs/{uid}/report")
            t = time.perf_counter()
            web.checks.wait()
            checked = first + time.perf_counter() - t
            t = time.perf_counter()
            timed(client, f"/runs/{uid}/report.html")
            full = time.perf_counter() - t
            lists = [timed(client, runs_query(rng)) for _ in range(args.requests)]
            print(f"runs page: median {statistics.median(lists) * 1e3:.0f} ms, p95 "
                  f"{p95(lists) * 1e3:.0f} ms, max {max(lists) * 1e3:.0f} ms "
                  f"({args.requests} requests, random filters)")
            page = [timed(client, f"/runs/{uid}") for _ in range(20)]
            cached = [timed(client, f"/runs/{uid}") + timed(client, f"/runs/{uid}/report")
                      for _ in range(args.requests)]
            print(f"a 6000-sample run's page and report as the server's first request: "
                  f"{cold:.2f} s (imports, fonts)")
            print(f"big run: first view {first:.2f} s (its chain and seal checked in the "
                  f"background by {checked:.1f} s); the full-resolution report's download "
                  f"{full:.1f} s; cached view median "
                  f"{statistics.median(cached) * 1e3:.0f} ms, p95 {p95(cached) * 1e3:.0f} ms "
                  f"(of which the page with its chain check {statistics.median(page) * 1e3:.0f}"
                  " ms)")
        source.close()
    target("web_runs_page_p95_s", p95(lists), "<=", 0.2)
    target("web_big_run_first_view_s", first, "<=", 2.0)
    target("web_big_run_cached_p95_s", p95(cached), "<=", 0.2)


if __name__ == "__main__":
    main()
