"""Benchmark: how fast the run store takes samples, and what a commit costs.

    .venv/bin/python benchmarks/store_write.py [--rows 200000] [--dir /some/disk]

1. Sustained: ``--rows`` samples added one at a time, as the acquisition thread does, through
   a SampleWriter with the engine's settings; rows/s from the first add() to close(), the
   cost of one add() (what the acquisition thread pays) and the background commits.
2. Commit latency: add a batch, then time flush() (one transaction), by batch size; and one
   event (a transaction of one row), which the main thread pays per step and prompt.
3. Paced: 1000 rows/s for 3 s from a thread, as a fast sensor would; a second connection
   polls the row count, giving how long after add() a row is visible to other readers (the
   most a crash could lose).
4. Read back: samples() and export_csv() of the whole sustained run, and the check of its
   digest chain and seal (``bench.integrity.chain.verify_run``, what ``show`` and ``certificate
   verify`` pay per run).

The store goes in a temporary folder unless ``--dir`` names one (use the bench PC's disk:
the figures depend on it).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.integrity.keys import KeyStore  # noqa: E402
from bench.integrity.verification import verify_run  # noqa: E402
from bench.ports import Sample  # noqa: E402
from bench.store import Store  # noqa: E402


def row(i: int) -> Sample:
    a = 0.01 * i
    return Sample(1.0e9 + 0.01 * i, 0.01 * i, i, (0.0, 0.1 * math.sin(a), 9.81),
                  (40.0 * math.cos(a), 40.0 * math.sin(a), 30.0), 25.0, 0,
                  math.degrees(a) % 360, 0.0, 1e-3, f"rev {i // 36000 + 1}")


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.2f} ms"


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def sustained(store: Store, n: int) -> None:
    run = store.create_run("benchmark", "1", {"rows": n}, {}, {}, "benchmark")
    rows = [row(i) for i in range(n)]
    writer = store.sample_writer(run)
    add_s = []
    start = time.perf_counter()
    for r in rows:
        t0 = time.perf_counter()
        writer.add(r)
        add_s.append(time.perf_counter() - t0)
    added = time.perf_counter() - start
    writer.close()
    total = time.perf_counter() - start
    s = writer.stats
    print(f"sustained: {n} rows in {total:.2f} s = {n / total:,.0f} rows/s "
          f"(add() loop {n / added:,.0f} rows/s; max_delay {writer.max_delay_s} s, "
          f"max_rows {writer.max_rows})")
    print(f"  add(): median {add_s[n // 2] * 1e6:.1f} µs, p99 "
          f"{percentile(add_s, 0.99) * 1e6:.1f} µs, max {ms(max(add_s))}")
    print(f"  commits: {s.commits}, {s.rows_committed / s.commits:.0f} rows each, mean "
          f"{ms(s.total_commit_s / s.commits)}, max {ms(s.max_commit_s)}")
    keys = KeyStore(store.path.parent / "keys")
    keys.init_lab("benchmark-ca", "Benchmark lab", "bench-1", "benchmark-bench")
    store.finish_run(run, "finished", "benchmark", sealer=keys.bench_signer("benchmark-bench"))
    t0, c0 = time.perf_counter(), time.process_time()  # the writer thread is idle by now
    status = verify_run(store, run, keys.trust_at)
    checked, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert status.ok, status.describe()
    print(f"chain: {status.records} records ({s.commits} sample batches), verified in "
          f"{checked:.2f} s ({cpu:.2f} s CPU) = {n / cpu:,.0f} rows per CPU second "
          f"({status.describe()})")
    target("chain_verify_rows_per_cpu_s", round(n / cpu), ">=", 50_000)
    t0 = time.perf_counter()
    samples = store.samples(run)
    read = time.perf_counter() - t0
    out = store.path.parent / "export.csv"
    t0 = time.perf_counter()
    store.export_csv(run, out)
    export = time.perf_counter() - t0
    print(f"read back: samples() {len(samples)} rows in {read:.2f} s, export_csv "
          f"{export:.2f} s ({out.stat().st_size / 1e6:.1f} MB)")


def commit_latency(store: Store, repeats: int = 30) -> None:
    run = store.create_run("benchmark", "1", {}, {}, {}, "benchmark")
    writer = store.sample_writer(run, max_delay_s=3600.0, max_rows=10**9)
    i = 0
    for size in (1, 100, 1000, 10000):
        times = []
        for _ in range(repeats):
            writer.add([row(i + k) for k in range(size)])
            i += size
            t0 = time.perf_counter()
            writer.flush()
            times.append(time.perf_counter() - t0)
        print(f"commit of {size:>5} rows: median {ms(statistics.median(times))}, "
              f"p95 {ms(percentile(times, 0.95))}, max {ms(max(times))}")
    writer.close()
    times = []
    for k in range(repeats * 10):
        t0 = time.perf_counter()
        store.add_event(run, "step", f"step {k}", {"attempt": 1})
        times.append(time.perf_counter() - t0)
    print(f"add_event (one transaction): median {ms(statistics.median(times))}, "
          f"p95 {ms(percentile(times, 0.95))}, max {ms(max(times))}")
    store.finish_run(run, "finished", "benchmark")


def paced(store: Store, rate_hz: float = 1000.0, seconds: float = 3.0) -> None:
    run = store.create_run("benchmark", "1", {}, {}, {}, "benchmark")
    writer = store.sample_writer(run)
    n = int(rate_hz * seconds)
    added = [math.inf] * n

    def acquire() -> None:
        start = time.monotonic()
        for i in range(n):
            time.sleep(max(0.0, start + i / rate_hz - time.monotonic()))
            added[i] = time.monotonic()
            writer.add(row(i))

    thread = threading.Thread(target=acquire)
    delays: list[float] = []
    with Store.open(store.path) as other:
        thread.start()
        seen = 0
        while seen < n:
            count = other.get_run(run.id).sample_count
            now = time.monotonic()
            delays += [now - added[i] for i in range(seen, count)]
            seen = count
            time.sleep(0.005)
    thread.join()
    writer.close()
    s = writer.stats
    print(f"paced {rate_hz:.0f} rows/s: {s.commits} commits of ~{s.rows_committed / s.commits:.0f}"
          f" rows, mean {ms(s.total_commit_s / s.commits)}, max {ms(s.max_commit_s)}; visible"
          f" to a reader after median {statistics.median(delays):.2f} s, max {max(delays):.2f} s")
    store.finish_run(run, "finished", "benchmark")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=200_000)
    parser.add_argument("--dir", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        path = Path(folder) / "magbench.sqlite"
        with Store.open(path, actor="benchmark") as store:
            sustained(store, args.rows)
            commit_latency(store)
            paced(store)
            rows = sum(r.sample_count for r in store.list_runs())
        size = path.stat().st_size
        print(f"store file: {size / 1e6:.1f} MB for {rows} rows ({size / rows:.0f} bytes/row)")


if __name__ == "__main__":
    main()
