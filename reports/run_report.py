"""A run as text: its record, results, verification checks and events (``magbench show``),
and the JSON documents of ``magbench runs --json`` and ``magbench show --json``.

The JSON contract (``JSON_SCHEMA_VERSION``): later versions add fields, never rename or
remove one.  Every run field the store holds is given under its record's name; a result is
the object ``magbench calibrate --json`` writes; a number that is not finite is ``null``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
from typing import Any

import numpy as np

from bench.integrity.chain import ChainStatus
from bench.integrity.reader import RunReader
from bench.outcomes import overall
from bench.store import Run, StoredCertificate, StoredResult

JSON_SCHEMA_VERSION = 1


def state_text(store: RunReader, run: Run) -> str:
    """``finished FAIL``; ``running?`` for a run a read-only store still marks running (it
    could not be checked, nor marked interrupted if its process is gone)."""
    return run.state + ("?" if store.read_only and run.status == "running" else "")


def format_run(store: RunReader, key: str, integrity: ChainStatus | None = None) -> str:
    """The run as ``magbench show`` prints it; ``integrity``: its chain and seal, checked."""
    run = store.get_run(key)
    lines = [f"run {run.uid} (id {run.id}): {run.procedure} v{run.procedure_version}",
             f"  status {state_text(store, run)} — {run.outcome or ''}",
             *([f"  records {integrity.describe()}"] if integrity else []),
             f"  station {run.station or '-'}",
             f"  started {run.started_at}, ended {run.ended_at or '-'}; operator "
             f"{run.operator}; magbench {run.software_version}",
             f"  parameters {run.parameters}",
             f"  devices {run.devices}",
             f"  samples {run.sample_count} in segments: "
             f"{', '.join(s for s in store.segments(run.ref) if s) or '-'}"]
    results = store.results(run.ref)
    if results:
        lines.append("results:")
        for r in results:
            m = r.metrics
            lines.append(f"  {r.method:5} {r.model:7} |B| rms {m['field_error_rms_uT']:.4f} µT,"
                         f" dip rms {m['dip_error_rms_deg']:.4f}°, "
                         f"{'identified' if r.observability['identifiable'] else 'NOT identified'}"
                         f", {r.runtime_s * 1e3:.0f} ms")
            for note in r.observability.get("unobservable", [])[:2]:
                lines.append(f"        {note}")
    checks = store.measurements(run.ref)
    if checks:
        lines.append("checks:")
        for c in checks:
            lines.append(f"  {c.station or '':18} {c.name:18} {c.value:+9.3f} {c.unit:3} "
                         f"[{_limit(c.low)}, {_limit(c.high)}] {c.verdict}")
    events = store.events(run.ref)
    lines.append(f"events ({len(events)}):")
    for e in events[-15:]:
        lines.append(f"  {e.t[11:19]} {e.kind:7} {e.message}")
    return "\n".join(lines)


def _limit(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"


# --- JSON -------------------------------------------------------------------------------
def run_json(store: RunReader, run: Run) -> dict[str, Any]:
    """Every field of the run record, plus ``state`` (as ``runs`` shows it) and
    ``sensor_serial`` (from ``devices``, for filtering)."""
    doc = dataclasses.asdict(run)
    doc["state"] = state_text(store, run)
    doc["sensor_serial"] = (run.devices.get("sensor") or {}).get("serial")
    # the lab's identity of the run: its bench's code (as configured for the run), the
    # store it was recorded in, and whether it is in the lab store (null: not asked)
    doc["station_code"] = (run.bench_config.get("station") or {}).get("code")
    doc["store_uid"] = store.store_uid()
    doc["synced"] = getattr(store, "synced", None)
    return doc


def runs_document(store: RunReader, limit: int) -> dict[str, Any]:
    """``magbench runs --json``: the newest ``limit`` runs, newest first."""
    return {"schema_version": JSON_SCHEMA_VERSION, "read_only": store.read_only,
            "runs": [run_json(store, r) for r in store.list_runs(limit)]}


def show_document(store: RunReader, key: str, integrity: ChainStatus | None = None
                  ) -> dict[str, Any]:
    """``magbench show --json``: the run, its results by method, measurements, events,
    certificates and (given) the check of its chain and seal."""
    run = store.get_run(key)
    results: dict[str, Any] = {}
    for stored in store.results(run.ref):
        name, n = stored.method, 2
        while name in results:  # the same method twice in one run: lm, lm#2, ...
            name, n = f"{stored.method}#{n}", n + 1
        results[name] = result_json(run, stored)
    return {"schema_version": JSON_SCHEMA_VERSION, "read_only": store.read_only,
            "run": run_json(store, run), "results": results,
            "measurements": [dataclasses.asdict(m) for m in store.measurements(run.ref)],
            "events": [dataclasses.asdict(e) for e in store.events(run.ref)],
            "certificates": [certificate_json(c) for c in store.certificates(run.ref)],
            **({"integrity": integrity_json(integrity)} if integrity else {})}


def integrity_json(status: ChainStatus) -> dict[str, Any]:
    """The chain and seal check: ``state`` (sealed, unsealed, tampered, untrusted, none),
    ``records`` stored, ``verified`` from the first, ``signer``, ``trusted`` (null: no lab
    CA to check it against), ``problem`` and ``text`` (as ``show`` prints it)."""
    return {"state": status.state, "records": status.records, "verified": status.verified,
            "signer": status.signer, "trusted": status.trusted, "problem": status.problem,
            "text": status.describe()}


def certificate_json(cert: StoredCertificate) -> dict[str, Any]:
    """A certificate issued on the run: its number, when and by whom, its verdict, its
    files with their SHA-256 (the content as issued is in ``document``), its ``state``
    (draft, approved, replaced, withdrawn), what it ``replaces`` and its ``actions``."""
    doc = cert.document
    return {"number": cert.number, "issued_at": cert.issued_at, "issued_by": cert.issued_by,
            "verdict": overall([c["verdict"] for c in doc["as_left"]["checks"]]),
            "files": dict(cert.files), "document": doc, "state": cert.state,
            "replaces": cert.replaces,
            "actions": [{"action": a.action, "t": a.t, "actor": a.actor, "reason": a.reason}
                        for a in cert.actions]}


def result_json(run: Run, stored: StoredResult) -> dict[str, Any]:
    """The object ``magbench calibrate --json`` writes for this result."""
    doc = stored.to_result().to_json()
    source, declination = _reference(run, stored)
    doc["reference_source"] = source
    doc["declination_deg"] = declination
    return doc


def _reference(run: Run, stored: StoredResult) -> tuple[str | None, float | None]:
    """The reference's source and declination: as the run recorded it resolved, or, for a
    run stored before runs recorded it, rebuilt from the run's configuration snapshot at
    its start date (UTC, or a day either side for the bench's local date).  Either is given
    only if it matches the result's field and dip; else (None, None) rather than a guess."""
    from bench.geomag import resolve_reference
    from bench.run.calibrations import REFERENCE_USED

    def same(total: Any, dip: Any) -> bool:
        return isinstance(total, int | float) and isinstance(dip, int | float) and \
            math.isclose(total, stored.field_ref_uT, rel_tol=1e-9, abs_tol=1e-9) and \
            math.isclose(dip, stored.dip_ref_deg, rel_tol=1e-9, abs_tol=1e-9)

    cfg = run.bench_config
    used = cfg.get(REFERENCE_USED) or {}
    if used and same(used.get("total_uT"), used.get("dip_deg")):
        return used.get("source"), used.get("declination_deg")
    ref, loc = cfg.get("reference") or {}, cfg.get("location") or {}
    try:
        day = dt.date.fromisoformat(run.started_at[:10])
    except ValueError:
        return None, None
    for when in (day, day - dt.timedelta(days=1), day + dt.timedelta(days=1)):
        try:
            if ref.get("source") == "survey":
                got = resolve_reference(ref.get("field_uT"), ref.get("dip_deg"),
                                        ref.get("declination_deg"), loc.get("lat_deg"),
                                        loc.get("lon_deg"), loc.get("alt_m", 0.0), when=when)
            else:
                got = resolve_reference(lat_deg=loc.get("lat_deg"), lon_deg=loc.get("lon_deg"),
                                        alt_m=loc.get("alt_m", 0.0), when=when)
        except Exception:  # a snapshot this code cannot read: say nothing rather than guess
            return None, None
        if same(got.total_uT, got.dip_deg):
            return got.source, got.declination_deg
    return None, None


def to_json_text(doc: Any) -> str:
    """Strict JSON (``NaN`` and infinities as ``null``), UTF-8 as is, indented."""
    return json.dumps(_finite(doc), indent=2, ensure_ascii=False, allow_nan=False)


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
