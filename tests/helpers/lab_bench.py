"""Benches for the lab-store tests (no tests here): journals with runs recorded through the
store's own API (samples, events, measurements, a seal), a configuration that points a
bench at a lab store, and the check that a lab copy equals its journal table by table."""

from __future__ import annotations

import datetime as dt
import sqlite3
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from bench.integrity.keys import KeySigner
from bench.lab.schema import column_list, mirror_columns
from bench.outcomes import Measurement, Verdict
from bench.ports import Sample
from bench.store import Store


def test_sealer(name: str = "bench test key") -> KeySigner:
    """A self-signed bench key (no lab CA: the seal verifies, its signer is unchecked)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(days=1))
            .not_valid_after(now + dt.timedelta(days=30)).sign(key, hashes.SHA256()))
    return KeySigner(name, cert, key)


test_sealer.__test__ = False  # type: ignore[attr-defined]  (a helper, not a test)


def record_run(store: Store, samples: int = 50, *, code: str | None = "B2",
               sealer: Any = None, end: bool = True, batch: int = 1000) -> str:
    """A noise-check-like run: samples, an event, a measurement; ended (and sealed by
    ``sealer``) unless ``end`` is False.  Its uid."""
    config = {"station": {"name": f"Bench {code}", "code": code}}
    ref = store.create_run("noise-check", "1", {"samples": samples}, config,
                           {"sensor": {"serial": "SIM-1"}}, "tester", station=f"Bench {code}")
    with store.sample_writer(ref, max_rows=batch) as writer:
        for i in range(samples):
            t = i * 0.05
            writer.add(Sample(100.0 + t, t, i, (0.0, 0.0, 9.80665 + i * 1e-9),
                              (20.0 + 1e-7 * i, -3.5, 45.25), 25.0, 0, 0.0, 90.0, 1e-4,
                              "rest"))
    store.add_event(ref, "step", "rest", {"samples": samples, "π": 3.14159})
    store.add_result(ref, a_result())
    store.add_measurement(ref, Measurement("noise m_x", 0.01, "µT", None, 0.05,
                                           Verdict("pass"), None))
    if end:
        store.finish_run(ref, "finished", "done", "pass", sealer=sealer)
    return ref.uid


def a_result() -> Any:
    """A calibration result as a solver hands it over (its K and b columns: mixed case)."""
    import numpy as np

    from bench.calibration.api import CalibrationResult
    from bench.calibration.observability import Observability

    obs = Observability(True, 12, 41.5, [], None)
    return CalibrationResult("lm", "full", np.eye(3) * 1.0001 + 1e-5, np.array([0.5, -0.1, 3.0]),
                             52.84, 53.83, {"field_error_rms_uT": 0.012,
                                            "dip_error_rms_deg": 0.003}, obs, 0.25, 120, 7,
                             np.array([3.0, 2.0, 1.5]), ["a note"])


def write_config(folder: Path, store: Path, code: str | None, url: str,
                 name: str | None = None) -> Path:
    path = folder / f"bench-{code or 'none'}.toml"
    station = f'name = "{name or f"Bench {code}"}"\n' + (f'code = "{code}"\n' if code else "")
    path.write_text(f'[station]\n{station}\n[store]\npath = "{store}"\n\n'
                    f'[lab]\nurl = "{url}"\ntimeout_s = 3\n', encoding="utf-8")
    return path


def lab_rows(conn: Any, table: str, store_uid: str) -> list[tuple[Any, ...]]:
    cols = column_list(mirror_columns()[table])
    return [tuple(r) for r in conn.execute(
        f"SELECT {cols} FROM {table} WHERE store_uid = %s ORDER BY id", (store_uid,))]


def journal_rows(path: Path, table: str) -> list[tuple[Any, ...]]:
    cols = ", ".join(c.name for c in mirror_columns()[table])
    conn = sqlite3.connect(path)
    try:
        return conn.execute(f"SELECT {cols} FROM {table} ORDER BY id").fetchall()
    finally:
        conn.close()


def assert_lab_equals_journal(conn: Any, journal: Path, store_uid: str) -> None:
    """Every mirrored table: the lab's rows of this store are the journal's, in id order,
    no row missing, none twice (rows of runs still running are not in the lab)."""
    status = [c.name for c in mirror_columns()["runs"]].index("status")
    running = {r[0] for r in journal_rows(journal, "runs") if r[status] == "running"}
    for table in mirror_columns():
        want = [r for r in journal_rows(journal, table)
                if not _of_running(table, r, running)]
        got = lab_rows(conn, table, store_uid)
        assert got == want, f"{table}: the lab copy differs from the journal"
    conn.rollback()


def _of_running(table: str, row: tuple[Any, ...], running: set[int]) -> bool:
    if table == "runs":
        return row[0] in running
    names = [c.name for c in mirror_columns()[table]]
    if "run_id" in names:
        return row[names.index("run_id")] in running
    return False
