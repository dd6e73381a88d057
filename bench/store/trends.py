"""The nightly campaign's trend rows (one figure of one case a night)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

from bench.store.schema import (
    TrendRow,
)

if TYPE_CHECKING:
    pass

from bench.store.files import StoreFile, _float_or_none, _now


class Trends(StoreFile):
    """Nightly trend rows."""

    def add_trends(self, rows: Iterable[TrendRow]) -> int:
        """Append one night's figures in one transaction; returns how many were stored."""
        batch = [(r.night, r.campaign, r.case_id, r.metric, _float_or_none(r.value), r.unit,
                  r.better, r.software_version, r.git_sha, _now()) for r in rows]
        if any(b[6] not in ("lower", "higher") for b in batch):
            raise ValueError("a trend row's `better` must be 'lower' or 'higher'")
        with self._tx() as conn:
            conn.executemany(
                "INSERT INTO trends (night, campaign, case_id, metric, value, unit, better, "
                "software_version, git_sha, t) VALUES (?,?,?,?,?,?,?,?,?,?)", batch)
            self._audit(conn, "trends.add", None, {"rows": len(batch),
                                                   "campaigns": sorted({b[1] for b in batch})})
        return len(batch)

    def trends(self, case_id: str | None = None, metric: str | None = None) -> list[TrendRow]:
        """Stored trend rows (optionally one case's, one metric's), oldest night first."""
        if not self._has_table("trends"):
            return []
        rows = self._query("SELECT * FROM trends WHERE (?1 IS NULL OR case_id = ?1) AND "
                           "(?2 IS NULL OR metric = ?2) ORDER BY night, id", (case_id, metric))
        return [TrendRow(r["night"], r["campaign"], r["case_id"], r["metric"], r["value"],
                         r["unit"], r["better"], r["software_version"], r["git_sha"], r["id"])
                for r in rows]
