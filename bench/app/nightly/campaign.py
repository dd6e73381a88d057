"""``magbench nightly``: every nightly scenario × seed on the simulated bench, unattended.

The coordinator builds the cases, hands them to a local pool or a Dask cluster
(``execution``), keeps each finished case's result in ``DIR/results/`` (so that
``--resume DIR`` after a killed night runs only what is missing), then judges the figures
against the history (``history``), appends tonight's trend rows and writes
``junit.xml``, ``nightly.json`` and ``report.html``.

Exit codes (the README's table): 0 all passed, 1 a failed check, 5 a regression and no
failed check, 2 bad input, 4 a worker or infrastructure error.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from bench import __version__
from bench.app import arguments as a
from bench.app.nightly import execution as ex
from bench.app.nightly.case import CaseSpec, case_id
from bench.app.nightly.history import history, judge_cases, trend_rows
from bench.app.nightly.output import junit_xml, nightly_json, write_atomic
from bench.app.nightly.scenarios import DEFAULT_DIR, load_dir
from bench.config import load_config
from bench.errors import UserInputError
from bench.store import Store

EXIT_FAILED, EXIT_INFRA, EXIT_REGRESSION = 1, 4, 5
CAMPAIGN_FILE = "campaign.json"


class Progress:
    """One line per finished case on ``out`` (a CI log needs no terminal), plus a live bar
    on stderr when that is a terminal."""

    def __init__(self, total: int, out: TextIO | None = None,
                 bar: TextIO | None = None) -> None:
        self.total, self.done = total, 0
        self.out = out or sys.stdout
        self.bar = bar if bar is not None else (sys.stderr if sys.stderr.isatty() else None)
        self.start = time.monotonic()

    def case(self, doc: dict[str, Any], resumed: bool = False) -> None:
        self.done += 1
        failed = [c["name"] for c in doc.get("checks", []) if not c["passed"]]
        state = "ERROR" if doc.get("error") else "FAIL" if failed else "pass"
        why = f"  ({doc['error']})" if doc.get("error") else \
            f"  ({'; '.join(failed)})" if failed else ""
        if self.bar:
            self.bar.write("\r\033[K")
        self.out.write(f"[{self.done:{len(str(self.total))}}/{self.total}] {state:5} "
                       f"{doc['case_id']}  cpu {doc.get('cpu_s', 0.0):.1f} s"
                       f"{' (resumed)' if resumed else ''}{why}\n")
        self.out.flush()
        if self.bar:
            width = 30
            filled = width * self.done // max(self.total, 1)
            self.bar.write(f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/"
                           f"{self.total} {time.monotonic() - self.start:.0f} s")
            self.bar.flush()

    def close(self) -> None:
        if self.bar:
            self.bar.write("\r\033[K")
            self.bar.flush()


def _out_dir(args: argparse.Namespace) -> tuple[Path, dict[str, Any] | None]:
    """DIR and, with ``--resume``, the campaign that was started there."""
    if args.resume is None:
        if args.out is None:
            raise UserInputError("nightly: give --out DIR (or --resume DIR)")
        return Path(args.out), None
    resume = Path(args.resume)
    if args.out is not None and Path(args.out).resolve() != resume.resolve():
        raise UserInputError("--resume DIR continues the night in DIR: drop --out or give "
                             "the same directory")
    try:
        campaign = json.loads((resume / CAMPAIGN_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise UserInputError(f"--resume {resume}: no nightly campaign was started there "
                             f"({CAMPAIGN_FILE} missing or unreadable)") from None
    return resume, campaign


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench nightly``."""
    nightly = sub.add_parser("nightly", help="the nightly simulated bench campaign")
    nightly.add_argument("--out", type=Path, metavar="DIR",
                         help="where junit.xml, nightly.json, report.html and kept cases go")
    nightly.add_argument("--seeds", type=a.SEEDS, default=3, metavar="N",
                         help="seeds per scenario (default 3)")
    nightly.add_argument("--workers", type=a.WORKERS, default=None, metavar="N",
                         help="local worker processes (default: the number of cores)")
    nightly.add_argument("--scheduler", metavar="ADDRESS",
                         help="a Dask scheduler, tls://HOST:PORT (runs our code: trusted "
                              "networks only)")
    nightly.add_argument("--history", type=Path, metavar="FILE",
                         help="the trend store (default: the configured store)")
    nightly.add_argument("--only", metavar="SCENARIO", help="one scenario, by file name")
    nightly.add_argument("--resume", type=Path, metavar="DIR",
                         help="continue a night that was killed, in its DIR")
    nightly.add_argument("--scenarios", type=Path, metavar="DIR",
                         help="another folder of nightly scenario files")
    nightly.add_argument("--timeout", type=a.TIMEOUT, default=600.0, metavar="S",
                         help="per-case timeout, seconds (default 600)")
    nightly.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    nightly.set_defaults(func=run_nightly)


def run_nightly(args: argparse.Namespace) -> int:
    """The command; bad input raises UserInputError before anything is written."""
    out, campaign = _out_dir(args)
    scen_dir = Path(args.scenarios) if args.scenarios else DEFAULT_DIR
    seeds, only = args.seeds, args.only
    if campaign is not None:  # a resumed night keeps its own set of cases
        seeds, only = campaign["seeds"], campaign["only"]
        scen_dir = Path(campaign["scenarios"])
    scenarios = load_dir(scen_dir, only)
    history_path = Path(args.history) if args.history else \
        Path(load_config(args.config).store.path)
    if args.workers is not None and args.scheduler is not None:
        raise UserInputError("--workers is for the local pool; a --scheduler's cluster "
                             "has its own workers")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise UserInputError(f"--scheduler {args.scheduler}: give tcp://HOST:PORT or "
                             "tls://HOST:PORT")
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out}: exists and is not a directory")
    with Store.open(history_path):  # an unusable history is bad input, found before the night
        pass
    now = dt.datetime.now(dt.UTC)
    night = campaign["night"] if campaign else now.strftime("%Y-%m-%dT%H:%M:%SZ")
    # absolute: a case's process runs in the repository, not in the caller's folder
    specs = [CaseSpec(str(s.path.resolve()), seed, str(out.resolve()), args.timeout)
             for s in scenarios for seed in range(1, seeds + 1)]
    ids = [case_id(s.name, s.procedure, seed)
           for s in scenarios for seed in range(1, seeds + 1)]
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results").mkdir(exist_ok=True)
        if campaign is None:
            write_atomic(out / CAMPAIGN_FILE, json.dumps(
                {"night": night, "seeds": seeds, "only": only,
                 "scenarios": str(scen_dir.resolve())}) + "\n")
    except OSError as exc:
        raise UserInputError(f"--out {out}: cannot write there ({exc.strerror or exc})"
                             ) from None
    print(f"nightly {night}: {len(specs)} cases ({len(scenarios)} scenarios × {seeds} "
          f"seed{'s' if seeds != 1 else ''}) into {out}", flush=True)
    return _campaign(args, out, night, specs, ids, history_path, seeds)


def _campaign(args: argparse.Namespace, out: Path, night: str, specs: list[CaseSpec],
              ids: list[str], history_path: Path, seeds: int) -> int:
    wall0 = time.monotonic()
    progress = Progress(len(specs))
    results: dict[str, dict[str, Any]] = {}
    for cid in ids:  # finished before a kill: kept, not run again
        path = out / "results" / f"{cid}.json"
        if path.exists():
            try:
                results[cid] = json.loads(path.read_text(encoding="utf-8"))
                progress.case(results[cid], resumed=True)
            except ValueError:
                path.unlink()
    todo = [s for s, cid in zip(specs, ids, strict=True) if cid not in results]
    infra: str | None = None
    client = None
    stream: Any = None
    try:
        if args.scheduler is not None:
            client = ex.connect(args.scheduler)
            stream = ex.run_dask(todo, client)
        else:
            stream = ex.run_local(todo, args.workers or os.cpu_count() or 1)
        for doc in stream if todo else ():
            doc["git_sha"] = doc.get("git_sha") or ex.git_sha()
            write_atomic(out / "results" / f"{doc['case_id']}.json", json.dumps(doc) + "\n")
            results[doc["case_id"]] = doc
            progress.case(doc)
    except ex.InfrastructureError as exc:
        infra = str(exc)
    finally:  # also on Ctrl-C / SIGTERM: the pool kills its case processes
        if stream is not None:
            stream.close()
        progress.close()
        if client is not None:
            client.close()
    cases = [results[cid] for cid in ids if cid in results]
    sha = ex.git_sha()
    with Store.open(history_path) as store:
        judgements = judge_cases(store, [c for c in cases if not c.get("error")], night)
        already = any(r.night == night for r in store.trends(case_id=ids[0])) if ids else True
        if not already and infra is None:
            store.add_trends(trend_rows([c for c in cases if not c.get("error")], night,
                                        "nightly", __version__, sha))
        past = history(store, ids)
    failed = sum(1 for c in cases if not c.get("error") and not c["passed"])
    errors = sum(1 for c in cases if c.get("error")) + (len(ids) - len(cases))
    regressions = sum(len(c.get("regressions", [])) for c in cases)
    doc = {"night": night, "campaign": "nightly", "software_version": __version__,
           "git_sha": sha, "started_at": night, "seeds": seeds, "wall_s":
           time.monotonic() - wall0, "history": str(history_path),
           "load_average": _loadavg(), "infrastructure_error": infra,
           "summary": {"cases": len(ids), "finished": len(cases), "failed": failed,
                       "errors": errors, "regressions": regressions},
           "cases": cases, "judgements": judgements}
    from reports.nightly_report import render

    write_atomic(out / "junit.xml", junit_xml(doc))
    write_atomic(out / "nightly.json", nightly_json(doc))
    write_atomic(out / "report.html", render(doc, past))
    print(f"nightly {night}: {len(ids)} cases, {len(ids) - failed - errors} passed, "
          f"{failed} failed, {errors} errors, {regressions} regressions in "
          f"{doc['wall_s']:.0f} s; {out / 'junit.xml'}, {out / 'report.html'}")
    if infra is not None:
        print(f"magbench: infrastructure error: {infra}", file=sys.stderr)
    if errors:
        return EXIT_INFRA
    if failed:
        return EXIT_FAILED
    return EXIT_REGRESSION if regressions else 0


def _loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return None
