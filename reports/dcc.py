"""The certificate as a Digital Calibration Certificate: PTB DCC 3.1.2 XML, units in D-SI 2.1.0.

The same content as the PDF, for the customer's systems to import instead of retyping it:
``dcc_xml(cert)`` builds the document from the one ``Certificate`` object and validates it
against the vendored schemas (``reports/schemas/dcc``) before returning it, so nothing that
fails the schema is ever written or embedded.  ``validate_dcc`` checks any DCC's bytes.

Where DCC 3.1.2 has no element for a certificate field, the field goes in an administrative
``dcc:statement`` (the issue date, the decision rule, the overall conformity, the
recommendation, traceability, the site).  Elements this module writes carry a ``refType``
beginning ``magbench_`` so a reader can find them without parsing the English text.  An
undecided verdict has no ``dcc:conformity`` (3.1.2 has no such value, and the decision
rule makes no statement of conformity then); its declaration says "undecided".
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from contextlib import ExitStack
from importlib import resources

import xmlschema

from bench.certification.model import (
    COVERAGE_FACTOR,
    COVERAGE_PROBABILITY,
    UNITS,
    Certificate,
    Check,
    Coefficients,
    Conditions,
    Results,
)
from bench.outcomes import MEASUREMENT_VERDICTS, Verdict

DCC_NS = "https://ptb.de/dcc"
SI_NS = "https://ptb.de/si"
DCC_SCHEMA_VERSION = "3.1.2"
DCC_XSD = "dcc-3.1.2.xsd"
SI_XSD = "SI_Format-2.1.0.xsd"
LANG = "en"
# The Certificate carries no country: ZZ is a user-assigned ISO 3166-1 code (CLDR's
# "unknown region"), used until the laboratory's configuration states one.
UNKNOWN_COUNTRY = "ZZ"

# D-SI unit strings for the certificate's units (BIPM SI brochure, 9th edition).
SI_UNITS = {
    "nT": r"\nano\tesla",
    "uT": r"\micro\tesla",
    "µT": r"\micro\tesla",
    "deg": r"\degree",
    "1": r"\one",
    "degC": r"\degreecelsius",
    "uT/degC": r"\micro\tesla\kelvin\tothe{-1}",  # per °C of difference = per kelvin
    "1/degC": r"\kelvin\tothe{-1}",
}

ET.register_namespace("dcc", DCC_NS)
ET.register_namespace("si", SI_NS)


class DCCInvalid(ValueError):
    """A DCC that the DCC 3.1.2 schema rejects; the message names the failing path."""


# --- the schema --------------------------------------------------------------------------


@functools.cache
def dcc_schema() -> xmlschema.XMLSchema:
    """The DCC 3.1.2 schema with D-SI from the vendored file, loaded once (it takes a few
    tenths of a second) and never from the network: the import's URL is mapped to the
    package's own copy, and remote access is refused (``allow="local"``)."""
    folder = resources.files("reports").joinpath("schemas", "dcc")
    with ExitStack() as stack:  # real files even from a zipped install
        dcc_path = stack.enter_context(resources.as_file(folder.joinpath(DCC_XSD)))
        si_path = stack.enter_context(resources.as_file(folder.joinpath(SI_XSD)))
        return xmlschema.XMLSchema(str(dcc_path), locations={SI_NS: str(si_path)},
                                   allow="local")


def validate_dcc(xml: bytes) -> None:
    """Raise ``DCCInvalid`` naming the first failing path unless ``xml`` is a valid DCC."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise DCCInvalid(f"DCC is not well-formed XML: {exc}") from None
    error = next(iter(dcc_schema().iter_errors(root)), None)
    if error is not None:
        path = (error.path or "/").replace(f"{{{DCC_NS}}}", "dcc:").replace(f"{{{SI_NS}}}", "si:")
        raise DCCInvalid(f"DCC fails the DCC {DCC_SCHEMA_VERSION} schema at {path}: "
                         f"{error.reason or error.message}")


# --- the document ------------------------------------------------------------------------


def dcc_xml(cert: Certificate, *, country_code: str = UNKNOWN_COUNTRY) -> bytes:
    """The certificate as DCC 3.1.2 XML (UTF-8), validated: raises ``DCCInvalid`` rather
    than return a document the schema rejects, ``ValueError`` for a value D-SI cannot
    carry (not finite, unknown unit)."""
    root = ET.Element(_d("digitalCalibrationCertificate"), {"schemaVersion": DCC_SCHEMA_VERSION})
    _administrative_data(root, cert, country_code)
    results = _sub(root, "measurementResults")
    if cert.as_found is not None:
        _verification(results, cert, cert.as_found, as_found=True)
    _adjustment(results, cert)
    _verification(results, cert, cert.as_left, as_found=False)
    ET.indent(root, space="  ")
    xml = ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"
    validate_dcc(xml)
    return xml


def _administrative_data(root: ET.Element, cert: Certificate, country_code: str) -> None:
    admin = _sub(root, "administrativeData")

    software = _sub(_sub(admin, "dccSoftware"), "software")
    _text(software, "name", "magbench")
    _sub(software, "release", cert.software_version)
    _sub(software, "type", "application")
    _rich(software, "description", "bench controller that measured, calibrated and issued "
          f"this certificate (certificate data schema version {cert.schema_version})")

    core = _sub(admin, "coreData")
    _sub(core, "countryCodeISO3166_1", country_code)
    _sub(core, "usedLangCodeISO639_1", LANG)
    _sub(core, "mandatoryLangCodeISO639_1", LANG)
    _sub(core, "uniqueIdentifier", cert.number)
    ids = _sub(core, "identifications")
    _identification(ids, "calibrationLaboratory", cert.calibration_run, "calibration run",
                    "magbench_calibrationRun")
    _identification(ids, "calibrationLaboratory", cert.as_left.run,
                    "as-left verification run", "magbench_asLeftRun")
    if cert.as_found is not None:
        _identification(ids, "calibrationLaboratory", cert.as_found.run,
                        "as-found verification run", "magbench_asFoundRun")
    _sub(core, "receiptDate", cert.received)
    # The Certificate records one calibration date (the as-left verification's): it is
    # both the begin and the end of the performance.
    _sub(core, "beginPerformanceDate", cert.calibrated)
    _sub(core, "endPerformanceDate", cert.calibrated)
    _sub(core, "performanceLocation", "laboratory")

    item = cert.item
    entry = _sub(_sub(admin, "items"), "item")
    _text(entry, "name", item.description)
    _rich(entry, "description", f"condition on receipt: {item.condition}")
    firmware = _sub(_sub(entry, "installedSoftwares"), "software")
    _text(firmware, "name", "sensor sub firmware")
    _sub(firmware, "release", item.firmware)
    _sub(firmware, "type", "firmware")
    _text(_sub(entry, "manufacturer"), "name", "not stated on the certificate")
    _sub(entry, "model", item.model)
    ids = _sub(entry, "identifications")
    _identification(ids, "manufacturer", item.serial, "serial number", "magbench_serial")
    _identification(ids, "manufacturer", item.model, "model", "magbench_model")
    _identification(ids, "manufacturer", item.firmware, "firmware version",
                    "magbench_firmware")

    lab = cert.laboratory
    laboratory = _sub(admin, "calibrationLaboratory")
    if lab.accreditation_id:
        _sub(laboratory, "calibrationLaboratoryCode", lab.accreditation_id)
    _contact(_sub(laboratory, "contact"), lab.name, lab.address)

    persons = _sub(admin, "respPersons")
    approval = cert.approval
    approver = _sub(persons, "respPerson")
    if approval.name:
        _text(_sub(approver, "person", refType="magbench_approval"), "name", approval.name)
        if approval.approved_at:
            _rich(approver, "description", f"approved at {approval.approved_at}")
        _sub(approver, "role", approval.role or "approved the certificate")
        _sub(approver, "mainSigner", "true")
    else:  # the approval step fills it; until then the certificate says so
        _text(_sub(approver, "person", refType="magbench_approval"), "name",
              "pending approval")
        _rich(approver, "description", "the certificate has not been approved yet")
        _sub(approver, "role", "approval pending")
    operator = _sub(persons, "respPerson")
    _text(_sub(operator, "person", refType="magbench_operator"), "name", cert.operator)
    _sub(operator, "role", "operator (performed the calibration)")

    _contact(_sub(admin, "customer"), cert.customer, None)

    statements = _sub(admin, "statements")
    _statement(statements, "magbench_issueDate", "date of issue of this certificate",
               date=cert.issued)
    _statement(statements, "magbench_performanceSite", "calibration performed at",
               location=lab.site)
    _statement(statements, "magbench_decisionRule", cert.decision_rule.statement,
               convention=_rule_name(cert))
    _statement(statements, "magbench_conformity", cert.conformity,
               conformity=_conformity(cert.conforms))
    if cert.recommendation:
        _statement(statements, "magbench_recommendation", cert.recommendation)
    trace = cert.traceability
    statement = _statement(statements, "magbench_traceability",
                           f"angle: {trace.encoders}; field: {trace.reference}")
    data = _sub(statement, "data")
    _quantity(data, "standard uncertainty (k = 1) of the turntable angle",
              trace.encoder_u_deg, "deg", ref_type="magbench_encoderStandardUncertainty")
    if cert.tool is not None:
        _statement(statements, "magbench_instrumentLoaded", cert.tool.statement)
    _statement(statements, "magbench_resultsScope",
               "The results relate only to the item calibrated. This certificate shall not "
               "be reproduced except in full.")


def _verification(parent: ET.Element, cert: Certificate, results: Results,
                  *, as_found: bool) -> None:
    """One verification run: a ``dcc:result`` per station holding one quantity (the error,
    with U where known) per check, and the verdict and limit in its metadata."""
    which = "as found (before adjustment)" if as_found else "as left (after adjustment)"
    result = _sub(parent, "measurementResult",
                  refType="magbench_asFound" if as_found else "magbench_asLeft")
    _text(result, "name", f"Verification {which}")
    _rich(result, "description",
          f"verification run {results.run}; calibration applied: "
          f"{results.calibration_applied}"
          + (" by the instrument itself, on its own corrected output"
             if cert.tool is not None and not as_found else "")
          + ". Each value is the error of the sensor sub's "
          "reading against the reference; a check conforms if |error| <= limit under the "
          "decision rule.")
    _used_method(result, cert.procedure)
    _measuring_equipments(result, cert)
    conditions = _sub(result, "influenceConditions")
    _reference_field(conditions, cert.conditions,
                     "beforeAdjustment" if as_found else "afterAdjustment")

    checks = _sub(result, "results")
    for station, station_checks in _by_station(results.checks).items():
        entry = _sub(checks, "result", refType="magbench_station")
        _text(entry, "name", station)
        data = _sub(entry, "data")
        for check in station_checks:
            _check(data, check)
    if not as_found and cert.max_U:
        entry = _sub(checks, "result", refType="magbench_maxU")
        _text(entry, "name", "largest expanded uncertainty (k = 2) over the as-left stations")
        data = _sub(entry, "data")
        for quantity, U in cert.max_U.items():
            _quantity(data, quantity, U, _unit_of(cert, quantity), label=quantity,
                      ref_type="magbench_maxU")

    meta = _sub(result, "measurementMetaData")
    _meta(meta, "magbench_verdict",
          f"verdict of the verification: {results.verdict}",
          conformity=_conformity(results.verdict))


def _check(data: ET.Element, check: Check) -> None:
    quantity = _sub(data, "quantity", refType="magbench_check")
    _text(quantity, "name", f"{check.quantity} error")
    _real(quantity, check.error, check.unit, U=check.U, label=check.quantity)
    meta = _sub(quantity, "measurementMetaData")
    how = ("the value against the limit alone, U not evaluated" if check.U is None
           else "under the decision rule")
    meaning = {"pass": "conforms", "fail": "does not conform",
               "undecided": "no statement of conformity is made"}.get(check.verdict, "")
    declaration = f"{check.verdict}: {meaning} ({how})"
    statement = _meta(meta, "magbench_verdict", declaration,
                      conformity=_conformity(check.verdict))
    limit = _sub(statement, "data")
    _quantity(limit, "limit: the check conforms if |error| <= limit", check.limit, check.unit,
              ref_type="magbench_limit")


def _adjustment(parent: ET.Element, cert: Certificate) -> None:
    """The calibration: the coefficients loaded into the sensor sub, B = K (m - b)."""
    co = cert.coefficients
    result = _sub(parent, "measurementResult", refType="magbench_adjustment")
    _text(result, "name", "Adjustment: coefficients for the sensor sub's firmware")
    thermal = co.thermal_model == "linear"
    description = _rich(result, "description", " ".join([
        f"calibration run {cert.calibration_run}: the corrected field B from the raw "
        "reading m" + (" at temperature T, dT = T - t_ref" if thermal else "") + ".",
        *co.notes]))
    formula = _sub(description, "formula")
    _sub(formula, "latex",
         (r"\mathbf{B} = \mathbf{K}\,\mathrm{diag}(1 + \mathbf{k}_T\,\Delta T)\,"
          r"(\mathbf{m} - \mathbf{b} - \mathbf{b}_T\,\Delta T)") if thermal
         else r"\mathbf{B} = \mathbf{K}\,(\mathbf{m} - \mathbf{b})")
    methods = _sub(result, "usedMethods")
    method = _sub(methods, "usedMethod", refType="magbench_calibrationModel")
    _text(method, "name", f"calibration model: {co.model}")
    _rich(method, "description", f"fit method: {co.method}; thermal model: {co.thermal_model}")
    method = _sub(methods, "usedMethod", refType="magbench_procedure")
    _text(method, "name", cert.procedure)
    conditions = _sub(result, "influenceConditions")
    _temperature(conditions, cert.conditions)
    _reference_field(conditions, cert.conditions, None)

    results = _sub(result, "results")
    _matrix(results, "K", "scale and misalignment matrix K (row-major)",
            [x for row in co.K for x in row], "1", "magbench_K")
    _matrix(results, "b", "offset b", list(co.b), "uT", "magbench_b")
    entry = _sub(results, "result", refType="magbench_handedness")
    _text(entry, "name", "handedness")
    _rich(_sub(entry, "data"), "text", co.handedness)
    entry = _sub(results, "result", refType="magbench_thermal")
    _text(entry, "name", f"thermal model: {co.thermal_model}")
    data = _sub(entry, "data")
    _thermal(data, co)
    entry = _sub(results, "result", refType="magbench_fieldErrorRms")
    _text(entry, "name", "RMS field error of the fit")
    _quantity(_sub(entry, "data"), "RMS field error", co.field_error_rms_uT, "uT")


def _thermal(data: ET.Element, co: Coefficients) -> None:
    fitted = (co.thermal_model == "linear" and co.t_ref_c is not None
              and co.db_dT_uT_per_c is not None and co.dk_dT_per_c is not None)
    if not fitted:
        _rich(data, "text", "no thermal model fitted")
        return
    _quantity(data, "reference temperature t_ref", co.t_ref_c, "degC", ref_type="magbench_tRef")
    for name, values, unit, ref in (
            ("b_T", co.db_dT_uT_per_c, "uT/degC", "magbench_dbdT"),
            ("k_T", co.dk_dT_per_c, "1/degC", "magbench_dkdT")):
        quantity = _sub(data, "quantity", refType=ref)
        _text(quantity, "name", f"{name} per raw axis")
        _real_list(quantity, [f"{name}{i + 1}" for i in range(len(values))], values, unit)


def _matrix(results: ET.Element, symbol: str, name: str, values: list[float], unit: str,
            ref: str) -> None:
    entry = _sub(results, "result", refType=ref)
    _text(entry, "name", name)
    quantity = _sub(_sub(entry, "data"), "quantity", refType=ref)
    _text(quantity, "name", symbol)
    n = len(values)
    labels = ([f"{symbol}{i // 3 + 1}{i % 3 + 1}" for i in range(n)] if n == 9
              else [f"{symbol}{i + 1}" for i in range(n)])
    _real_list(quantity, labels, values, unit)


def _temperature(conditions: ET.Element, c: Conditions) -> None:
    condition = _sub(conditions, "influenceCondition", refType="magbench_temperature")
    _text(condition, "name", "temperature of the sensor sub")
    _rich(condition, "description", "range covered by the calibration data")
    data = _sub(condition, "data")
    if c.temperature_range_c is None:
        _rich(data, "text", "no temperature recorded in the calibration data")
        return
    low, high = c.temperature_range_c
    _quantity(data, "minimum", low, "degC", ref_type="magbench_temperatureMin")
    _quantity(data, "maximum", high, "degC", ref_type="magbench_temperatureMax")


def _reference_field(conditions: ET.Element, c: Conditions, status: str | None) -> None:
    """The local field reference; its standard uncertainties (k = 1) stated as expanded
    (k = 2), the form D-SI gives."""
    condition = _sub(conditions, "influenceCondition", refType="magbench_referenceField")
    _text(condition, "name", "reference magnetic field")
    _rich(condition, "description",
          f"source: {c.reference_source}; standard uncertainties (k = 1): total field "
          f"{_num(c.reference_u_total_nT)} nT, dip {_num(c.reference_u_dip_deg)} deg, "
          f"declination {_num(c.reference_u_declination_deg)} deg")
    if status:
        _sub(condition, "status", status)
    data = _sub(condition, "data")
    k = COVERAGE_FACTOR
    _quantity(data, "total field", c.reference_total_uT, "uT",
              U=k * c.reference_u_total_nT / 1000.0, ref_type="magbench_referenceTotal")
    _quantity(data, "dip", c.reference_dip_deg, "deg", U=k * c.reference_u_dip_deg,
              ref_type="magbench_referenceDip")
    _quantity(data, "declination", c.reference_declination_deg, "deg",
              U=k * c.reference_u_declination_deg, ref_type="magbench_referenceDeclination")


def _measuring_equipments(result: ET.Element, cert: Certificate) -> None:
    trace = cert.traceability
    equipments = _sub(result, "measuringEquipments")
    encoders = _sub(equipments, "measuringEquipment", refType="magbench_encoders")
    _text(encoders, "name", "turntable angle encoders")
    _rich(encoders, "description", trace.encoders)
    quantities = _sub(encoders, "measuringEquipmentQuantities")
    entry = _sub(quantities, "measuringEquipmentQuantity")
    _text(entry, "name", "standard uncertainty (k = 1) of the angle")
    _real(entry, trace.encoder_u_deg, "deg")
    reference = _sub(equipments, "measuringEquipment", refType="magbench_fieldReference")
    _text(reference, "name", f"magnetic field reference: {cert.conditions.reference_source}")
    if trace.reference:
        _rich(reference, "description", trace.reference)


def _used_method(result: ET.Element, procedure: str) -> None:
    method = _sub(_sub(result, "usedMethods"), "usedMethod", refType="magbench_procedure")
    _text(method, "name", procedure)


# --- building blocks ---------------------------------------------------------------------


def _d(tag: str) -> str:
    return f"{{{DCC_NS}}}{tag}"


def _si(tag: str) -> str:
    return f"{{{SI_NS}}}{tag}"


def _sub(parent: ET.Element, tag: str, text: str | None = None, *, ns: str = DCC_NS,
         **attrs: str) -> ET.Element:
    element = ET.SubElement(parent, f"{{{ns}}}{tag}", attrs)
    if text is not None:
        element.text = text
    return element


def _text(parent: ET.Element, tag: str, content: str) -> ET.Element:
    """A ``dcc:textType`` element: the content in the certificate's language."""
    element = _sub(parent, tag)
    _sub(element, "content", content, lang=LANG)
    return element


def _rich(parent: ET.Element, tag: str, content: str) -> ET.Element:
    """A ``dcc:richContentType`` element with its text in the certificate's language."""
    element = _sub(parent, tag)
    _sub(element, "content", content, lang=LANG)
    return element


def _contact(parent: ET.Element, name: str, address: str | None) -> None:
    """A ``dcc:contactType``: the certificate holds no e-mail (the schema requires the
    element: empty) and the address only as one line of text."""
    _text(parent, "name", name)
    _sub(parent, "eMail", "")
    _rich(_sub(parent, "location"), "further",
          address if address else "address not stated on the certificate")


def _identification(parent: ET.Element, issuer: str, value: str, name: str,
                    ref_type: str) -> None:
    identification = _sub(parent, "identification", refType=ref_type)
    _sub(identification, "issuer", issuer)
    _sub(identification, "value", value)
    _text(identification, "name", name)


def _statement(parent: ET.Element, ref_type: str, declaration: str, *,
               convention: str | None = None, date: str | None = None,
               conformity: str | None = None, location: str | None = None) -> ET.Element:
    """An administrative statement, its children in the schema's order."""
    statement = _sub(parent, "statement", refType=ref_type)
    if convention is not None:
        _sub(statement, "convention", convention)
    _rich(statement, "declaration", declaration)
    if date is not None:
        _sub(statement, "date", date)
    if conformity is not None:
        _sub(statement, "conformity", conformity)
    if location is not None:
        _rich(_sub(statement, "location"), "further", location)
    return statement


def _meta(parent: ET.Element, ref_type: str, declaration: str, *,
          conformity: str | None) -> ET.Element:
    metadata = _sub(parent, "metaData", refType=ref_type)
    _rich(metadata, "declaration", declaration)
    if conformity is not None:
        _sub(metadata, "conformity", conformity)
    return metadata


def _quantity(parent: ET.Element, name: str, value: float, unit: str, *,
              U: float | None = None, label: str | None = None,
              ref_type: str | None = None) -> ET.Element:
    quantity = _sub(parent, "quantity", **({"refType": ref_type} if ref_type else {}))
    _text(quantity, "name", name)
    _real(quantity, value, unit, U=U, label=label)
    return quantity


def _real(parent: ET.Element, value: float, unit: str, *, U: float | None = None,
          label: str | None = None) -> None:
    """``si:real``: the value, its D-SI unit and, where known, U with k and p."""
    real = _sub(parent, "real", ns=SI_NS)
    if label is not None:
        _sub(real, "label", label, ns=SI_NS)
    _sub(real, "value", _num(value), ns=SI_NS)
    _sub(real, "unit", _si_unit(unit), ns=SI_NS)
    if U is not None:
        expanded = _sub(real, "expandedUnc", ns=SI_NS)
        _sub(expanded, "uncertainty", _num(U), ns=SI_NS)
        _sub(expanded, "coverageFactor", f"{COVERAGE_FACTOR:g}", ns=SI_NS)
        _sub(expanded, "coverageProbability", f"{COVERAGE_PROBABILITY:g}", ns=SI_NS)


def _real_list(parent: ET.Element, labels: list[str], values: Iterable[float],
               unit: str) -> None:
    """``si:realListXMLList``: space-separated labels, values and one unit per value."""
    values = list(values)
    listed = _sub(parent, "realListXMLList", ns=SI_NS)
    _sub(listed, "labelXMLList", " ".join(labels), ns=SI_NS)
    _sub(listed, "valueXMLList", " ".join(_num(v) for v in values), ns=SI_NS)
    _sub(listed, "unitXMLList", " ".join([_si_unit(unit)] * len(values)), ns=SI_NS)


def _num(value: float) -> str:
    """The shortest text that reads back as the same binary64 (D-SI has no NaN or inf)."""
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"a DCC value must be finite, not {x!r}")
    return repr(x)


def _si_unit(unit: str) -> str:
    try:
        return SI_UNITS[unit]
    except KeyError:
        raise ValueError(f"no D-SI unit for {unit!r} (known: {', '.join(SI_UNITS)})") from None


def _unit_of(cert: Certificate, quantity: str) -> str:
    for check in cert.as_left.checks:
        if check.quantity == quantity:
            return check.unit
    return UNITS[quantity]  # a quantity with no as-left check: its usual unit


def _by_station(checks: Iterable[Check]) -> dict[str, list[Check]]:
    stations: dict[str, list[Check]] = {}
    for check in checks:
        stations.setdefault(check.station, []).append(check)
    return stations


def _conformity(verdict: str) -> str | None:
    """DCC 3.1.2's conformity for a verdict; None (no statement) for undecided."""
    if verdict in MEASUREMENT_VERDICTS:
        return verdict
    if verdict == Verdict.UNDECIDED:
        return None
    raise ValueError(f"unknown verdict {verdict!r} (pass, fail or undecided)")


def _rule_name(cert: Certificate) -> str:
    rule = cert.decision_rule
    return (f"guard-band w = {rule.guard_band:g} U" if rule.rule == "guard-band"
            else rule.rule)
