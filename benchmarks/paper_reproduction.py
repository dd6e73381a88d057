"""The seed paper's two experiments reproduced on the simulated bench (issue 21).

    .venv/bin/python benchmarks/paper_reproduction.py [--seeds 5] [--out paper-reproduction.html]
        [--population 20] [--iterations 600] [--keep DIR]

Runs the turntable sweep and the simulated drilling through the real procedures in
lock-step with the paper's Table 2 sensor (``paper_experiments.py``), solves the samples
with PSO, SO and ISO (``--search paper`` and ``--search data``) over the seeds, lm and auto
beside them, and writes one self-contained HTML page (``reports.paper_page``): Table 2 in
the paper's layout, Figs. 3, 5 and 6 redrawn, the summary with the noise floor, and what
reproduced.  Prints the summary and one ``TARGET`` line per claim the bench can check;
exits 0 whether they pass (``benchmarks/targets.py``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from paper_experiments import Plan, run_experiments
from targets import target

from reports import paper
from reports.paper_page import TargetLine, render_page
from reports.paper_scores import Experiment, summarise

# The paper's claims as targets: ours must do at least as well as it says ISO does.
ISO_LABEL = "iso --search data"


def claims(drilling: Experiment) -> list[tuple[str, float, str, float]]:
    """(name, value, op, limit) per claim the bench can check: ISO's field error range
    against ±0.2 µT, its azimuth MAE less the constant heading reference against 2.1° and
    against 1.5 × the floor, every optimiser's mean run time against the paper's.  The
    azimuth MAE with the constant is printed, not judged: one-axis data cannot fix that
    constant, so no method on the bench can be held to it (the page says why)."""
    iso = summarise(drilling, ISO_LABEL)
    floor = drilling.floor
    p = paper.TABLE2
    checks = [
        ("paper_iso_field_range_uT", iso.field_range_uT, "<=", p["iso"].field_error_uT),
        ("paper_iso_azimuth_mae_less_constant_deg", iso.azimuth_less_constant_deg, "<=",
         p["iso"].azimuth_mae_deg),
        ("paper_iso_azimuth_vs_floor", iso.azimuth_less_constant_deg
         / floor.azimuth_mae_less_constant_deg, "<=", 1.5),
    ]
    for method in paper.METHODS:
        for search in ("paper", "data"):
            s = summarise(drilling, f"{method} --search {search}")
            checks.append((f"paper_{method}_{search}_runtime_s", s.runtime_s, "<=",
                           p[method].runtime_s))
    return checks


def print_summary(exp: Experiment) -> None:
    floor = exp.floor
    print(f"\n{exp.name} ({exp.procedure}, run {exp.run_uid}, {len(exp.samples)} samples; "
          f"means over {exp.seeds} seeds)")
    print(f"  {'method':20} {'±µT':>7} {'rms µT':>7} {'az MAE °':>9} {'less const °':>12} "
          f"{'time ms':>8} {'warned':>6}   paper: ±µT  az°  time s")
    for label in exp.labels():
        s = summarise(exp, label)
        p = paper.TABLE2.get(label.split(" ")[0]) if exp.name == "drilling" else None
        mine = (f"  {label:20} {s.field_range_uT:7.3f} {s.field_rms_uT:7.3f} "
                f"{s.azimuth_mae_deg:9.3f} {s.azimuth_less_constant_deg:12.3f} "
                f"{1e3 * s.runtime_s:8.1f} {s.warned:4}/{exp.seeds}")
        theirs = f"   {p.field_error_uT:10.1f} {p.azimuth_mae_deg:4.1f} {p.runtime_s:7.2f}" \
            if p else ""
        print(mine + theirs)
    print(f"  {'noise floor':20} {floor.field_range_uT:7.3f} {floor.field_rms_uT:7.3f} "
          f"{floor.azimuth_mae_deg:9.3f} {floor.azimuth_mae_less_constant_deg:12.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="optimiser seeds (default 5)")
    parser.add_argument("--population", type=int, default=paper.POPULATION)
    parser.add_argument("--iterations", type=int, default=paper.ITERATIONS)
    parser.add_argument("--out", type=Path, default=Path("paper-reproduction.html"),
                        help="the page (default paper-reproduction.html)")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="keep the runs' stores under DIR (for `magbench report`)")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.population < 4 or args.iterations < 1:
        parser.error("--seeds must be at least 1, --population 4 and --iterations 1")
    folder = args.out.resolve().parent
    if not folder.is_dir():  # said before minutes of runs, not after them
        parser.error(f"--out: the folder {folder} does not exist; create it or choose another")
    start = time.monotonic()
    plan = Plan(seeds=args.seeds, population=args.population, iterations=args.iterations)
    experiments = run_experiments(plan, args.keep)
    for exp in experiments.values():
        print_summary(exp)
    print("\ntargets (the paper's claims, on the drilling run)")
    lines = [TargetLine(*check, target(*check)) for check in claims(experiments["drilling"])]
    iso = summarise(experiments["drilling"], ISO_LABEL)
    print(f"  info  ISO azimuth MAE against the true heading, its constant included: "
          f"{iso.azimuth_mae_deg:.2f}° (the paper: {paper.TABLE2['iso'].azimuth_mae_deg:g}°; "
          "not judged: one-axis data cannot fix the constant)")
    wall = time.monotonic() - start
    command = "benchmarks/paper_reproduction.py " + shlex.join(sys.argv[1:] if argv is None
                                                               else argv)
    try:
        args.out.write_text(render_page(experiments, lines, wall, command.strip()),
                            encoding="utf-8")
    except OSError as exc:
        print(f"paper_reproduction: error: cannot write {args.out}: {exc.strerror}",
              file=sys.stderr)
        return 2
    print(f"\nwrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB) in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
