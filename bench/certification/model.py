"""What a calibration certificate says, as plain data (ISO/IEC 17025 §7.8).

One ``Certificate`` is built from the store (``bench.certification.builder``) and rendered by
``reports``: the PDF, the DCC XML and the coefficient files all read this object, so they
cannot disagree.  ``to_dict`` is the canonical form that is stored with the certificate's
number (and that the approval step signs).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from bench.outcomes import Measurement, overall
from bench.reference.stations import CHECKS

# the stored document's version (``to_dict``): a later version adds keys, never renames or
# removes one, and every earlier document is still read (``from_dict``: a missing key takes
# its default) and verified.  2 added ``tool`` (null when not verified on the tool's output;
# absent from, and read as null on, version 1)
CERTIFICATE_SCHEMA_VERSION = 2
INTEGRITY_SCHEMA_VERSION = 1
COVERAGE_FACTOR = 2.0  # k = 2: about 95 % for a normal distribution
COVERAGE_PROBABILITY = 0.95

QUANTITIES = tuple(c.quantity for c in CHECKS)  # "total field", "dip", ...
UNITS = {c.quantity: c.unit for c in CHECKS}


@dataclass(frozen=True)
class Laboratory:
    name: str
    address: str
    accreditation_id: str
    site: str  # where the calibration was done
    country_code: str = "ZZ"  # ISO 3166-1 alpha-2 (ZZ: not configured)


@dataclass(frozen=True)
class Item:
    """The sensor sub calibrated."""

    description: str
    model: str
    serial: str
    firmware: str
    condition: str = "received in good condition, no visible damage"


@dataclass(frozen=True)
class Conditions:
    temperature_range_c: tuple[float, float] | None  # covered by the calibration data
    reference_total_uT: float
    reference_dip_deg: float
    reference_declination_deg: float
    reference_source: str
    reference_u_total_nT: float  # standard uncertainties (k = 1)
    reference_u_dip_deg: float
    reference_u_declination_deg: float


@dataclass(frozen=True)
class Traceability:
    encoders: str
    encoder_u_deg: float  # standard uncertainty (k = 1)
    reference: str


@dataclass(frozen=True)
class DecisionRule:
    rule: str  # "simple" or "guard-band"
    guard_band: float  # w: pass only if |error| + w·U ≤ limit (guard-band)
    statement: str  # the rule in words, as printed


@dataclass(frozen=True)
class Check:
    """One quantity at one station: the error against its limit, with U and the verdict
    under the decision rule (``pass``, ``fail`` or ``undecided``).

    Made from a stored ``bench.outcomes.Measurement`` (``of``); its fields are the signed
    certificate format's, so they keep their names."""

    station: str
    quantity: str
    unit: str
    error: float
    limit: float
    U: float | None  # expanded (k = 2); None where not evaluated (as found)
    verdict: str

    @classmethod
    def of(cls, m: Measurement, quantity: str, U: float | None, verdict: str) -> Check:
        """The check of a measurement with an upper limit: its value is the error."""
        if m.high is None:
            raise ValueError(f"{m.name}: a certificate checks a value against its limit")
        return cls(m.station or "", quantity, m.unit, m.value, m.high, U, verdict)


@dataclass(frozen=True)
class Results:
    run: str  # the verification run's uid
    calibration_applied: str  # "none (as found)" or the calibration run's uid
    checks: tuple[Check, ...]

    @property
    def verdict(self) -> str:
        return overall([c.verdict for c in self.checks])


@dataclass(frozen=True)
class Coefficients:
    """What the firmware loads: B = K (m − b), with the model and fit that produced it."""

    model: str  # "full" (12 parameters)
    method: str  # "auto" → which solver, see ``notes``
    K: tuple[tuple[float, float, float], ...]
    b: tuple[float, float, float]  # µT
    handedness: str  # "right" (det K > 0)
    thermal_model: str  # "off" or "linear"
    t_ref_c: float | None
    db_dT_uT_per_c: tuple[float, ...] | None
    dk_dT_per_c: tuple[float, ...] | None
    field_error_rms_uT: float
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class ToolVerification:
    """The as-left verification checked the instrument's own corrected output: the
    coefficients were loaded into it (``magbench tool load``) and verified there."""

    load_run: str  # the tool-load run that wrote, committed and read back the block
    block_crc: str  # the active block's CRC-32, 8 hex digits
    binary32: bool  # the instrument stores the coefficients as binary32
    statement: str  # as the PDF and the DCC state it


@dataclass(frozen=True)
class Approval:
    """Filled by ``certificate approve``; until then the block is blank and every page of
    the PDF says DRAFT."""

    name: str | None = None
    role: str | None = None
    approved_at: str | None = None  # UTC ISO 8601


@dataclass(frozen=True)
class RunIntegrity:
    """One run the certificate rests on, as its chain and seal stood when it was rendered."""

    role: str  # "as-left verification", "calibration", "as-found verification"
    run: str  # uid
    state: str  # bench.integrity.chain.ChainStatus.describe()
    records: int
    head: str | None  # the sealed head's digest (None: unsealed)
    signer: str | None  # the bench that sealed it
    signature: str | None = None  # the seal's signature, hex
    sealed_at: str | None = None


@dataclass(frozen=True)
class Integrity:
    """What the PDF carries besides the certificate: the runs' seals and the digest of the
    DCC attached to it (``certificate verify`` checks both)."""

    runs: tuple[RunIntegrity, ...]
    dcc_name: str
    dcc_sha256: str

    def to_dict(self, number: str) -> dict[str, Any]:
        return {"schema_version": INTEGRITY_SCHEMA_VERSION, "certificate": number,
                "dcc": {"name": self.dcc_name, "sha256": self.dcc_sha256},
                "runs": [dataclasses.asdict(r) for r in self.runs]}

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Integrity:
        return cls(tuple(RunIntegrity(**r) for r in doc["runs"]), doc["dcc"]["name"],
                   doc["dcc"]["sha256"])


@dataclass(frozen=True)
class Certificate:
    number: str
    schema_version: int
    issued: str  # YYYY-MM-DD
    received: str  # YYYY-MM-DD
    calibrated: str  # YYYY-MM-DD (the as-left verification's date)
    laboratory: Laboratory
    customer: str
    item: Item
    procedure: str  # name and version
    calibration_run: str
    operator: str
    conditions: Conditions
    traceability: Traceability
    decision_rule: DecisionRule
    as_found: Results | None
    as_left: Results
    coefficients: Coefficients
    max_U: dict[str, float]  # per quantity, over the as-left stations
    conformity: str  # the statement, under the decision rule
    recommendation: str | None  # e.g. a site survey when U makes conformity undecidable
    software_version: str
    approval: Approval = field(default_factory=Approval)
    replaces: str | None = None  # an amendment: the number of the certificate it replaces
    amendment: str | None = None  # why it was amended
    tool: ToolVerification | None = None  # verified on the instrument's own output

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-ready), the stored and signed form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Certificate:
        """The certificate as stored (``to_dict``): approval and amendment re-render it
        from what was issued, not from today's configuration."""
        return _build(cls, doc)

    @property
    def draft(self) -> bool:
        return not self.approval.name

    @property
    def conforms(self) -> str:
        return self.as_left.verdict


def _build(tp: Any, value: Any) -> Any:
    """``value`` (plain JSON data) as type ``tp``: dataclasses, tuples and optionals."""
    if value is None:
        return None
    if dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp)
        return tp(**{f.name: _build(hints[f.name], value[f.name])
                     for f in dataclasses.fields(tp) if f.name in value})
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return _build(inner[0], value) if len(inner) == 1 else value
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v) for v in value)
        return tuple(_build(a, v) for a, v in zip(args, value, strict=True))
    return value
