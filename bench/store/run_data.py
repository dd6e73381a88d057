"""What a run records besides samples: events (log lines among them), calibration results and
measurements with their verdicts."""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.outcomes import MEASUREMENT_VERDICTS, Measurement, Verdict
from bench.store.schema import (
    Event,
    StoredMeasurement,
    StoredResult,
)

if TYPE_CHECKING:
    from bench.calibration.api import CalibrationResult

from bench.store.files import RunKey, StoreFile, _float_or_none, _json, _json_or_null, _load, _now

# "applied": what a run applied to the sub's readings (``bench.run.calibrations``)
EVENT_KINDS = ("step", "prompt", "answer", "fault", "recovery", "device", "info", "warning",
               "error", "log", "applied")
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


class RunData(StoreFile):
    """Events, results and measurements of a run."""

    def add_event(self, run: RunKey, kind: str, message: str, data: Any = None,
                  level: str | None = None) -> int:
        """Append an event; log lines are ``kind='log'`` with a ``level``."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, not {kind!r}")
        if (kind == "log") != (level is not None) or (level and level not in LOG_LEVELS):
            raise ValueError(f"a log event needs a level in {LOG_LEVELS} (other kinds none)")
        ref = self._ref(run)
        with self._tx() as conn:
            cur = conn.execute("INSERT INTO events (run_id, t, kind, level, message, data) "
                               "VALUES (?,?,?,?,?,?)", (ref.id, _now(), kind, level, message,
                                                        _json_or_null(data)))
            event_id = int(cur.lastrowid)
            self._link(conn, ref.id, {"events": (event_id, event_id)})
        return event_id

    def add_log(self, run: RunKey, level: str, message: str, data: Any = None) -> int:
        return self.add_event(run, "log", message, data, level=level.lower())

    def events(self, run: RunKey, kind: str | None = None) -> list[Event]:
        rows = self._query("SELECT * FROM events WHERE run_id = ?1 AND (?2 IS NULL OR "
                           "kind = ?2) ORDER BY id", (self._ref(run).id, kind))
        return [Event(r["id"], r["run_id"], r["t"], r["kind"], r["level"], r["message"],
                      _load(r["data"])) for r in rows]

    def add_result(self, run: RunKey, result: CalibrationResult) -> int:
        """Store a calibration result against the run whose samples produced it."""
        ref = self._ref(run)
        obs = result.observability.to_dict()
        axis = result.observability.rotation_axis
        obs["rotation_axis"] = None if axis is None else np.asarray(axis).tolist()
        history = None if result.history is None else _json(np.asarray(result.history))
        o = result.outliers
        details = {"warnings": list(result.warnings), "bound_hits": list(result.bound_hits),
                   "outliers": {"t_s": list(o.t_s), "reason": list(o.reason),
                                "threshold_uT": o.threshold_uT,
                                "runs": [list(r) for r in o.runs]},
                   "thermal": result.thermal.to_dict()}
        with self._tx() as conn:
            cur = conn.execute(
                "INSERT INTO results (run_id, method, model, K, b, field_ref_uT, dip_ref_deg,"
                " metrics, observability, history, notes, runtime_s, evaluations, seed,"
                " created_at, details) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (ref.id, result.method, result.model, _json(result.K), _json(result.b),
                 float(result.field_ref_uT), float(result.dip_ref_deg), _json(result.metrics),
                 _json(obs), history, _json(list(result.notes)), float(result.runtime_s),
                 int(result.evaluations), None if result.seed is None else int(result.seed),
                 _now(), _json(details)))
            result_id = int(cur.lastrowid)
            audit = self._audit(conn, "result.add", ref.id, {"result_id": result_id,
                                                             "method": result.method,
                                                             "model": result.model})
            self._link(conn, ref.id, {"results": (result_id, result_id),
                                      "audit": (audit, audit)})
        return result_id

    def results(self, run: RunKey) -> list[StoredResult]:
        rows = self._query("SELECT * FROM results WHERE run_id = ? ORDER BY id",
                           (self._ref(run).id,))
        return [result_from_row(r) for r in rows]

    def add_measurement(self, run: RunKey, m: Measurement) -> int:
        """Store a measurement as taken: value, unit, limits and the verdict given."""
        if m.verdict not in MEASUREMENT_VERDICTS:
            raise ValueError(f"verdict must be 'pass' or 'fail', not {m.verdict!r}")
        if not math.isfinite(m.value):
            raise ValueError(f"measurement {m.name!r}: value {m.value} is not a finite number")
        ref = self._ref(run)
        with self._tx() as conn:
            cur = conn.execute(
                "INSERT INTO measurements (run_id, name, value, unit, low, high, verdict, "
                "station, t) VALUES (?,?,?,?,?,?,?,?,?)",
                (ref.id, m.name, float(m.value), m.unit, _float_or_none(m.low),
                 _float_or_none(m.high), str(m.verdict), m.station, _now()))
            measurement_id = int(cur.lastrowid)
            self._link(conn, ref.id, {"measurements": (measurement_id, measurement_id)})
        return measurement_id

    def measurements(self, run: RunKey) -> list[StoredMeasurement]:
        rows = self._query("SELECT * FROM measurements WHERE run_id = ? ORDER BY id",
                           (self._ref(run).id,))
        return [measurement_from_row(r) for r in rows]


def measurement_from_row(r: Any) -> StoredMeasurement:
    """A measurements row (the journal's, or the lab store's: any mapping of its columns)."""
    return StoredMeasurement(r["id"], r["run_id"], r["name"], r["value"], r["unit"],
                             r["low"], r["high"], Verdict(r["verdict"]), r["station"], r["t"])


def result_from_row(r: Any) -> StoredResult:
    """A results row (any mapping of its columns: the journal's, or the lab store's)."""
    return StoredResult(
        r["id"], r["run_id"], r["created_at"], r["method"], r["model"],
        np.array(json.loads(r["K"]), dtype=float), np.array(json.loads(r["b"]), dtype=float),
        r["field_ref_uT"], r["dip_ref_deg"], json.loads(r["metrics"]),
        json.loads(r["observability"]), r["runtime_s"], r["evaluations"], r["seed"],
        None if r["history"] is None else np.array(json.loads(r["history"]), dtype=float),
        json.loads(r["notes"]), **_details(r["details"]))


def _details(text: str | None) -> dict[str, Any]:
    """A result's warnings, outliers, bound hits and thermal model (empty before v2)."""
    d = _load(text) or {}
    return {k: d[k] for k in ("warnings", "outliers", "bound_hits", "thermal") if k in d}


