"""Benchmark: the nightly campaign's cost.  Each default scenario runs once (seed 1) in a
process of its own, as the local pool runs it; its CPU time (the case's own
``time.process_time()``, which the machine's load distorts little) projects the default set
(× the seeds) onto two cores.

    .venv/bin/python benchmarks/nightly_campaign.py [--seeds 3] [--cores 2]

Prints the per-case CPU and wall times and the load average, then TARGET lines
(``benchmarks/targets.py``): the projection within the 10 minutes the issue allows, and
two runs of one case giving the same figures (timings excluded).  Exit status 0 either way.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.app.nightly.case import CaseSpec, is_timing  # noqa: E402
from bench.app.nightly.execution import run_local  # noqa: E402
from bench.app.nightly.scenarios import DEFAULT_DIR, load_dir  # noqa: E402

LIMIT_S = 600.0  # the default set within 10 minutes on this 2-core machine


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--cores", type=int, default=2)
    args = parser.parse_args()
    scenarios = load_dir(DEFAULT_DIR)
    print(f"load average before: {loadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        specs = [CaseSpec(str(s.path), 1, tmp) for s in scenarios]
        start = time.monotonic()
        docs = {d["case_id"]: d for d in run_local(specs, 1)}  # one at a time: clean CPU
        wall = time.monotonic() - start
        again = next(iter(run_local([specs[0]], 1)))
    print(f"load average after: {loadavg()}")
    print(f"{'case':44} {'CPU s':>7} {'wall s':>7}  error")
    for cid, d in sorted(docs.items()):
        print(f"{cid:44} {d['cpu_s']:7.1f} {d['wall_s']:7.1f}  {d['error'] or ''}")
    cpu = sum(d["cpu_s"] for d in docs.values())
    projected = cpu * args.seeds / args.cores
    print(f"{len(docs)} cases, CPU {cpu:.1f} s, wall {wall:.1f} s (one worker); the default "
          f"set ({len(docs) * args.seeds} cases) projects to {projected:.0f} s on "
          f"{args.cores} cores")
    target("nightly_default_set_projected_s", projected, "<=", LIMIT_S)
    first = docs[again["case_id"]]
    same = all(first["figures"][k]["value"] == again["figures"][k]["value"]
               for k in first["figures"] if not is_timing(k))
    target("nightly_case_repeats_exactly", float(same), ">=", 1.0)


if __name__ == "__main__":
    main()
