"""The paper's optimisers on the bench's own data shapes (issue 20): pso, so, iso on random
coupled sensors, each shape scored against its noise floor.

    .venv/bin/python benchmarks/optimizer_shapes.py [--sensors 30] [--search data,paper]
                                                    [--methods pso,so,iso] [--json OUT]

Sensors and shapes: ``sim_drivers/coupled.py`` (L diagonal 0.8–1.25, off-diagonal ±0.25,
b ±30 µT, σ = 0.05 µT; one-axis sweep, drilling spin, 38 stations × 20, full attitude),
``magbench calibrate``'s defaults (20 × 600, seed = the sensor's number).  For each search
it prints the 4 × 3 table of ratios to the floor (range over the sensors; ``W`` counts the
results carrying the "do not use" warning, ``silent`` those worse than 2 × without it),
then per method: the fraction converged (``convergence.py``: within the classical fit's
99 % region), median and worst ratio, and the evaluations until the best objective was
within 1.1 × its final value (median).  ``TARGET`` lines (issue 20's checks): for
``--search data`` every one-axis case ≤ 2 ×, at least 90 % of stations and full attitude
≤ 1.5 ×, no silent miss; for ``--search paper`` no silent miss.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from targets import target  # benchmarks/targets.py, beside this script

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_drivers.coupled import ONE_AXIS, SHAPES, Score, score  # noqa: E402

METHODS = ("pso", "so", "iso")
LABELS = {"sweep": "one-axis sweep", "spin": "drilling spin", "stations": "38 stations",
          "full": "full attitude"}


def run(search: str, sensors: int, methods: tuple[str, ...]) -> list[Score]:
    scores = []
    for shape in SHAPES:
        for method in methods:
            start = time.process_time()
            scores += [score(shape, s, method, search) for s in range(sensors)]
            print(f"  {search} {shape} {method}: {time.process_time() - start:.1f} CPU-s",
                  file=sys.stderr, flush=True)
    return scores


def cell(rows: list[Score]) -> str:
    ratios = [r.ratio for r in rows]
    warned = sum(r.warned for r in rows)
    silent = sum(r.silent_miss for r in rows)
    text = f"{min(ratios):.2f}–{max(ratios):.3g} ×"
    return text + (f", {warned} W" if warned else "") + (f", {silent} silent" if silent else "")


def table(scores: list[Score], methods: tuple[str, ...]) -> str:
    lines = ["| shape | " + " | ".join(m.upper() for m in methods) + " |",
             "|---|" + "---|" * len(methods)]
    for shape in SHAPES:
        cells = [cell([r for r in scores if r.shape == shape and r.method == m])
                 for m in methods]
        lines.append(f"| {LABELS[shape]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_method(scores: list[Score], methods: tuple[str, ...]) -> str:
    lines = [f"  {'method':6} {'converged':>10} {'median ×':>9} {'worst ×':>9} "
             f"{'evals to 1.1× final':>20}"]
    for m in methods:
        rows = [r for r in scores if r.method == m]
        converged = sum(not r.warned for r in rows) / len(rows)
        reach = [r.to_within_10pct for r in rows if r.to_within_10pct is not None]
        median = statistics.median(r.ratio for r in rows)
        lines.append(f"  {m:6} {100 * converged:9.0f} % {median:9.3f}"
                     f" {max(r.ratio for r in rows):9.3g} {statistics.median(reach):20.0f}")
    return "\n".join(lines)


def checks(search: str, scores: list[Score]) -> list[tuple[str, float, str, float]]:
    out = [(f"optimizer_shapes_{search}_silent_misses", sum(r.silent_miss for r in scores),
            "<=", 0)]
    if search == "data":
        one_axis = [r.ratio for r in scores if r.shape in ONE_AXIS]
        out.append(("optimizer_shapes_data_one_axis_worst_ratio", max(one_axis), "<=", 2.0))
        for shape in ("stations", "full"):
            for m in sorted({r.method for r in scores}):
                rows = [r for r in scores if r.shape == shape and r.method == m]
                share = sum(r.ratio <= 1.5 for r in rows) / len(rows)
                out.append((f"optimizer_shapes_data_{shape}_{m}_share_within_1_5x", share,
                            ">=", 0.9))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensors", type=int, default=30)
    parser.add_argument("--search", default="data,paper")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--json", type=Path, help="write every score as JSON")
    args = parser.parse_args()
    methods = tuple(args.methods.split(","))
    verdicts, doc = [], {}
    for search in args.search.split(","):
        scores = run(search, args.sensors, methods)
        print(f"\n--search {search}: {args.sensors} sensors, 20 × 600, ratio to the noise floor "
              "(W: warned \"do not use\"; silent: > 2 × without the warning)\n")
        print(table(scores, methods))
        print()
        print(per_method(scores, methods))
        verdicts += checks(search, scores)
        doc[search] = [vars(r) | {"silent_miss": r.silent_miss} for r in scores]
    print("\ntargets")
    for check in verdicts:
        target(*check)
    if args.json:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0  # a missed target is a MISS line; run_all.py judges


if __name__ == "__main__":
    sys.exit(main())
