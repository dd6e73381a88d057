"""Issued certificates, their files and their actions (approve, amend, withdraw)."""

from __future__ import annotations

import contextlib
import hashlib
import sqlite3
from typing import TYPE_CHECKING, Any

from bench.errors import UserInputError
from bench.store.schema import (
    CertificateAction,
    StoredCertificate,
)

if TYPE_CHECKING:
    pass

from bench.store.files import RunKey, StoreFile, _json, _json_or_null, _load, _now


class Certificates(StoreFile):
    """Certificates and their actions."""

    def numbering(self, prefix: str, year: int) -> contextlib.AbstractContextManager[None]:
        """Nothing to hold here: UNIQUE(prefix, year, seq) and the caller's retry number a
        bench's own certificates (the lab store holds a lock per series instead)."""
        return contextlib.nullcontext()

    def next_certificate_number(self, prefix: str, year: int) -> str:
        """The number the next certificate of ``prefix`` in ``year`` would get."""
        [(seq,)] = self._rows("SELECT coalesce(max(seq), 0) FROM certificates WHERE prefix = ?"
                              " AND year = ?", (prefix, year))
        return f"{prefix}-{year:04d}-{int(seq) + 1:04d}"

    def add_certificate(self, number: str, run: RunKey, document: dict[str, Any],
                        files: dict[str, bytes], *, replaces: str | None = None,
                        reason: str | None = None) -> StoredCertificate:
        """Record an issued certificate with its files; a number taken meanwhile raises
        ``CertificateNumberTaken`` (render again with the next one).  An amendment names
        the certificate it ``replaces`` and why: that one gets its ``amend`` action in the
        same transaction."""
        prefix, year, seq = _certificate_parts(number)
        ref = self._ref(run)
        old = None if replaces is None else self.certificate(replaces)
        try:
            with self._tx() as conn:
                cur = conn.execute(
                    "INSERT INTO certificates (number, prefix, year, seq, run_id, issued_at, "
                    "issued_by, document, replaces) VALUES (?,?,?,?,?,?,?,?,?)",
                    (number, prefix, year, seq, ref.id, _now(), self.actor, _json(document),
                     replaces))
                cert_id = int(cur.lastrowid)
                self._add_files(conn, cert_id, files)
                self._audit(conn, "certificate.issue", ref.id,
                            {"number": number, "files": sorted(files), "replaces": replaces})
                if old is not None:
                    self._add_action(conn, old, "amend", reason, {"replaced_by": number})
        except sqlite3.IntegrityError as exc:
            if "certificates." in str(exc):  # the number (or its sequence) is taken
                raise CertificateNumberTaken(number) from None
            if "certificate_actions." in str(exc):
                raise UserInputError(f"certificate {replaces} was amended meanwhile (by "
                                     "another process); nothing was issued") from None
            raise
        return self.certificate(number)

    def add_certificate_action(self, number: str, action: str, reason: str | None = None,
                               data: Any = None, files: dict[str, bytes] | None = None,
                               actor: str | None = None) -> StoredCertificate:
        """Record an approval (with the signed files) or a withdrawal of a certificate."""
        cert = self.certificate(number)
        try:
            with self._tx() as conn:
                self._add_action(conn, cert, action, reason, data, actor)
                self._add_files(conn, cert.id, files or {})
        except sqlite3.IntegrityError:  # the same action by another process meanwhile
            raise UserInputError(f"certificate {number}: {action} was recorded meanwhile "
                                 "by another process; nothing was changed") from None
        return self.certificate(number)

    def _add_action(self, conn: sqlite3.Connection, cert: StoredCertificate, action: str,
                    reason: str | None, data: Any, actor: str | None = None) -> None:
        conn.execute("INSERT INTO certificate_actions (certificate_id, action, t, actor, "
                     "reason, data) VALUES (?,?,?,?,?,?)",
                     (cert.id, action, _now(), actor or self.actor, reason,
                      _json_or_null(data)))
        self._audit(conn, f"certificate.{action}", cert.run_id,
                    {"number": cert.number, "reason": reason}, actor=actor)

    @staticmethod
    def _add_files(conn: sqlite3.Connection, cert_id: int, files: dict[str, bytes]) -> None:
        conn.executemany("INSERT INTO certificate_files (certificate_id, name, sha256, "
                         "content) VALUES (?,?,?,?)",
                         [(cert_id, name, hashlib.sha256(data).hexdigest(), data)
                          for name, data in files.items()])

    def _has_table(self, name: str) -> bool:
        """False for a table a read-only older store does not have yet."""
        return bool(self._rows("SELECT 1 FROM sqlite_master WHERE type = 'table' AND "
                               "name = ?", (name,)))

    def _has_certificates(self) -> bool:
        """False for a read-only v2 store (no certificates table, none issued)."""
        return self._has_table("certificates")

    def certificate(self, number: str) -> StoredCertificate:
        rows = self._query("SELECT * FROM certificates WHERE number = ?", (number,)) \
            if self._has_certificates() else []
        if not rows:
            raise UserInputError(f"no certificate {number}; `magbench show RUN` lists a "
                                 "run's certificates")
        return self._certificate(rows[0])

    def certificates(self, run: RunKey | None = None) -> list[StoredCertificate]:
        """Certificates issued on ``run`` (its as-left verification), or all, oldest first."""
        if not self._has_certificates():
            return []
        if run is None:
            rows = self._query("SELECT * FROM certificates ORDER BY id")
        else:
            rows = self._query("SELECT * FROM certificates WHERE run_id = ? ORDER BY id",
                               (self._ref(run).id,))
        return [self._certificate(r) for r in rows]

    def certificate_file(self, number: str, name: str) -> bytes:
        cert = self.certificate(number)
        [(content,)] = self._rows("SELECT content FROM certificate_files WHERE "
                                  "certificate_id = ? AND name = ?", (cert.id, name)) or \
            [(None,)]
        if content is None:
            raise UserInputError(f"certificate {number} has no file {name!r}; it has "
                                 f"{', '.join(cert.files)}")
        return bytes(content)

    def _certificate(self, r: sqlite3.Row) -> StoredCertificate:
        files = {name: digest for name, digest in self._rows(
            "SELECT name, sha256 FROM certificate_files WHERE certificate_id = ? ORDER BY id",
            (r["id"],))}
        actions = tuple(
            CertificateAction(a["id"], a["action"], a["t"], a["actor"], a["reason"],
                              _load(a["data"]))
            for a in (self._query("SELECT * FROM certificate_actions WHERE certificate_id = ? "
                                  "ORDER BY id", (r["id"],))
                      if self._has_table("certificate_actions") else []))
        return StoredCertificate(r["id"], r["number"], r["run_id"], r["issued_at"],
                                 r["issued_by"], _load(r["document"]), files,
                                 r["replaces"] if "replaces" in r.keys() else None,  # noqa: SIM118 (a Row)
                                 actions)


class CertificateNumberTaken(Exception):
    """Another process issued this number first."""


def _certificate_parts(number: str) -> tuple[str, int, int]:
    prefix, year, seq = number.rsplit("-", 2)
    return prefix, int(year), int(seq)


