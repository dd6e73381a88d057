"""Where the cases run: a local process pool, or a Dask distributed cluster.

Each case is independent (its own simulated bench in lock-step, its own temporary store)
and runs in a process of its own (``worker``), on this machine or started by a Dask
worker, so that a hung case can be killed; the coordinator only hands out ``CaseSpec``s and
collects the result dicts.  A cluster's
workers must run the same magbench (version and git sha) as the coordinator: figures from
another build would be compared with tonight's as if they were ours.

A Dask scheduler runs whatever code its clients send: connect only over TLS (``tls://``)
on a network you trust.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any

from bench import __version__
from bench.app.nightly.case import CaseSpec, case_id
from bench.app.nightly.scenarios import load

REPO = Path(__file__).resolve().parents[3]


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
    """The cases, ``workers`` at a time, each in its own process (``worker``),
    results as they finish.  A case still running ``HARD_GRACE`` after its timeout (the
    case's own watchdog stops it at a step boundary) is killed with its process group and
    reported as an error."""
    live: set[subprocess.Popen[bytes]] = set()
    pool = cf.ThreadPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(_run_in_process, spec, live) for spec in specs]
        for future in cf.as_completed(futures):
            yield future.result()
    finally:  # Ctrl-C, SIGTERM or an error: no case process outlives the coordinator
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in list(live):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        pool.shutdown(wait=True)


HARD_GRACE_S = 60.0
# One BLAS thread per case process, as a Dask nanny starts its workers (distributed's
# pre-spawn-environ): the figures then do not depend on where a case ran (a threaded BLAS
# may sum in another order, and a population search amplifies one ulp), and ``workers``
# cases at a time do not oversubscribe the cores.
CASE_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _run_in_process(spec: CaseSpec, live: set[subprocess.Popen[bytes]]) -> dict[str, Any]:
    cid = f"{Path(spec.scenario_path).stem}.seed{spec.seed}"
    work = Path(spec.out_dir) / "logs"
    work.mkdir(parents=True, exist_ok=True)
    result = work / f"{cid}.json"
    result.unlink(missing_ok=True)
    argv = [sys.executable, "-m", "bench.app.nightly.worker",
            json.dumps(dataclasses.asdict(spec)), str(result)]
    with open(work / f"{cid}.log", "wb") as log:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                start_new_session=True, cwd=REPO,
                                env={**os.environ, **CASE_ENV})
        live.add(proc)
        try:
            code = proc.wait(timeout=spec.timeout_s + HARD_GRACE_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return _error_doc(spec, f"killed after {spec.timeout_s + HARD_GRACE_S:g} s "
                                    f"(timeout {spec.timeout_s:g} s)")
        finally:
            live.discard(proc)
    try:
        doc: dict[str, Any] = json.loads(result.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return _error_doc(spec, f"the worker process ended with code {code} and no result; "
                                f"see {work / (cid + '.log')}")
    result.unlink(missing_ok=True)
    return doc


def _error_doc(spec: CaseSpec, error: str) -> dict[str, Any]:
    """A case that produced no result of its own: an infrastructure error (exit 4)."""
    nsc = load(Path(spec.scenario_path))
    return {"case_id": case_id(nsc.name, nsc.procedure, spec.seed), "scenario": nsc.name,
            "procedure": nsc.procedure, "seed": spec.seed, "summary": nsc.summary,
            "error": error, "checks": [], "figures": {}, "passed": False, "kept": [],
            "cpu_s": 0.0, "wall_s": 0.0, "software_version": __version__,
            "git_sha": git_sha()}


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

    futures = [client.submit(run_on_worker, spec, pure=False, key=f"nightly-{i}-{spec.seed}")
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


def run_on_worker(spec: CaseSpec) -> dict[str, Any]:
    """A case on a Dask worker: in a process of its own, as on the local pool (so that the
    hard timeout can kill it there too), the worker's address added."""
    from distributed import get_worker

    doc = _run_in_process(spec, set())
    doc["dask_worker"] = get_worker().address
    return doc


Runner = Callable[[Sequence[CaseSpec]], Iterator[dict[str, Any]]]
