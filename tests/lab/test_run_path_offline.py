"""A run never waits on the network: the engine, the acquisition and the store's writer do
not import the PostgreSQL client (import-linter forbids it too; this checks at run time)."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.subprocess
def test_the_run_path_does_not_load_psycopg() -> None:
    code = ("import sys, bench.run.engine, bench.run.store_subscriber, bench.acquisition.loop,"
            " bench.store, bench.app.bench_factory; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'psycopg'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
