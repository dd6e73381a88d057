"""``magbench calibrate SAMPLES.csv``: K and b solved from a samples file, off the bench."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bench.app import arguments as a
from bench.errors import UserInputError

if TYPE_CHECKING:  # the solvers load when a calibration runs
    from bench.calibration import CalibrationResult


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench calibrate``."""
    cal = sub.add_parser("calibrate", help="solve K and b from a samples CSV")
    cal.add_argument("samples", metavar="SAMPLES.csv", type=Path)
    cal.add_argument("--method", choices=("pso", "so", "iso", "lm", "auto"), default="auto")
    cal.add_argument("--field", type=a.FINITE, metavar="UT", help="site survey total field (µT)")
    cal.add_argument("--dip", type=a.FINITE, metavar="DEG", help="site survey dip (deg)")
    cal.add_argument("--lat", type=a.FINITE, metavar="DEG", help="latitude for the field model")
    cal.add_argument("--lon", type=a.FINITE, metavar="DEG", help="longitude for the field model")
    cal.add_argument("--alt", type=a.FINITE, metavar="M", default=0.0, help="altitude (m)")
    cal.add_argument("--date", type=a.date, metavar="YYYY-MM-DD", help="date for the model")
    cal.add_argument("--seed", type=a.SEED, metavar="N")
    cal.add_argument("--population", type=a.POPULATION, default=20, metavar="N")
    cal.add_argument("--iterations", type=a.ITERATIONS, default=600, metavar="N")
    cal.add_argument("--search", choices=("data", "paper"), default="data",
                     help="how pso, so and iso search: coordinates and box from the data "
                          "(data) or the paper's eq. 12 box, plain coordinates and ISO's "
                          "literal eq. 17 (paper)")
    cal.add_argument("--robust", choices=("soft_l1", "huber", "cauchy"),
                     help="robust loss for --method lm")
    cal.add_argument("--thermal", choices=("auto", "off", "linear"), default="auto",
                     help="temperature model: fitted when the data span enough temperature "
                          "(auto), never (off) or always (linear; needs temp_c)")
    cal.add_argument("--json", type=Path, metavar="OUT", help="write the result as JSON")
    cal.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from bench.calibration import calibrate
    from bench.geomag import resolve_reference
    from bench.reference.samples import load_csv

    if args.json is not None and not args.json.parent.is_dir():
        raise UserInputError(f"--json {args.json}: folder {args.json.parent} does not exist; "
                             "create it or choose another path")
    if args.json is not None and args.json.is_dir():
        raise UserInputError(f"--json {args.json} is a folder; give a file name, e.g. "
                             f"{args.json / 'result.json'}")
    samples = load_csv(args.samples)
    ref = resolve_reference(field_uT=args.field, dip_deg=args.dip, lat_deg=args.lat,
                            lon_deg=args.lon, alt_m=args.alt, when=args.date)
    try:
        result = calibrate(samples, args.method, field_uT=ref.total_uT, dip_deg=ref.dip_deg,
                           seed=args.seed, population=args.population,
                           iterations=args.iterations, robust_loss=args.robust,
                           thermal=args.thermal, search=args.search)
    except np.linalg.LinAlgError as exc:
        raise UserInputError(
            f"{args.method}: the solver broke down on these data ({exc}); the readings do not "
            "determine the model — record more attitudes or check the mx,my,mz columns"
        ) from None
    print(format_summary(args.samples, len(samples), ref.source, result))
    if args.json is not None:
        doc = result.to_json()
        doc["reference_source"] = ref.source
        doc["declination_deg"] = ref.declination_deg
        write_json_atomic(args.json, doc)
        print(f"wrote {args.json}")
    return 0


def format_summary(path: Path, n: int, source: str, result: CalibrationResult) -> str:
    m = result.metrics
    obs = result.observability
    rank = f"rank {obs.rank}/12, condition {obs.condition:.3g}"
    if obs.identified == "full":
        verdict = f"all 12 parameters identified ({rank})"
    elif obs.identified == "heading-plane":
        verdict = ("heading identified in the rotation plane (sub-model); full model not "
                   f"identifiable: {rank}, because")
    else:
        verdict = f"NOT identifiable ({rank})"
    K = np.array2string(result.K, precision=6, suppress_small=True, prefix="  K = ")
    lines = [
        f"{path}: {n} samples, method {result.method} ({result.model} model)",
        f"reference: {result.field_ref_uT:.3f} µT, dip {result.dip_ref_deg:.3f}° — {source}",
        f"  K = {K}",
        "  b = " + np.array2string(result.b, precision=4, suppress_small=True) + " µT",
        f"field error: rms {m['field_error_rms_uT']:.4f} µT, max {m['field_error_max_uT']:.4f}"
        f" µT; dip error rms {m['dip_error_rms_deg']:.4f}°",
        f"observability: {verdict}",
    ]
    lines += [f"  - {msg}" for msg in obs.unobservable]
    lines += [f"note: {note}" for note in result.notes]
    lines += [f"WARNING: {warning}" for warning in result.warnings]
    lines.append(f"solver time {result.runtime_s * 1e3:.1f} ms, {result.evaluations} evaluations")
    return "\n".join(lines)


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write to a temporary name, then rename: a reader never sees half a file."""
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserInputError(f"--json {path}: cannot write it ({exc.strerror or exc}); "
                             "choose another path") from None

