"""Bench configuration (TOML): the station, where it is, its field reference, how to reach
the turntable and the sensor sub, the verification tolerances, and the store.

    [station]
    name = "Bench 1"
    laboratory = "Magbench calibration laboratory"
    code = "B2"                    # the bench's code in the lab store; new runs R-…-B2-NNNN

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

    [lab]                          # the lab store (PostgreSQL; `magbench sync`, `--station`)
    url = "postgresql://bench2@lab-db/magbench"   # or MAGBENCH_LAB_URL; never a password
    timeout_s = 10                 # connecting, and a server that stops answering
    ca_file = "/etc/magbench/lab-ca.pem"   # the lab's CA: TLS, sslmode=verify-full

    [laboratory]                   # on every certificate
    name = "Magbench calibration laboratory"
    address = "1 Bench Road, Zhengzhou, China"
    accreditation_id = ""          # e.g. "CNAS L0000"; empty: not accredited
    certificate_prefix = "MBL"     # certificate numbers MBL-2026-0001, …
    site = "the laboratory's magnetically quiet room"
    country_code = "CN"            # ISO 3166-1 alpha-2, for the DCC

    [traceability]
    encoders = "turntable angle encoders, calibration certificate …"
    encoder_u_deg = 0.01           # standard uncertainty (k = 1) of the table's angles
    reference = ""                 # empty: the model's or the survey's own statement
    # with [reference] source = "survey": field_u_nT, dip_u_deg, declination_u_deg (k = 1)

    [decision]                     # ILAC-G8 decision rule for statements of conformity
    rule = "simple"                # or "guard-band": pass only if |error| + w·U ≤ limit
    guard_band = 1.0               # w, the guard band as a multiple of U
    max_u_fraction = 0.5           # simple acceptance only where U ≤ this × the limit

Every key is optional; a mistake names the key, the value and what is allowed, and the
ranges below are checked before anything connects (``nan`` and ``inf`` are refused
everywhere).  Each section is a pydantic model: its fields are the documentation.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bench.errors import UserInputError
from bench.geomag import LAB_LAT_DEG, LAB_LON_DEG, ReferenceField, resolve_reference
from bench.validation import first_error

SENSOR_RATES_HZ = (1, 5, 10, 20, 50, 100)  # what the sub's SET_RATE accepts (pinned by a test)
BAUDRATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _Section(BaseModel):
    """A TOML table: its keys known, each typed strictly (a quoted number is an error)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


# A bench's code in the lab (``[station] code``) and a run uid with or without one:
# R-YYYYMMDD-NNNN (a bench without a code, or before it had one), R-YYYYMMDD-B2-NNNN.
STATION_CODE_PATTERN = r"[A-Z0-9]{1,6}"
RUN_UID_PATTERN = rf"R-[0-9]{{8}}-(?:{STATION_CODE_PATTERN}-)?[0-9]{{4,}}"


class Station(_Section):
    name: str = Field("magbench", min_length=1)
    laboratory: str = Field("Magbench calibration laboratory", min_length=1)
    code: str | None = Field(None, pattern=rf"^{STATION_CODE_PATTERN}$",
                             description="1 to 6 capital letters or digits, e.g. B2")


class LabConfig(_Section):
    url: str = Field("", description="postgresql://USER@HOST/DB, without a password (a "
                                     "password file or PGPASSWORD holds it)")
    timeout_s: Finite = Field(10.0, gt=0, le=300)
    ca_file: str | None = Field(None, min_length=1,
                                description="the lab's CA certificate (PEM): off the local "
                                            "socket, TLS with sslmode=verify-full against it")


class Location(_Section):
    lat_deg: Finite = Field(LAB_LAT_DEG, ge=-90, le=90)
    lon_deg: Finite = Field(LAB_LON_DEG, ge=-180, le=180)
    alt_m: Finite = Field(0.0, ge=-1000, le=100_000)


class ReferenceConfig(_Section):
    source: Literal["model", "survey"] = "model"
    field_uT: Finite | None = Field(None, gt=0, le=100)
    dip_deg: Finite | None = Field(None, ge=-90, le=90)
    declination_deg: Finite | None = Field(None, ge=-180, le=180)
    # a survey's stated standard uncertainties (k = 1); the model's are WMM2025's own
    field_u_nT: Finite | None = Field(None, gt=0, le=10_000)
    dip_u_deg: Finite | None = Field(None, gt=0, le=10)
    declination_u_deg: Finite | None = Field(None, gt=0, le=10)


class TurntableConfig(_Section):
    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(5020, ge=1, le=65535)
    serial_port: str = ""
    baudrate: Literal[BAUDRATES] = 19200  # type: ignore[valid-type]
    device_id: int = Field(1, ge=1, le=247)  # Modbus unit ids; 0 is broadcast
    map: str = ""
    timeout_s: Finite = Field(0.5, gt=0, le=60)  # per attempt; a call ≈ timeout × (retries+1)
    retries: int = Field(1, ge=0, le=10)
    outer_zero_bearing_deg: Finite = Field(0.0, ge=-360, le=360)  # surveyed, true bearing


class SensorConfig(_Section):
    port: str = Field("/dev/ttyUSB0", min_length=1)
    baudrate: Literal[BAUDRATES] = 115200  # type: ignore[valid-type]
    rate_hz: Literal[SENSOR_RATES_HZ] = 20  # type: ignore[valid-type]


class Tolerances(_Section):
    total_field_nT: Positive = Field(300.0, le=100_000)
    dip_deg: Positive = Field(0.25, le=90)
    azimuth_deg: Positive = Field(0.5, le=180)
    inclination_deg: Positive = Field(0.1, le=90)


class StoreConfig(_Section):
    path: str = Field("magbench-data/magbench.sqlite", min_length=1)


class Laboratory(_Section):
    name: str | None = Field(None, min_length=1)  # None: [station] laboratory
    address: str = "address not configured"
    accreditation_id: str = ""
    certificate_prefix: str = Field("MBL", pattern=r"^[A-Z][A-Z0-9]{0,9}$",
                                    description="capital letters and digits, a letter first, "
                                                "at most 10")
    site: str = "the laboratory's premises"
    country_code: str = Field("ZZ", pattern=r"^[A-Z]{2}$",
                              description="ISO 3166-1 alpha-2, e.g. CN; ZZ: not configured")


class Traceability(_Section):
    encoders: str = "turntable angle encoders (traceability not configured)"
    encoder_u_deg: Positive = Field(0.01, le=5)
    reference: str = ""


class DecisionRule(_Section):
    rule: Literal["simple", "guard-band"] = "simple"
    guard_band: Positive = Field(1.0, le=3)
    max_u_fraction: Positive = Field(0.5, le=1)


class BenchConfig(_Section):
    station: Station = Field(default_factory=Station)
    location: Location = Field(default_factory=Location)
    reference: ReferenceConfig = Field(default_factory=ReferenceConfig)
    turntable: TurntableConfig = Field(default_factory=TurntableConfig)
    sensor: SensorConfig = Field(default_factory=SensorConfig)
    tolerances: Tolerances = Field(default_factory=Tolerances)
    store: StoreConfig = Field(default_factory=StoreConfig)
    lab: LabConfig = Field(default_factory=LabConfig)
    laboratory: Laboratory = Field(default_factory=Laboratory)
    traceability: Traceability = Field(default_factory=Traceability)
    decision: DecisionRule = Field(default_factory=DecisionRule)
    source: str = "built-in defaults"

    @property
    def laboratory_name(self) -> str:
        return self.laboratory.name or self.station.laboratory

    def reference_field(self) -> ReferenceField:
        """The field the calibration is fitted to: a site survey or the model, today."""
        ref, loc = self.reference, self.location
        if ref.source == "survey":
            return resolve_reference(ref.field_uT, ref.dip_deg, ref.declination_deg,
                                     loc.lat_deg, loc.lon_deg, loc.alt_m)
        return resolve_reference(lat_deg=loc.lat_deg, lon_deg=loc.lon_deg, alt_m=loc.alt_m)

    def snapshot(self) -> dict[str, Any]:
        """Everything, as plain data, for the run record."""
        return self.model_dump()

    def with_overrides(self, **sections: Any) -> BenchConfig:
        return self.model_copy(update=sections)


SECTIONS = tuple(name for name in BenchConfig.model_fields if name != "source")


def load_config(path: str | Path | None) -> BenchConfig:
    """Read a bench configuration; ``None`` gives the defaults."""
    if path is None:
        return BenchConfig()
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserInputError(f"{path}: no such configuration file") from None
    except IsADirectoryError:
        raise UserInputError(f"{path}: is a folder; give the configuration file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise UserInputError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    try:
        return config_from_dict(doc, str(path))
    except ValueError as exc:
        raise UserInputError(f"{path}: {exc}") from None


def config_from_dict(doc: dict[str, Any], source: str = "configuration") -> BenchConfig:
    """A checked configuration from a parsed TOML document; ValueError names the key."""
    if "source" in doc:
        raise ValueError(f"top level: unknown key 'source'; allowed: {', '.join(SECTIONS)}")
    try:
        config = BenchConfig.model_validate({**doc, "source": source})
    except ValidationError as exc:
        raise ValueError(first_error(exc, _where, _field_help, _known_keys(exc))) from None
    _validate(config)
    return config


def _where(loc: tuple[Any, ...]) -> str:
    if len(loc) == 1:
        return f"[{loc[0]}]" if loc[0] in SECTIONS else f"top level: {loc[0]!r}"
    return f"[{loc[0]}] {'.'.join(map(str, loc[1:]))}"


def _field_help(loc: tuple[Any, ...]) -> str | None:
    section = BenchConfig.model_fields.get(str(loc[0]))
    fields = getattr(section.annotation if section else None, "model_fields", {})
    field = fields.get(str(loc[1])) if len(loc) > 1 else None
    return field.description if field is not None else None


def _known_keys(exc: ValidationError) -> list[str]:
    loc = exc.errors()[0]["loc"]
    if len(loc) <= 1:
        return list(SECTIONS)
    section = BenchConfig.model_fields.get(str(loc[0]))
    model = section.annotation if section is not None else None
    return list(getattr(model, "model_fields", {}))


def _validate(c: BenchConfig) -> None:
    """What one key alone cannot say: keys that need each other."""
    if c.reference.source == "survey" and (c.reference.field_uT is None
                                           or c.reference.dip_deg is None):
        raise ValueError("[reference] a survey needs field_uT and dip_deg")
    problem = lab_url_problem(c.lab.url) if c.lab.url else None
    if problem:
        raise ValueError(f"[lab] url: {problem}")
    if c.turntable.transport == "rtu" and not c.turntable.serial_port:
        raise ValueError("[turntable] transport 'rtu' needs serial_port")
    try:
        c.reference_field()  # the reference must resolve (the model covers the date)
    except UserInputError as exc:
        raise ValueError(f"[reference] {exc}") from None


def lab_url_problem(url: str) -> str | None:
    """What is wrong with a lab store URL, or None: a ``postgresql://`` URL without a
    password (passwords live in a password file or the environment, never in a file that
    is copied from bench to bench)."""
    from urllib.parse import parse_qs, urlsplit

    try:
        parts = urlsplit(url)
        password = parts.password
    except ValueError as exc:
        return f"not a URL ({exc})"
    if parts.scheme not in ("postgresql", "postgres"):
        return "must start with postgresql://, e.g. postgresql://bench2@lab-db/magbench"
    if password is not None or "password" in parse_qs(parts.query):
        return ("holds a password; remove it and put the password in ~/.pgpass (mode 0600) "
                "or PGPASSWORD")
    return None
