"""Run every benchmark, then judge: what ``make bench`` runs.

    .venv/bin/python benchmarks/run_all.py [script ...]

Each script in ``SCRIPTS`` (or only those named) runs to the end as a subprocess of this
interpreter, its output streamed through as it comes.  The ``TARGET`` lines they print
(``benchmarks/targets.py``) are collected, and at the end a summary lists the counts, every
MISS, and every script that crashed or exited non-zero.  Exit status 1 if anything missed or
crashed, else 0.  A new benchmark script goes into ``SCRIPTS``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from targets import parse

HERE = Path(__file__).resolve().parent
SCRIPTS = ("optimizers.py", "optimizer_shapes.py", "sim_revolution.py", "frame_parser.py",
           "sensor_parse.py", "sensor_reply_latency.py", "modbus_poll.py", "store_write.py",
           "cal_binary32.py", "lab_sync.py", "lab_certificates.py", "lab_rls.py", "web.py",
           "lockstep_run.py", "pairing_spin.py", "uncertainty_mc.py", "nightly_campaign.py",
           "paper_reproduction.py")


@dataclass
class Outcome:
    script: str
    returncode: int = 0
    seconds: float = 0.0
    passed: list[str] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    malformed: list[str] = field(default_factory=list)  # began with TARGET, did not parse


def run(script: str) -> Outcome:
    out = Outcome(script)
    print(f"\n===== {script} =====", flush=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONIOENCODING": "utf-8"}
    start = time.perf_counter()
    with subprocess.Popen([sys.executable, str(HERE / script)], stdout=subprocess.PIPE,
                          text=True, encoding="utf-8", errors="replace", env=env) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            text = line.rstrip("\r\n")
            if not text.startswith("TARGET "):
                continue
            parsed = parse(text)
            if parsed is None:
                out.malformed.append(text)
            else:
                (out.passed if parsed[4] else out.missed).append(text)
    out.returncode = proc.returncode
    out.seconds = time.perf_counter() - start
    return out


def summary(outcomes: list[Outcome]) -> bool:
    """Print the summary; True if nothing missed or crashed."""
    passed = sum(len(o.passed) for o in outcomes)
    missed = [(o.script, line) for o in outcomes for line in o.missed]
    malformed = [(o.script, line) for o in outcomes for line in o.malformed]
    crashed = [o for o in outcomes if o.returncode != 0]
    print("\n===== benchmark summary =====")
    for o in outcomes:
        status = "ok" if o.returncode == 0 else f"EXIT {o.returncode}"
        print(f"  {o.script:<20} {status:<8} {len(o.passed):>3} PASS {len(o.missed):>3} MISS"
              f"  {o.seconds:7.1f} s")
    print(f"targets: {passed} PASS, {len(missed)} MISS")
    for script, line in missed:
        print(f"  {script}: {line}")
    for script, line in malformed:
        print(f"  {script}: malformed target line: {line}")
    for o in crashed:
        how = f"killed by signal {-o.returncode}" if o.returncode < 0 else \
            f"exited {o.returncode}"
        print(f"  {o.script}: CRASHED ({how}; see its output above)")
    ok = not (missed or malformed or crashed)
    print("bench: all targets met" if ok else
          f"bench: FAILED ({len(missed)} missed, {len(malformed)} malformed, "
          f"{len(crashed)} crashed)")
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scripts", nargs="*", metavar="script",
                    help=f"which to run (default all: {', '.join(SCRIPTS)})")
    args = ap.parse_args()
    unknown = sorted(set(args.scripts) - set(SCRIPTS))
    if unknown:
        ap.error(f"not a benchmark: {', '.join(unknown)} (one of {', '.join(SCRIPTS)})")
    outcomes = [run(script) for script in (args.scripts or SCRIPTS)]
    return 0 if summary(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
