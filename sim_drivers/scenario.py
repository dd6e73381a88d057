"""Scenario files for the simulated bench (TOML): the true sensor errors, magnets, noise,
mounting and faults.  Every section and key is optional; no file gives the default bench.

    speed = 50                      # simulated seconds per wall second
    seed = 0

    [lab]                           # where the simulated Earth is (WMM2025) …
    lat_deg = 35.0
    lon_deg = 113.0
    alt_m = 0.0
    date = 2026-12-14
    # … or a site survey: field_uT = 52.9, dip_deg = 53.9, declination_deg = -5.4

    [sensor]
    rate_hz = 20
    autostart = false
    K = [[0.97, -0.01, 0.01], [-0.01, 1.03, -0.02], [0.01, -0.02, 0.98]]
    b = [14.0, -21.0, 6.2]          # µT
    mag_noise_uT = 0.05
    accel_noise_ms2 = 0.002
    outer_zero_true_bearing_deg = 0.0
    protocol_version = 2            # 1: a sub without the calibration commands
    cal_storage = "binary64"        # or "binary32": the sub rounds a loaded block (EEPROM)

    [mount]                         # sim_drivers.sensor_physics.Mounting
    along_outer = "+z"
    roll_deg = 0.0

    [thermal]                       # Thermal: start_c, set_c, tau_s, offset_tc_uT_per_c, …
    [accel]                         # AccelErrors: bias_ms2, scale
    [quantisation]                  # Quantisation: mag_lsb_uT, accel_lsb_ms2, …

    [[magnets]]                     # Magnet: a dipole fixed to the room or the platform
    frame = "room"
    position_m = [0.3, 0.0, 0.0]
    moment_Am2 = [0.0, 0.0, 0.5]

    [[magnet_moves]]                # scheduled moves of magnet `magnet` at simulated t_s
    t_s = 30.0
    magnet = 0
    position_m = [0.0, 0.3, 0.0]

    [faults]
    serial_drop_probability = 0.0   # per frame
    serial_corrupt_probability = 0.0  # per byte
    stuck_axis = "y"                # a magnetometer axis frozen from the start
    cal_power_loss_after_chunks = 2 # the sub loses power once, after answering a load's 2nd chunk
    cal_power_loss_before_commit = false  # … or once, just before the next COMMIT_CAL
    cal_corrupt_chunk = false       # the first chunk written is stored with a bit flipped
    cal_worn_cell = 100             # a worn EEPROM cell: a bit of this byte of the stored
                                    # block reads back inverted (what is read ≠ what was committed)

    [[turntable_faults]]            # at simulated t_s: link_drop, stall, following_error,
    t_s = 45.0                      # estop, interlock or local (TurntableSimulator.inject)
    fault = "stall"
    axis = "outer"                  # for stall and following_error
    duration_s = 5.0                # optional: cleared after this long (simulated)
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import UserInputError
from bench.geomag import ReferenceField, resolve_reference
from sim_drivers.physics import SensorErrors
from sim_drivers.sensor_physics import (
    AccelErrors,
    Magnet,
    Mounting,
    Quantisation,
    SensorPhysics,
    Thermal,
)

_TOP = {"speed", "seed", "lab", "sensor", "mount", "thermal", "accel", "quantisation",
        "magnets", "magnet_moves", "faults", "turntable_faults"}
_LAB = {"lat_deg", "lon_deg", "alt_m", "date", "field_uT", "dip_deg", "declination_deg"}
_SENSOR = {"rate_hz", "autostart", "K", "b", "mag_noise_uT", "accel_noise_ms2",
           "outer_zero_true_bearing_deg", "protocol_version", "cal_storage"}
_MOVE = {"t_s", "magnet", "position_m", "moment_Am2"}
_FAULTS = {"serial_drop_probability", "serial_corrupt_probability", "stuck_axis",
           "cal_power_loss_after_chunks", "cal_power_loss_before_commit", "cal_corrupt_chunk",
           "cal_worn_cell"}
_TABLE_FAULT = {"t_s", "fault", "axis", "duration_s"}
TABLE_FAULTS = ("link_drop", "stall", "following_error", "estop", "interlock", "local")


@dataclass(frozen=True)
class TableFault:
    """A turntable fault the simulated bench injects at simulated time ``t_s``."""

    t_s: float
    fault: str
    axis: str | None = None
    duration_s: float | None = None


@dataclass(frozen=True)
class CalFaults:
    """The sub's calibration-memory faults (``[faults] cal_*``), armed when the bench starts."""

    power_loss_after_chunks: int | None = None  # once, after answering this many WRITE_CALs
    power_loss_before_commit: bool = False  # once, just before the next COMMIT_CAL
    corrupt_chunk: bool = False  # the first chunk written is stored with a bit flipped
    worn_cell: int | None = None  # byte of the stored block with a bit that reads inverted


@dataclass
class Scenario:
    """Everything the simulated bench is built from."""

    speed: float = 1.0
    seed: int = 0
    reference: ReferenceField | None = None  # None: WMM at the lab, today
    rate_hz: int = 20
    autostart: bool = False
    protocol_version: int = 2  # the sub's (IDENTITY); 1 has no calibration commands
    cal_binary32: bool = False  # the sub stores a loaded block as binary32
    errors: SensorErrors = field(default_factory=SensorErrors)
    outer_zero_true_bearing_deg: float = 0.0
    mounting: Mounting = field(default_factory=Mounting)
    thermal: Thermal = field(default_factory=Thermal)
    accel: AccelErrors = field(default_factory=AccelErrors)
    quantisation: Quantisation = field(default_factory=Quantisation)
    magnets: list[Magnet] = field(default_factory=list)
    magnet_moves: list[tuple[float, int, tuple[float, ...]] |
                       tuple[float, int, tuple[float, ...], tuple[float, ...]]] = \
        field(default_factory=list)
    drop_probability: float = 0.0
    corrupt_probability: float = 0.0
    stuck_axis: str | None = None
    cal_faults: CalFaults = field(default_factory=lambda: CalFaults())
    turntable_faults: list[TableFault] = field(default_factory=list)

    def physics(self) -> SensorPhysics:
        return SensorPhysics(reference=self.reference, errors=self.errors,
                             mounting=self.mounting, magnets=self.magnets,
                             schedule=self.magnet_moves, thermal=self.thermal,
                             accel=self.accel, quant=self.quantisation,
                             outer_zero_true_bearing_deg=self.outer_zero_true_bearing_deg,
                             seed=self.seed)


def read_toml(path: Path) -> dict[str, Any]:
    """A scenario file's TOML; a missing or invalid file is one UserInputError."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserInputError(f"{path}: no such scenario file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserInputError(f"{path}: not valid TOML ({exc})") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario file; a mistake in it raises one UserInputError naming the key."""
    path = Path(path)
    doc = read_toml(path)
    try:
        _refuse_non_finite(doc, "")
        return scenario_from_dict(doc)
    except KeyError as exc:
        raise UserInputError(f"{path}: missing key {exc}") from None
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"{path}: {exc}") from None


def _refuse_non_finite(value: Any, where: str) -> None:
    """TOML has nan and inf; no quantity of a scenario may be either."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where or 'top level'} = {value}: give a finite number")
    items = value.items() if isinstance(value, dict) else \
        enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        _refuse_non_finite(item, f"{where}.{key}" if where else str(key))


def scenario_from_dict(doc: dict[str, Any]) -> Scenario:
    """Build a Scenario from parsed TOML; mistakes raise ValueError naming the key."""
    _check_keys(doc, _TOP, "top level")
    sc = Scenario(speed=float(doc.get("speed", 1.0)), seed=int(doc.get("seed", 0)))
    if sc.speed <= 0:
        raise ValueError(f"speed must be positive, got {sc.speed}")
    if "lab" in doc:
        sc.reference = _reference(_section(doc, "lab", _LAB))
    sensor = _section(doc, "sensor", _SENSOR)
    sc.rate_hz = int(sensor.get("rate_hz", sc.rate_hz))
    sc.autostart = bool(sensor.get("autostart", False))
    sc.outer_zero_true_bearing_deg = float(sensor.get("outer_zero_true_bearing_deg", 0.0))
    sc.protocol_version = int(sensor.get("protocol_version", 2))
    if sc.protocol_version not in (1, 2):
        raise ValueError(f"[sensor] protocol_version must be 1 or 2, got {sc.protocol_version}")
    storage = sensor.get("cal_storage", "binary64")
    if storage not in ("binary64", "binary32"):
        raise ValueError(f"[sensor] cal_storage must be binary64 or binary32, got {storage!r}")
    sc.cal_binary32 = storage == "binary32"
    errors = SensorErrors()
    K = np.asarray(sensor.get("K", errors.K), float)
    b = np.asarray(sensor.get("b", errors.b), float)
    if K.shape != (3, 3) or abs(np.linalg.det(K)) < 1e-6:
        raise ValueError("[sensor] K must be an invertible 3×3 matrix (B = K(m − b))")
    if b.shape != (3,):
        raise ValueError("[sensor] b must have 3 values (µT)")
    sc.errors = SensorErrors(K, b, float(sensor.get("mag_noise_uT", errors.mag_noise_uT)),
                             float(sensor.get("accel_noise_ms2", errors.accel_noise_ms2)))
    sc.mounting = _dataclass(Mounting, doc, "mount")
    sc.thermal = _dataclass(Thermal, doc, "thermal")
    sc.accel = _dataclass(AccelErrors, doc, "accel")
    sc.quantisation = _dataclass(Quantisation, doc, "quantisation")
    for i, item in enumerate(doc.get("magnets", [])):
        _check_keys(item, {f.name for f in dataclasses.fields(Magnet)}, f"[[magnets]] #{i}")
        sc.magnets.append(Magnet(**item))
    for i, item in enumerate(doc.get("magnet_moves", [])):
        _check_keys(item, _MOVE, f"[[magnet_moves]] #{i}")
        index = int(item["magnet"])
        if not 0 <= index < len(sc.magnets):
            raise ValueError(f"[[magnet_moves]] #{i}: magnet {index} does not exist "
                             f"({len(sc.magnets)} magnets defined)")
        move = (float(item["t_s"]), index, tuple(item["position_m"]))
        sc.magnet_moves.append(move + (tuple(item["moment_Am2"]),)
                               if "moment_Am2" in item else move)
    faults = _section(doc, "faults", _FAULTS)
    sc.drop_probability = _probability(faults, "serial_drop_probability")
    sc.corrupt_probability = _probability(faults, "serial_corrupt_probability")
    sc.stuck_axis = faults.get("stuck_axis")
    if sc.stuck_axis not in (None, "x", "y", "z"):
        raise ValueError(f"[faults] stuck_axis must be x, y or z, got {sc.stuck_axis!r}")
    sc.cal_faults = _cal_faults(faults)
    for i, item in enumerate(doc.get("turntable_faults", [])):
        _check_keys(item, _TABLE_FAULT, f"[[turntable_faults]] #{i}")
        fault = TableFault(float(item["t_s"]), str(item["fault"]), item.get("axis"),
                           None if "duration_s" not in item else float(item["duration_s"]))
        if fault.fault not in TABLE_FAULTS:
            raise ValueError(f"[[turntable_faults]] #{i}: fault must be one of "
                             f"{', '.join(TABLE_FAULTS)}, got {fault.fault!r}")
        if fault.fault in ("stall", "following_error") and fault.axis not in ("outer", "inner"):
            raise ValueError(f"[[turntable_faults]] #{i}: {fault.fault} needs axis = "
                             "'outer' or 'inner'")
        sc.turntable_faults.append(fault)
    sc.turntable_faults.sort(key=lambda f: f.t_s)
    return sc


def _cal_faults(faults: dict[str, Any]) -> CalFaults:
    from drivers.sensor_calblock import BLOCK_LEN

    after = faults.get("cal_power_loss_after_chunks")
    if after is not None and (isinstance(after, bool) or not isinstance(after, int)
                              or after < 1):
        raise ValueError("[faults] cal_power_loss_after_chunks must be a whole number >= 1 "
                         f"(the chunk after whose reply the power goes), got {after!r}")
    cell = faults.get("cal_worn_cell")
    if cell is not None and (isinstance(cell, bool) or not isinstance(cell, int)
                             or not 0 <= cell < BLOCK_LEN):
        raise ValueError(f"[faults] cal_worn_cell must be a byte of the block, 0 to "
                         f"{BLOCK_LEN - 1}, got {cell!r}")
    flags = {}
    for key in ("cal_power_loss_before_commit", "cal_corrupt_chunk"):
        flags[key] = faults.get(key, False)
        if not isinstance(flags[key], bool):
            raise ValueError(f"[faults] {key} must be true or false, got {flags[key]!r}")
    if after is not None and flags["cal_power_loss_before_commit"]:
        raise ValueError("[faults] give one of cal_power_loss_after_chunks and "
                         "cal_power_loss_before_commit: the power is lost once")
    return CalFaults(after, flags["cal_power_loss_before_commit"], flags["cal_corrupt_chunk"],
                     cell)


def _reference(lab: dict[str, Any]) -> ReferenceField:
    when = lab.get("date")
    if isinstance(when, dt.datetime):
        when = when.date()
    return resolve_reference(field_uT=lab.get("field_uT"), dip_deg=lab.get("dip_deg"),
                             declination_deg=lab.get("declination_deg"),
                             lat_deg=lab.get("lat_deg"), lon_deg=lab.get("lon_deg"),
                             alt_m=float(lab.get("alt_m", 0.0)), when=when)


def _probability(section: dict[str, Any], key: str) -> float:
    p = float(section.get(key, 0.0))
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"[faults] {key} must lie in [0, 1], got {p}")
    return p


def _section(doc: dict[str, Any], name: str, allowed: set[str]) -> dict[str, Any]:
    section = doc.get(name, {})
    if not isinstance(section, dict):
        raise ValueError(f"[{name}] must be a table")
    _check_keys(section, allowed, f"[{name}]")
    return section


def _dataclass(cls: type, doc: dict[str, Any], name: str) -> Any:
    allowed = {f.name for f in dataclasses.fields(cls)}
    section = _section(doc, name, allowed)
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}
    return cls(**values)


def _check_keys(section: dict[str, Any], allowed: set[str], where: str) -> None:
    for key in section:
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else \
                f"; allowed: {', '.join(sorted(allowed))}"
            raise ValueError(f"{where}: unknown key {key!r}{hint}")
