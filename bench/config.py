"""Bench configuration (TOML): the station, where it is, its field reference, how to reach
the turntable and the sensor sub, the verification tolerances, and the store.

    [station]
    name = "Bench 1"
    laboratory = "Magbench calibration laboratory"

    [location]                     # for the geomagnetic model
    lat_deg = 35.0
    lon_deg = 113.0
    alt_m = 0.0

    [reference]                    # "model" (WMM2025 at the location, today) or "survey"
    source = "model"
    # source = "survey"; field_uT = 52.90; dip_deg = 53.90; declination_deg = -5.4

    [turntable]
    transport = "tcp"              # or "rtu" (serial_port, baudrate)
    host = "127.0.0.1"
    port = 5020
    device_id = 1
    map = ""                       # a register-map TOML; empty: the built-in v1 map
    outer_zero_bearing_deg = 0.0   # true bearing of the outer axis at 0° (surveyed)

    [sensor]
    port = "/dev/ttyUSB0"
    baudrate = 115200
    rate_hz = 20

    [tolerances]                   # verification pass/fail limits
    total_field_nT = 300
    dip_deg = 0.25
    azimuth_deg = 0.5
    inclination_deg = 0.1

    [store]
    path = "magbench-data/magbench.sqlite"

Every key is optional; a mistake names the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.errors import UserInputError
from bench.geomag import LAB_LAT_DEG, LAB_LON_DEG, ReferenceField, resolve_reference


@dataclass(frozen=True)
class Station:
    name: str = "magbench"
    laboratory: str = "Magbench calibration laboratory"


@dataclass(frozen=True)
class Location:
    lat_deg: float = LAB_LAT_DEG
    lon_deg: float = LAB_LON_DEG
    alt_m: float = 0.0


@dataclass(frozen=True)
class ReferenceConfig:
    source: str = "model"
    field_uT: float | None = None
    dip_deg: float | None = None
    declination_deg: float | None = None


@dataclass(frozen=True)
class TurntableConfig:
    transport: str = "tcp"
    host: str = "127.0.0.1"
    port: int = 5020
    serial_port: str = ""
    baudrate: int = 19200
    device_id: int = 1
    map: str = ""
    timeout_s: float = 0.5  # per attempt; worst case for a call ≈ timeout × (retries + 1)
    retries: int = 1
    outer_zero_bearing_deg: float = 0.0  # true bearing of the outer axis at 0° (surveyed)


@dataclass(frozen=True)
class SensorConfig:
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    rate_hz: int = 20


@dataclass(frozen=True)
class Tolerances:
    total_field_nT: float = 300.0
    dip_deg: float = 0.25
    azimuth_deg: float = 0.5
    inclination_deg: float = 0.1


@dataclass(frozen=True)
class StoreConfig:
    path: str = "magbench-data/magbench.sqlite"


@dataclass(frozen=True)
class BenchConfig:
    station: Station = field(default_factory=Station)
    location: Location = field(default_factory=Location)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    turntable: TurntableConfig = field(default_factory=TurntableConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    tolerances: Tolerances = field(default_factory=Tolerances)
    store: StoreConfig = field(default_factory=StoreConfig)
    source: str = "built-in defaults"

    def reference_field(self) -> ReferenceField:
        """The field the calibration is fitted to: a site survey or the model, today."""
        ref, loc = self.reference, self.location
        if ref.source == "survey":
            return resolve_reference(ref.field_uT, ref.dip_deg, ref.declination_deg,
                                     loc.lat_deg, loc.lon_deg, loc.alt_m)
        return resolve_reference(lat_deg=loc.lat_deg, lon_deg=loc.lon_deg, alt_m=loc.alt_m)

    def snapshot(self) -> dict[str, Any]:
        """Everything, as plain data, for the run record."""
        return dataclasses.asdict(self)

    def with_overrides(self, **sections: Any) -> BenchConfig:
        return dataclasses.replace(self, **sections)


_CLASSES = {"station": Station, "location": Location, "reference": ReferenceConfig,
            "turntable": TurntableConfig, "sensor": SensorConfig, "tolerances": Tolerances,
            "store": StoreConfig}


def load_config(path: str | Path | None) -> BenchConfig:
    """Read a bench configuration; ``None`` gives the defaults."""
    if path is None:
        return BenchConfig()
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserInputError(f"{path}: no such configuration file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(doc, str(path))
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"{path}: {exc}") from None


def config_from_dict(doc: dict[str, Any], source: str = "configuration") -> BenchConfig:
    unknown = [k for k in doc if k not in _CLASSES]
    if unknown:
        raise ValueError(_unknown("top level", unknown[0], _CLASSES))
    parts = {name: _section(name, doc.get(name, {})) for name in _CLASSES}
    config = BenchConfig(**parts, source=source)
    _validate(config)
    return config


def _section(name: str, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ValueError(f"[{name}] must be a table")
    cls = _CLASSES[name]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in fields:
            raise ValueError(_unknown(f"[{name}]", key, fields))
        default = fields[key].default
        if isinstance(default, bool) or default is None:
            values[key] = value
        elif isinstance(default, float):
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"[{name}] {key} must be a number, got {value!r}")
            values[key] = float(value)
        elif isinstance(default, int):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"[{name}] {key} must be an integer, got {value!r}")
            values[key] = value
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError(f"[{name}] {key} must be text, got {value!r}")
            values[key] = value
        else:
            values[key] = value
    return cls(**values)


def _validate(c: BenchConfig) -> None:
    if c.reference.source not in ("model", "survey"):
        raise ValueError(f"[reference] source must be 'model' or 'survey', got "
                         f"{c.reference.source!r}")
    if c.reference.source == "survey" and (c.reference.field_uT is None
                                           or c.reference.dip_deg is None):
        raise ValueError("[reference] a survey needs field_uT and dip_deg")
    if c.turntable.transport not in ("tcp", "rtu"):
        raise ValueError(f"[turntable] transport must be 'tcp' or 'rtu', got "
                         f"{c.turntable.transport!r}")
    if c.turntable.transport == "rtu" and not c.turntable.serial_port:
        raise ValueError("[turntable] transport 'rtu' needs serial_port")
    if not 0 < c.turntable.port < 65536:
        raise ValueError(f"[turntable] port must be 1–65535, got {c.turntable.port}")
    for f in dataclasses.fields(Tolerances):
        if getattr(c.tolerances, f.name) <= 0:
            raise ValueError(f"[tolerances] {f.name} must be positive")
    c.reference_field()  # the reference must resolve (validates survey values too)


def _unknown(where: str, key: str, allowed: Any) -> str:
    close = difflib.get_close_matches(key, list(allowed), n=1)
    hint = f"did you mean {close[0]!r}?" if close else f"allowed: {', '.join(allowed)}"
    return f"{where}: unknown key {key!r}; {hint}"
