"""A run's row: its start, its end (once, sealed), runs left running by a process that is gone,
and looking runs up."""

from __future__ import annotations

import json
import os
import socket
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench import __version__
from bench.errors import UserInputError
from bench.integrity.chain import (
    Sealer,
    seal_message,
)
from bench.outcomes import END_STATUSES, RUN_STATUSES, RUN_VERDICTS, RunStatus, Verdict
from bench.store.schema import (
    Run,
    RunRef,
)

if TYPE_CHECKING:
    pass

from dataclasses import dataclass

from bench.store.files import RunKey, StoreError, StoreFile, _json, _now, _space_hint

INTERRUPTED_OUTCOME = "the process ended without closing the run (killed or crashed)"


def _values(members: tuple[RunStatus, ...] | tuple[Verdict, ...]) -> tuple[str, ...]:
    return tuple(str(m) for m in members)  # an error message lists the strings, not reprs


class Runs(StoreFile):
    """Runs: create, finish, mark interrupted, find."""

    def create_run(self, procedure: str, version: str, parameters: dict[str, Any],
                   bench_config: dict[str, Any], devices: dict[str, Any],
                   operator: str, station: str | None = None,
                   station_code: str | None = None) -> RunRef:
        """Record the start of a run (status 'running', this process and host).

        Its uid is ``R-YYYYMMDD-NNNN`` (UTC date, counted per day), or with a station code
        (``station_code``, else ``[station] code`` of ``bench_config``)
        ``R-YYYYMMDD-B2-NNNN``, counted per day and code."""
        code = station_code or (bench_config.get("station") or {}).get("code")
        pid, stat = os.getpid(), _proc_stat(os.getpid())
        record = (procedure, str(version), _json(parameters), _json(bench_config),
                  _json(devices), operator, __version__, pid, socket.gethostname(),
                  None if stat is None else stat[1])
        with self._tx() as conn:
            started = _now()
            prefix = f"R-{started[:10].replace('-', '')}-{code + '-' if code else ''}"
            # the day's uids of this form only: R-…-NNNN and R-…-B2-NNNN count apart
            last = conn.execute("SELECT uid FROM runs WHERE uid GLOB ? AND substr(uid, ?) "
                                "NOT GLOB '*[^0-9]*' ORDER BY length(uid) DESC, uid DESC "
                                "LIMIT 1", (prefix + "[0-9]*", len(prefix) + 1)).fetchone()
            uid = f"{prefix}{int(last[0][len(prefix):]) + 1 if last else 1:04d}"
            cur = conn.execute(
                "INSERT INTO runs (uid, procedure, procedure_version, parameters, bench_config,"
                " devices, operator, software_version, pid, hostname, process_start, status,"
                " started_at, station) VALUES (?,?,?,?,?,?,?,?,?,?,?,'running',?,?)",
                (uid, *record, started, station))
            run_id = int(cur.lastrowid)
            audit = self._audit(conn, "run.start", run_id, {
                "uid": uid, "procedure": procedure, "version": str(version)}, actor=operator)
            self._link(conn, run_id, {"runs": (run_id, run_id), "audit": (audit, audit)})
        return RunRef(run_id, uid)

    def finish_run(self, run: RunKey, status: str, outcome: str,
                   verdict: str = Verdict.NONE, sealer: Sealer | None = None) -> None:
        """Record how a run ended and its verdict (pass, fail, none); a run ends once (a
        second call raises UserInputError).  With ``sealer`` (the bench key) the chain's
        head is signed in the same transaction: the run is sealed."""
        if status not in END_STATUSES:
            raise ValueError(f"status must be one of {_values(END_STATUSES)}, not {status!r}")
        if verdict not in RUN_VERDICTS:
            raise ValueError(f"verdict must be one of {_values(RUN_VERDICTS)}, not {verdict!r}")
        ref = self._ref(run)
        lost: StoreError | None = None
        for writer in [w for w in self._writers if w.run.id == ref.id]:
            try:
                writer.close()  # the run's last samples go in before it is closed
            except StoreError as exc:  # still record the end, then report it
                lost = lost or exc
        if lost is not None:
            outcome += f" (the last samples were not stored: {lost})"
        with self._tx() as conn:
            done = conn.execute("UPDATE runs SET status=?, outcome=?, verdict=?, ended_at=? "
                                "WHERE id=? AND status='running'",
                                (status, outcome, verdict, _now(), ref.id))
            if done.rowcount == 1:
                audit = self._audit(conn, "run.end", ref.id, {
                    "status": status, "outcome": outcome, "verdict": verdict,
                    "sealed_by": None if sealer is None else sealer.name})
                n, head = self._link(conn, ref.id, {"runs.end": (ref.id, ref.id),
                                                    "audit": (audit, audit)})
                if sealer is not None:
                    conn.execute(
                        "INSERT INTO seals (run_id, n, head, signer, certificate, signature, "
                        "sealed_at) VALUES (?,?,?,?,?,?,?)",
                        (ref.id, n, head, sealer.name, sealer.certificate_pem,
                         sealer.sign(seal_message(ref.uid, n, head)), _now()))
        if lost is not None:
            raise lost
        if done.rowcount == 1:
            return
        ended = self.get_run(ref.id)
        raise UserInputError(f"run {ended.uid} has already ended ({ended.status}: "
                             f"{ended.outcome}); a run is finished only once")

    def mark_interrupted(self, include_other_hosts: bool = False) -> list[RunRef]:
        """Close runs left 'running' by a process that is gone; call it at start-up.

        A run from another host is left alone unless ``include_other_hosts`` (its process
        cannot be checked from here).  The run's ``ended_at`` is when this was noticed.
        """
        if self.read_only:
            return []  # cannot be written: the readers show such runs as `running?`
        host = socket.gethostname()
        rows = self._query("SELECT id, uid, pid, hostname, process_start FROM runs "
                           "WHERE status='running' ORDER BY id")
        gone = [r for r in rows if (r["hostname"] == host and
                                    not _pid_alive(r["pid"], r["process_start"]))
                or (r["hostname"] != host and include_other_hosts)]
        marked: list[RunRef] = []
        if not gone:
            return marked
        try:
            with self._tx() as conn:
                for r in gone:
                    done = conn.execute("UPDATE runs SET status='interrupted', outcome=?, "
                                        "ended_at=? WHERE id=? AND status='running'",
                                        (INTERRUPTED_OUTCOME, _now(), r["id"]))
                    if done.rowcount:
                        self._audit(conn, "run.interrupted", r["id"],
                                    {"pid": r["pid"], "hostname": r["hostname"],
                                     "outcome": INTERRUPTED_OUTCOME})
                        marked.append(RunRef(r["id"], r["uid"]))
        except sqlite3.Error as exc:  # the disk full, or the file read-only after all
            raise UserInputError(f"{self.path}: cannot mark the runs left running as "
                                 f"interrupted ({exc}); {_space_hint(self.path)}") from None
        return marked

    _RUN_SQL = ("SELECT r.*, (SELECT count(*) FROM samples s WHERE s.run_id = r.id) "
                "AS sample_count FROM runs r")

    def get_run(self, key: RunKey) -> Run:
        """A run by integer id, its digits as text, or its uid (any case)."""
        if isinstance(key, RunRef | Run):
            key = key.id
        if isinstance(key, str) and key.strip().isdigit():
            key = int(key.strip())
        if isinstance(key, int) and not isinstance(key, bool):
            # beyond SQLite's 64-bit integers no run can have that id
            rows = self._query(self._RUN_SQL + " WHERE r.id = ?", (key,)) \
                if -2**63 <= key < 2**63 else []
        else:
            key = str(key).strip().upper()
            rows = self._query(self._RUN_SQL + " WHERE r.uid = ?", (key,))
        if not rows:
            raise UserInputError(f"no run {key}; `magbench runs` lists them")
        return run_from_row(rows[0])

    def list_runs(self, limit: int = 50) -> list[Run]:
        """The newest ``limit`` (≥ 1) runs, newest first, with their sample counts."""
        if limit < 1:  # SQLite reads LIMIT -1 as "no limit"
            raise ValueError(f"limit must be at least 1, not {limit}")
        return [run_from_row(r) for r in self._query(
            self._RUN_SQL + " ORDER BY r.id DESC LIMIT ?", (limit,))]

    def find_runs(self, where: RunFilter, offset: int, limit: int) -> tuple[list[Run], int]:
        """One page of the runs ``where`` selects, newest first, and how many it selects
        (the web pages' list: every value a bound parameter, never SQL text)."""
        sql, args = where.sql()
        [(total,)] = self._rows(f"SELECT count(*) FROM runs r WHERE {sql}", args)
        rows = self._query(self._RUN_SQL + f" WHERE {sql} ORDER BY r.id DESC LIMIT ? OFFSET ?",
                           (*args, limit, offset)) if total > offset else []
        return [run_from_row(r) for r in rows], int(total)

    def procedures(self) -> list[str]:
        """The procedures the store has runs of, by name."""
        return [r[0] for r in self._rows("SELECT DISTINCT procedure FROM runs ORDER BY 1")]

    def latest_run(self, procedure: str | None = None, status: str | None = None,
                   sensor_serial: str | None = None) -> Run | None:
        """The newest run of ``procedure`` with ``status`` on the sub ``sensor_serial``
        (each may be None: any)."""
        if status is not None and status not in RUN_STATUSES:
            raise ValueError(f"status must be one of {_values(RUN_STATUSES)}, not {status!r}")
        rows = self._query(self._RUN_SQL + " WHERE (?1 IS NULL OR r.procedure = ?1) AND "
                           "(?2 IS NULL OR r.status = ?2) AND (?3 IS NULL OR "
                           "json_extract(r.devices, '$.sensor.serial') = ?3) "
                           "ORDER BY r.id DESC LIMIT 1", (procedure, status, sensor_serial))
        return run_from_row(rows[0]) if rows else None

    def _ref(self, run: RunKey) -> RunRef:
        if isinstance(run, RunRef):
            return run
        if isinstance(run, Run):
            return run.ref
        return self.get_run(run).ref


@dataclass(frozen=True)
class RunFilter:
    """Which runs a list shows; None: any.  Dates are ``YYYY-MM-DD`` (UTC), inclusive."""

    station: str | None = None  # the station code the run was recorded under
    procedure: str | None = None
    status: str | None = None
    verdict: str | None = None
    sub: str | None = None  # the sensor sub's serial
    since: str | None = None
    until: str | None = None

    def sql(self) -> tuple[str, tuple[Any, ...]]:
        """The WHERE clause (over ``runs r``) and its parameters."""
        parts, args = ["1"], []
        for value, clause in (
                (self.station, f"{STATION_CODE_SQL} = ?"),
                (self.procedure, "r.procedure = ?"), (self.status, "r.status = ?"),
                (self.verdict, "r.verdict = ?"), (self.sub, f"{SENSOR_SERIAL_SQL} = ?"),
                (self.since, "r.started_at >= ?"),
                (None if self.until is None else f"{self.until}T99", "r.started_at < ?")):
            if value is not None:
                parts.append(clause)
                args.append(value)
        return " AND ".join(parts), tuple(args)


# the expressions the journal's indexes are on (schema V6): keep them identical
STATION_CODE_SQL = "json_extract(r.bench_config, '$.station.code')"
SENSOR_SERIAL_SQL = "json_extract(r.devices, '$.sensor.serial')"


def run_from_row(r: Any) -> Run:
    """A runs row with its ``sample_count`` (any mapping: the journal's, or the lab's)."""
    return Run(r["id"], r["uid"], r["procedure"], r["procedure_version"],
               json.loads(r["parameters"]), json.loads(r["bench_config"]),
               json.loads(r["devices"]), r["operator"], r["software_version"], r["status"],
               r["outcome"], r["started_at"], r["ended_at"], r["pid"], r["hostname"],
               r["sample_count"], r["verdict"], r["station"])


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state, boot id + start tick) of ``pid`` from Linux /proc; None where unknown.

    The start tick tells the run's own process from a later one given the same pid (pids
    are reused, and after a reboot they start again from low numbers).
    """
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # the name in parentheses may hold spaces
    return fields[0], f"{boot}:{fields[19]}"  # fields 3 (state) and 22 (starttime)


def _pid_alive(pid: int, process_start: str | None) -> bool:
    """Is the process that started a run still running?  When unsure, say yes."""
    if pid <= 0 or os.name != "posix":  # os.kill(pid, 0) would terminate on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, belongs to another user
    stat = _proc_stat(pid)
    if stat is None:
        return True
    state, start = stat
    if state in ("Z", "X"):  # killed, not yet reaped by its parent
        return False
    return process_start is None or start == process_start


