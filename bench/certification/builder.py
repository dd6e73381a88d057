"""Building a certificate from the store: which runs it rests on, whether they may be
certified, the checks with their uncertainty and verdicts, and the statement.

The subject is an *as-left* verification run.  It names the calibration it applied (a
finished multi-position run of the same sub); the *as-found* run is a verification of the
same sub that applied no calibration (``calibration=none``) or an earlier one, given or
found.  A calibration that is not identified, mirror-ambiguous or left-handed, or that
carries any warning, is refused: a lab certifies only what the data determine.
"""

from __future__ import annotations

import datetime as dt
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bench import __version__
from bench.calibration.params import pack
from bench.certification import model as cm
from bench.certification.decision import FAIL, PASS, UNDECIDED, Rule
from bench.certification.tool_budget import tool_budget
from bench.certification.uncertainty import (
    Budget,
    CalibrationData,
    ReferenceUncertainty,
    Station,
    uncertainty_budget,
    wmm2025_uncertainty,
)
from bench.config import BenchConfig
from bench.errors import UserInputError
from bench.geomag import ReferenceField
from bench.integrity.chain import Trust
from bench.integrity.verification import verify_run
from bench.outcomes import Measurement, RunStatus
from bench.reference.samples import SampleSet
from bench.reference.stations import CHECKS, station_name
from bench.run.calibrations import (
    REFERENCE_USED,
    CalibrationSource,
    applied_calibration,
    auto_result,
)
from bench.run.procedure import FITTED_SEGMENTS
from bench.store import Store
from bench.store.schema import Run, StoredResult

VERIFICATION, CALIBRATION = "verification", "multi-position"
CHECK_QUANTITIES = {c.name: c.quantity for c in CHECKS}


def applied_run(store: Store, run: Run) -> str | None:
    """The uid of the calibration a verification applied; None: it measured as found."""
    return applied_calibration(store, run).run


def sensor_identity(run: Run) -> dict[str, Any]:
    sensor = (run.devices or {}).get("sensor") or {}
    if not sensor.get("serial"):
        raise UserInputError(f"run {run.uid} has no sensor identity; it cannot be certified")
    return sensor


def check_subject(store: Store, verification: Run) -> tuple[Run, StoredResult]:
    """The as-left verification and its calibration, refused unless both may be
    certified; returns the calibration run and its ``auto`` result."""
    if verification.procedure != VERIFICATION:
        raise UserInputError(f"run {verification.uid} is a {verification.procedure} run; "
                             "a certificate is issued on the as-left verification run")
    if verification.status != RunStatus.FINISHED:
        raise UserInputError(f"verification {verification.uid} is {verification.status}; "
                             "only a finished verification can be certified")
    uid = applied_run(store, verification)
    if uid is None:
        raise UserInputError(f"verification {verification.uid} applied no calibration (as "
                             "found); give the as-left verification, and this one as "
                             "--as-found")
    calibration = store.get_run(uid)
    auto = auto_result(store, calibration)
    if calibration.status != RunStatus.FINISHED or auto is None:
        raise UserInputError(f"calibration {uid} is not a finished run with an auto result")
    refuse_uncertifiable(uid, auto)
    return calibration, auto


def refuse_uncertifiable(uid: str, auto: StoredResult) -> None:
    obs = auto.observability
    if not obs.get("identifiable"):
        raise UserInputError(f"calibration {uid} does not identify all 12 parameters "
                             f"({'; '.join(obs.get('unobservable') or []) or 'see show'}); "
                             "it cannot be certified — calibrate with multi-position")
    mirror = [u for u in obs.get("unobservable") or [] if u.startswith("handedness")]
    if mirror:
        raise UserInputError(f"calibration {uid} is mirror-ambiguous ({mirror[0]}); "
                             "it cannot be certified — add a roll re-clamp")
    det = float(np.linalg.det(auto.K))
    if det <= 0:
        raise UserInputError(f"calibration {uid} is left-handed (det K = {det:.3g}); check "
                             "the sub's axis map — it cannot be certified")
    if auto.warnings:
        raise UserInputError(f"calibration {uid} carries a warning: {auto.warnings[0]}; "
                             "it cannot be certified")


def find_as_found(store: Store, verification: Run, calibration_uid: str,
                  given: str | None) -> Run | None:
    """The given as-found run (checked), else the latest finished verification of the same
    sub before the as-left one that did not apply this calibration; None if there is none."""
    serial = sensor_identity(verification)["serial"]
    if given:
        run = store.get_run(given)
        if run.procedure != VERIFICATION or run.status != RunStatus.FINISHED:
            raise UserInputError(f"--as-found {run.uid} is a {run.status} {run.procedure} "
                                 "run; give a finished verification")
        if sensor_identity(run)["serial"] != serial:
            raise UserInputError(f"--as-found {run.uid} measured sub "
                                 f"{sensor_identity(run)['serial']}, not {serial}")
        if applied_run(store, run) == calibration_uid:
            raise UserInputError(f"--as-found {run.uid} applied the new calibration "
                                 f"{calibration_uid}: that is as left, not as found")
        return run
    for run in store.list_runs(1000):  # newest first
        if run.procedure != VERIFICATION or run.status != RunStatus.FINISHED or run.id >= \
                verification.id or (run.devices or {}).get("sensor", {}).get("serial") \
                != serial:
            continue
        try:
            if applied_run(store, run) != calibration_uid:
                return run
        except UserInputError:  # a verification from before the key was recorded
            continue
    return None


def checks(measurements: Sequence[Measurement], rule: Rule,
           U: Mapping[tuple[str, str], float] | None) -> tuple[cm.Check, ...]:
    """Each stored measurement as a check under the rule, with its U where evaluated."""
    out = []
    for m in measurements:
        quantity = CHECK_QUANTITIES.get(m.name)
        if quantity is None or m.high is None:
            continue
        u = None if U is None else U.get((m.station or "", quantity))
        out.append(cm.Check.of(m, quantity, u, rule.verdict(m.value, m.high, u)))
    return tuple(out)


def conformity_statement(as_left: cm.Results, rule: Rule) -> tuple[str, str | None]:
    """The statement, and a recommendation when U leaves conformity undecided."""
    verdict = as_left.verdict
    n = len(as_left.checks)
    if verdict == PASS:
        return (f"The item conforms: all {n} as-left checks lie within their limits under "
                f"the decision rule ({rule.rule}).", None)
    if verdict == FAIL:
        failed = sum(c.verdict == FAIL for c in as_left.checks)
        return (f"The item does NOT conform: {failed} of {n} as-left checks exceed their "
                f"limits under the decision rule ({rule.rule}).", None)
    undecided = sorted({c.quantity for c in as_left.checks if c.verdict == UNDECIDED})
    return (f"No statement of conformity can be made for {', '.join(undecided)}: the "
            "expanded uncertainty is too large against the limit under the decision rule "
            f"({rule.rule}).",
            "Calibrate against a site survey of the local field with a stated uncertainty "
            "(the geomagnetic model's uncertainty dominates U).")


def temperature_range(store: Store, run: Run) -> tuple[float, float] | None:
    rows = store.sample_rows(run)
    temps = np.array([r.temp_c for r in rows if r.temp_c is not None], float)
    return (float(temps.min()), float(temps.max())) if temps.size else None


def coefficients(auto: StoredResult) -> cm.Coefficients:
    th = auto.thermal or {}

    def tup(v: Any) -> tuple[float, ...] | None:
        return None if v is None else tuple(float(x) for x in np.ravel(v))
    return cm.Coefficients(
        auto.model, auto.method, tuple(tuple(float(x) for x in row) for row in auto.K),
        tuple(float(x) for x in auto.b), "right", th.get("model", "off"), th.get("t_ref_c"),
        tup(th.get("db_dT_uT_per_c")), tup(th.get("dk_dT_per_c")),
        float(auto.metrics["field_error_rms_uT"]), tuple(auto.notes))


def today() -> str:
    return dt.datetime.now(dt.UTC).date().isoformat()


def reference_of(run: Run) -> ReferenceField:
    """The reference field a run was compared with, as it recorded it."""
    used = (run.bench_config or {}).get(REFERENCE_USED)
    if not used:
        raise UserInputError(f"run {run.uid} did not record the reference field it used; "
                             "verify again with this version of magbench")
    return ReferenceField(float(used["total_uT"]), float(used["dip_deg"]),
                          float(used["declination_deg"]), str(used["source"]))


def reference_uncertainty(run: Run, reference: ReferenceField,
                          config: BenchConfig) -> ReferenceUncertainty:
    """The model's own error model, or the survey's stated standard uncertainties (from the
    run's configuration, else today's)."""
    configured = (run.bench_config or {}).get("reference") or {}
    if configured.get("source", "model") == "model":
        return wmm2025_uncertainty(reference.total_uT, reference.dip_deg)
    now = config.reference
    values = [configured.get(k, getattr(now, k)) for k in
              ("field_u_nT", "dip_u_deg", "declination_u_deg")]
    if any(v is None for v in values):
        raise UserInputError("the reference is a site survey without its stated uncertainty: "
                             "set field_u_nT, dip_u_deg and declination_u_deg in [reference]")
    return ReferenceUncertainty.survey(*values, source=f"site survey ({reference.source})")


def fitted_samples(store: Store, calibration: Run) -> SampleSet:
    """The samples the calibration's methods were fitted to (its log names them)."""
    for event in store.events(calibration):
        if isinstance(event.data, dict) and FITTED_SEGMENTS in event.data:
            return store.samples(calibration, list(event.data[FITTED_SEGMENTS]))
    raise UserInputError(f"calibration {calibration.uid} does not name the samples it "
                         "fitted; calibrate again with this version of magbench")


def verification_stations(store: Store, run: Run) -> list[Station]:
    """The as-left run's stations with the encoders' angles and their samples."""
    params = run.parameters
    out = []
    for tilt, azimuth in itertools.product(params["tilts_deg"], params["azimuths_deg"]):
        name = station_name(tilt, azimuth)
        data = store.samples(run, [f"station {name}"])
        out.append(Station(name, float(tilt), float(azimuth), data.g, data.m))
    return out


def as_left_budget(store: Store, config: BenchConfig, verification: Run, calibration: Run,
                   auto: StoredResult) -> Budget:
    """The uncertainty budget of the as-left stations (``bench.certification.uncertainty``;
    of the instrument's own output: ``bench.certification.tool_budget``)."""
    reference = reference_of(verification)
    result = auto.to_result()
    data = CalibrationData.from_result(fitted_samples(store, calibration), result)
    bearing = ((verification.bench_config or {}).get("turntable") or {}).get(
        "outer_zero_bearing_deg", 0.0)
    stations = verification_stations(store, verification)
    reference_u = reference_uncertainty(verification, reference, config)
    applied = applied_calibration(store, verification)
    if applied.source == CalibrationSource.TOOL:
        return tool_budget(data, applied, stations, reference, reference_u,
                           encoder_deg=config.traceability.encoder_u_deg,
                           bearing_deg=float(bearing))
    return uncertainty_budget(data, pack(result.K, result.b), stations, reference,
                              reference_u, encoder_deg=config.traceability.encoder_u_deg,
                              bearing_deg=float(bearing))


def tool_verification(store: Store, verification: Run) -> cm.ToolVerification | None:
    """What the certificate says of a verification of the instrument's own output (None for
    the bench's arithmetic); refused unless a recorded tool-load run loaded the block."""
    applied = applied_calibration(store, verification)
    if applied.source != CalibrationSource.TOOL:
        return None
    if not applied.load_run:
        raise UserInputError(f"verification {verification.uid} checked the sub's block "
                             f"{applied.block_crc}, but no recorded tool-load run loaded it; "
                             "load it with `magbench tool load` and verify the tool again")
    storage = "binary32" if applied.binary32 else "binary64"
    return cm.ToolVerification(
        applied.load_run, applied.block_crc or "", applied.binary32,
        f"The coefficients were loaded into the instrument's non-volatile memory (tool-load "
        f"run {applied.load_run}, block CRC-32 {applied.block_crc}, stored as {storage}) "
        f"and verified on its own corrected output (verification run {verification.uid}).")


def build_certificate(store: Store, config: BenchConfig, verification: str, *,
                      number: str, customer: str, received: dt.date,
                      as_found: str | None = None, issued: str | None = None
                      ) -> tuple[cm.Certificate, Budget]:
    """The certificate's content and the uncertainty budget behind its U values."""
    vrun = store.get_run(verification)
    calibration, auto = check_subject(store, vrun)
    found = find_as_found(store, vrun, calibration.uid, as_found)
    calibrated = vrun.started_at[:10]
    if received.isoformat() > calibrated:
        raise UserInputError(f"--received {received}: after the calibration on {calibrated}")
    budget = as_left_budget(store, config, vrun, calibration, auto)
    d = config.decision
    rule = Rule(d.rule, d.guard_band, d.max_u_fraction)
    left = cm.Results(vrun.uid, calibration.uid,
                      checks(store.measurements(vrun), rule, budget.as_mapping()))
    before = None if found is None else cm.Results(
        found.uid, applied_run(store, found) or "none (as found)",
        checks(store.measurements(found), rule, None))
    statement, recommendation = conformity_statement(left, rule)
    maxima = budget.maximum()
    max_u = {q: maxima[q.replace(" ", "_")].U for q in cm.QUANTITIES}
    sensor = sensor_identity(vrun)
    lab, trace = config.laboratory, config.traceability
    reference, ref_u = reference_of(vrun), budget.reference
    conditions = cm.Conditions(temperature_range(store, calibration), reference.total_uT,
                               reference.dip_deg, reference.declination_deg, reference.source,
                               ref_u.total_nT, ref_u.dip_deg, ref_u.declination_deg)
    cert = cm.Certificate(
        number=number, schema_version=cm.CERTIFICATE_SCHEMA_VERSION,
        issued=issued or today(), received=received.isoformat(), calibrated=calibrated,
        laboratory=cm.Laboratory(config.laboratory_name, lab.address, lab.accreditation_id,
                                 lab.site, lab.country_code),
        customer=customer,
        item=cm.Item("MWD sensor sub: 3-axis magnetometer, 3-axis accelerometer",
                     str(sensor.get("model", "")), str(sensor["serial"]),
                     str(sensor.get("firmware", ""))),
        procedure=f"{calibration.procedure} {calibration.procedure_version}, "
                  f"{vrun.procedure} {vrun.procedure_version}",
        calibration_run=calibration.uid, operator=vrun.operator, conditions=conditions,
        traceability=cm.Traceability(trace.encoders, trace.encoder_u_deg,
                                     trace.reference or ref_u.source),
        decision_rule=cm.DecisionRule(d.rule, d.guard_band, rule.statement()),
        as_found=before, as_left=left, coefficients=coefficients(auto), max_U=max_u,
        conformity=statement, recommendation=recommendation, software_version=__version__,
        tool=tool_verification(store, vrun))
    return cert, budget


__all__ = ["build_certificate", "check_subject", "checks", "conformity_statement",
           "find_as_found"]


def certificate_runs(cert: cm.Certificate) -> list[tuple[str, str]]:
    """(role, uid) of every run the certificate rests on."""
    runs = [("as-left verification", cert.as_left.run), ("calibration", cert.calibration_run)]
    if cert.tool is not None:
        runs.append(("tool load", cert.tool.load_run))
    if cert.as_found is not None:
        runs.append(("as-found verification", cert.as_found.run))
    return runs


def run_integrity(store: Store, cert: cm.Certificate, trust: Trust | None
                  ) -> tuple[tuple[cm.RunIntegrity, ...], list[str]]:
    """The runs' chains and seals as they stand, and what keeps them from being approved
    (an unsealed, tampered or untrusted run; empty when every one is sealed and trusted)."""
    runs, problems = [], []
    for role, uid in certificate_runs(cert):
        status = verify_run(store, uid, trust)
        seal = store.seal(uid) if status.state == "sealed" else None
        runs.append(cm.RunIntegrity(
            role, uid, status.describe(), status.records,
            None if seal is None else seal.head, None if seal is None else seal.signer,
            None if seal is None else seal.signature.hex(),
            None if seal is None else seal.sealed_at))
        if not status.ok:
            problems.append(f"{role} run {uid}: {status.describe()}")
    return tuple(runs), problems
