"""``magbench tool load`` and ``magbench tool read``: the calibration inside the sub itself.

``load`` writes a calibration into the sub's non-volatile memory (protocol version 2,
``docs/sensor-sub-protocol.md``), commits it, reads it back and compares it, as a recorded
and sealed ``tool-load`` run.  Everything that can refuse refuses first, before a byte is
written (exit 2): the source (a finished, identified, full-model, right-handed,
warning-free multi-position calibration, or an approved certificate's coefficients), and
the sub on the line (protocol version 2, the calibration's serial).  A load that fails, or
whose read-back differs, is exit 1 with the run recorded failed; the sub's own checks mean
its previous block is then still active.  ``read`` prints the active block.
"""

from __future__ import annotations

import argparse
import re
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.app.arguments import Subparsers
from bench.app.bench_factory import connected_sensor, maybe_simulated, open_bench
from bench.app.key_commands import add_bench_key_options, bench_sealer, keys_folder
from bench.app.lab_certificates import lab_configured, office_book
from bench.app.runner import EXIT_FAILED, execute_on, seal_line
from bench.certification.builder import applied_run, refuse_uncertifiable
from bench.certification.model import Certificate
from bench.config import RUN_UID_PATTERN, load_config
from bench.errors import UserInputError
from bench.run.calibrations import CALIBRATION_PROCEDURE, TOOL_LOAD, auto_result
from bench.run.engine import RunSummary
from bench.run.operator import Operator
from bench.run.procedure import Procedure, RunContext
from bench.store import Store
from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf
from drivers import sensor_loader as loader
from drivers.sensor_sub import SensorSub

_RUN_UID = re.compile(rf"^({RUN_UID_PATTERN}|\d+)$", re.IGNORECASE)


def add_parsers(sub: Subparsers) -> None:
    """``magbench tool load`` and ``magbench tool read``."""
    tool = sub.add_parser("tool", help="the calibration inside the sensor sub: load, read")
    actions = tool.add_subparsers(dest="tool_command", required=True, metavar="ACTION")
    load = actions.add_parser("load", help="write a calibration into the sub, commit it, "
                                           "read it back and compare (a tool-load run)")
    load.add_argument("source", metavar="RUN|CERTIFICATE",
                      help="a multi-position calibration run (id or uid) or an approved "
                           "certificate's number (a re-flash)")
    load.add_argument("--operator", required=True, metavar="NAME",
                      help="operator name for the record")
    _bench_options(load)
    add_bench_key_options(load, "the tool-load run")
    load.set_defaults(func=cmd_load)
    read = actions.add_parser("read", help="print the sub's active calibration block")
    _bench_options(read)
    read.set_defaults(func=cmd_read)


def _bench_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")
    parser.add_argument("--sim", action="store_true",
                        help="the simulated sub (its memory kept in sim-state/ beside the "
                             "store)")
    parser.add_argument("--scenario", type=Path, metavar="FILE.toml",
                        help="with --sim: the simulated sub's scenario (e.g. [sensor] "
                             "cal_storage = \"binary32\", protocol_version = 1)")


def _scenario(args: argparse.Namespace) -> Any:
    if args.scenario is None:
        return None
    if not args.sim:
        raise UserInputError("--scenario needs --sim")
    from sim_drivers.scenario import load_scenario

    return load_scenario(args.scenario)


# --- the source ----------------------------------------------------------------------

def block_from_source(store: Store, source: str) -> cb.CalBlock:
    """The block to load from ``source``, refused (UserInputError) unless it may be loaded."""
    if _RUN_UID.match(source):
        return block_from_run(store, source)
    return block_from_certificate(store, source)


def _configured_block(store: Store, config: Any, source: str) -> cb.CalBlock:
    """A certificate's block from the lab store where there is one (the lab numbers the
    certificates), else ``block_from_source`` on the bench's store."""
    if not _RUN_UID.match(source) and lab_configured(config):
        with office_book(config, source) as book:
            return block_from_certificate(book, source)
    return block_from_source(store, source)


def block_from_run(store: Store, key: str, certificate: str = "") -> cb.CalBlock:
    run = store.get_run(key)
    if run.procedure != CALIBRATION_PROCEDURE or run.status != "finished":
        raise UserInputError(f"run {run.uid} is a {run.status} {run.procedure} run; give a "
                             f"finished {CALIBRATION_PROCEDURE} calibration or a certificate")
    auto = auto_result(store, run)
    if auto is None:
        raise UserInputError(f"calibration {run.uid} has no auto result to load")
    if auto.model != "full":
        raise UserInputError(f"calibration {run.uid} is a {auto.model} model; only a full "
                             "(12-parameter) model can be loaded into the sub")
    try:
        refuse_uncertifiable(run.uid, auto)
    except UserInputError as exc:
        raise UserInputError(str(exc).replace("certified", "loaded")) from None
    serial = (run.devices.get("sensor") or {}).get("serial")
    if not serial:
        raise UserInputError(f"calibration {run.uid} has no sensor serial; it cannot be loaded")
    thermal = auto.thermal or {}
    linear = thermal.get("model") == "linear"
    return _block(np.asarray(auto.K), np.asarray(auto.b), serial, run.uid, certificate,
                  thermal.get("t_ref_c") if linear else None,
                  thermal.get("db_dT_uT_per_c") if linear else None,
                  thermal.get("dk_dT_per_c") if linear else None)


def block_from_certificate(store: Store, number: str) -> cb.CalBlock:
    """An approved certificate's coefficients (a re-flash), exactly as it states them."""
    stored = store.certificate(number)
    if stored.state != "approved":
        raise UserInputError(f"certificate {number} is {stored.state}; only an approved "
                             "certificate can be loaded")
    cert = Certificate.from_dict(stored.document)
    co = cert.coefficients
    if co.model != "full" or co.handedness != "right":
        raise UserInputError(f"certificate {number} states a {co.handedness}-handed "
                             f"{co.model} model; it cannot be loaded")
    calibration = applied_run(store, store.get_run(stored.run_id)) or ""
    linear = co.thermal_model == "linear"
    return _block(np.asarray(co.K), np.asarray(co.b), cert.item.serial, calibration, number,
                  co.t_ref_c if linear else None, co.db_dT_uT_per_c, co.dk_dT_per_c)


def _block(K: np.ndarray, b: np.ndarray, serial: str, run: str, certificate: str,
           t_ref: float | None, db: Any, dk: Any) -> cb.CalBlock:
    try:
        block = cb.CalBlock(
            K=tuple(float(x) for x in K.reshape(9)),
            b=(float(b[0]), float(b[1]), float(b[2])), serial=serial, run_uid=run,
            certificate=certificate, t_ref_c=None if t_ref is None else float(t_ref),
            db_dT_uT_per_c=_three(db), dk_dT_per_c=_three(dk))
        block.encode()  # a text too long for the block is refused before anything moves
        return block
    except (cb.CalBlockError, ValueError) as exc:
        raise UserInputError(f"calibration {run}: {exc}; it cannot be loaded") from None


def _three(values: Any) -> tuple[float, float, float]:
    v = [0.0, 0.0, 0.0] if values is None else [float(x) for x in values]
    return v[0], v[1], v[2]


# --- the run -------------------------------------------------------------------------

class ToolLoad(Procedure):
    """Write, commit, read back and compare one block: the run of ``magbench tool load``.
    Not in the procedure registry: it needs the block and the sub's driver, given here."""

    name = TOOL_LOAD
    version = "1.0"
    summary = "load a calibration block into the sensor sub and verify its read-back"

    def __init__(self, block: cb.CalBlock, sensor: SensorSub) -> None:
        self.block, self.sensor = block, sensor

    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        outcome = ctx.step("write, commit and read back the calibration block",
                           lambda: loader.load(self.sensor, self.block))
        back = outcome.read_back
        deviation = max((abs(a - c) / abs(a) if a else abs(c)) for a, c in
                        zip(self.block.values(), back.values(), strict=True))
        ctx.measure("read-back relative deviation", deviation, "1",
                    high=cb.BINARY32_REL if outcome.binary32 else 0.0)
        data = {"block_crc": f"{outcome.active_crc:08X}",
                "written_crc": f"{outcome.written_crc:08X}",
                "calibration_run": self.block.run_uid,
                "certificate": self.block.certificate or None,
                "serial": self.block.serial, "binary32": outcome.binary32,
                "chunks_rewritten": outcome.rewrites}
        ctx.results.update(data)
        ctx.log(f"calibration {self.block.run_uid} active in sub {self.block.serial}: block "
                f"CRC-32 {outcome.active_crc:08X}, read back "
                + ("within binary32 rounding" if outcome.binary32 else "bit for bit"),
                data=data)


class _NoOperator:
    """A tool load asks nothing: a recoverable device error ends it (load again)."""

    def prompt(self, message: str, kind: str = "info", data: Any = None) -> None:
        return None

    def choose(self, message: str, options: Any, kind: str = "choose",
               data: Any = None) -> str:
        return "abort"


def cmd_load(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    scenario = _scenario(args)
    sealer = bench_sealer(args, config)
    with Store.open(config.store.path) as store:
        block = _configured_block(store, config, args.source)
        with open_bench(config, sim=args.sim, lockstep=args.sim, scenario=scenario) as bench:
            summary = load_into(bench, store, block, args.source, args.operator,
                                sealer=sealer)
        print(load_line(block, summary))
        print(seal_line(store, summary.run, sealer, keys_folder(args, config)))
    return 0 if loaded(summary) else EXIT_FAILED


def load_into(bench: Any, store: Store, block: cb.CalBlock, source: str, operator_name: str,
              operator: Operator | None = None, sealer: Any = None,
              subscribers: Sequence[Any] = ()) -> RunSummary:
    """The ``tool-load`` run of ``block`` on an open bench: the sub checked first (refused,
    UserInputError, before anything is written), then written, committed and read back.
    The one load of the CLI, the console and the nightly."""
    check_sub(bench.sensor, block)
    return execute_on(bench, ToolLoad(block, bench.sensor),
                      {"source": source, "calibration": block.run_uid,
                       "certificate": block.certificate or None, "serial": block.serial},
                      store, bench.config.reference_field(), operator or _NoOperator(),
                      operator_name, lambda message, fraction: None, sealer=sealer,
                      subscribers=list(subscribers))


def loaded(summary: RunSummary) -> bool:
    """The block is in the sub, read back as written: the only outcome reported as loaded."""
    return summary.status == "finished" and summary.verdict == "pass"


def load_line(block: cb.CalBlock, summary: RunSummary) -> str:
    """One line: what is now in the sub, or why nothing was loaded."""
    if not loaded(summary):
        return f"NOT loaded: {summary.outcome}; run {summary.run.uid} recorded {summary.status}"
    r = summary.results
    how = "within binary32 rounding (the sub stores binary32)" if r["binary32"] \
        else "bit for bit"
    return (f"loaded calibration {block.run_uid}"
            + (f" (certificate {block.certificate})" if block.certificate else "")
            + f" into sub {block.serial}: block CRC-32 {r['block_crc']}, read back "
              f"{how}; run {summary.run.uid}")


def check_sub(sensor: SensorSub, block: cb.CalBlock) -> None:
    """The sub on the line may take this block (UserInputError before anything is written)."""
    ident = sensor.identify()
    if ident.protocol < sf.CAL_PROTOCOL_VERSION:
        raise UserInputError(f"sub {ident.serial} speaks protocol {ident.protocol} (firmware "
                             f"{ident.firmware}): it cannot hold a calibration; protocol "
                             f"{sf.CAL_PROTOCOL_VERSION} is needed")
    if ident.serial != block.serial:
        raise UserInputError(f"sub {ident.serial} is on the line, but calibration "
                             f"{block.run_uid} is of sub {block.serial}; connect that sub")


def cmd_read(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    with maybe_simulated(config, args.sim, scenario=_scenario(args)) as (config, _), \
            connected_sensor(config) as sensor:
        text, invalid = read_block(sensor)
    print(text)
    return EXIT_FAILED if invalid else 0


def read_block(sensor: SensorSub) -> tuple[str, bool]:
    """The sub's active block as ``tool read`` prints it, and whether it is invalid; a
    protocol-1 sub is refused (UserInputError).  The CLI's and the console's read."""
    ident = sensor.identify()
    if ident.protocol < sf.CAL_PROTOCOL_VERSION:
        raise UserInputError(f"sub {ident.serial} speaks protocol {ident.protocol}: it "
                             "holds no calibration")
    active = loader.read_active(sensor)
    return format_active(ident.serial, active), active.state == sf.CalState.INVALID


def format_active(serial: str, active: loader.ActiveBlock) -> str:
    if active.state == sf.CalState.NONE:
        return f"sub {serial}: no calibration block (none was ever committed)"
    if active.block is None:
        why = f" ({active.problem})" if active.problem else ""
        return f"sub {serial}: calibration block INVALID (its CRC fails{why}); load it again"
    blk = active.block
    K = np.array2string(np.asarray(blk.K).reshape(3, 3), precision=9, prefix="  K = ")
    lines = [f"sub {serial}: calibration block CRC-32 {active.crc32:08X}"
             + (", stored as binary32" if blk.binary32 else ""),
             f"  calibration run {blk.run_uid}, certificate {blk.certificate or 'none'}, "
             f"for sub {blk.serial}",
             f"  K = {K}",
             "  b = " + np.array2string(np.asarray(blk.b), precision=6) + " µT",
             "  binary64 hex: " + struct.pack("<12d", *blk.K, *blk.b).hex()]
    if blk.thermal:
        lines.append(f"  thermal: t_ref {blk.t_ref_c} °C, db/dT {list(blk.db_dT_uT_per_c)} "
                     f"µT/°C, dk/dT {list(blk.dk_dT_per_c)} 1/°C")
    return "\n".join(lines)
