"""Where the cases run: a local process pool, or a Dask distributed cluster.

Each case is independent (its own simulated bench in lock-step, its own temporary store),
so the coordinator only hands out ``CaseSpec``s and collects the result dicts.  A cluster's
workers must run the same magbench (version and git sha) as the coordinator: figures from
another build would be compared with tonight's as if they were ours.

A Dask scheduler runs whatever code its clients send: connect only over TLS (``tls://``)
on a network you trust.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import subprocess
from collections.abc import Callable, Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any

from bench import __version__
from bench.app.nightly_case import CaseSpec, run_case

REPO = Path(__file__).resolve().parents[2]


class InfrastructureError(Exception):
    """A worker or the cluster failed (exit 4), not a case's own check."""


@cache
def git_sha() -> str | None:
    """HEAD of the checkout this code runs from, or None outside one."""
    if not (REPO / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], check=True,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def worker_identity() -> tuple[str, str | None]:
    """(magbench version, git sha) of the process this runs in (a Dask worker's)."""
    return __version__, git_sha()


def run_local(specs: Sequence[CaseSpec], workers: int) -> Iterator[dict[str, Any]]:
    """The cases on a pool of ``workers`` processes (spawned: no threads inherited), results
    as they finish."""
    ctx = multiprocessing.get_context("spawn")
    try:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(run_case, spec) for spec in specs]
            for future in cf.as_completed(futures):
                yield future.result()
    except cf.process.BrokenProcessPool as exc:
        raise InfrastructureError(f"a worker process died ({exc})") from None


def connect(address: str) -> Any:
    """A Dask client of the scheduler at ``address``, its workers checked."""
    try:
        from distributed import Client
    except ImportError:
        raise InfrastructureError("--scheduler needs dask.distributed: install magbench "
                                  "with the 'cluster' extra") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise InfrastructureError(f"scheduler {address}: {exc}") from None
    check_workers(client)
    return client


def check_workers(client: Any) -> None:
    """Refuse the cluster if any worker runs another magbench build (or none answers)."""
    mine = worker_identity()
    theirs: dict[str, Any] = client.run(worker_identity)
    if not theirs:
        raise InfrastructureError("the scheduler has no workers")
    for worker, ident in sorted(theirs.items()):
        if tuple(ident) != mine:
            raise InfrastructureError(
                f"worker {worker} runs magbench {ident[0]} at git {ident[1] or 'unknown'}, "
                f"this coordinator {mine[0]} at git {mine[1] or 'unknown'}: install the same "
                "build on every worker")


def run_dask(specs: Sequence[CaseSpec], client: Any) -> Iterator[dict[str, Any]]:
    """The cases on the cluster behind ``client`` (already checked), results as they
    finish.  A worker lost mid-case is an infrastructure error."""
    from distributed import as_completed

    futures = [client.submit(run_case, spec, pure=False, key=f"nightly-{i}-{spec.seed}")
               for i, spec in enumerate(specs)]
    try:
        for future in as_completed(futures):
            yield future.result()
    except Exception as exc:
        raise InfrastructureError(f"the cluster failed a case: {type(exc).__name__}: {exc}"
                                  ) from None
    finally:
        for future in futures:
            future.cancel()


Runner = Callable[[Sequence[CaseSpec]], Iterator[dict[str, Any]]]
