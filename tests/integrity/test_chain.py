"""Sealed runs (bench.integrity.chain): every record of a run is chained as it is committed, the
bench
key seals the head at the end, and a forger with an SQLite client (triggers dropped) is
caught, whether or not they recompute the chain; an interrupted run is unsealed, not
tampered."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from helpers.chain_tamper import recompute_chain, tamper
from helpers.store_content import made_result, new_run, rows_of, write

from bench.integrity.chain import (
    ChainStatus,
    content_digest,
    seal_message,
)
from bench.integrity.keys import KeySigner, KeyStore
from bench.integrity.verification import verify_run
from bench.outcomes import Measurement
from bench.store import RunRef, Store

REPO = Path(__file__).resolve().parents[2]
CA_PW, BENCH_PW = "ca-secret", "bench-secret"


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyStore:
    ks = KeyStore(tmp_path_factory.mktemp("lab") / "keys")
    ks.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW)
    return ks


@pytest.fixture
def path(tmp_path: Path) -> Path:
    return tmp_path / "store.sqlite"


@pytest.fixture
def store(path: Path) -> Iterator[Store]:
    with Store.open(path, actor="tester") as s:
        yield s


def sealed_run(store: Store, keys: KeyStore) -> RunRef:
    """A run with every kind of record, sealed by the bench key."""
    from sim_drivers.datasets import full_attitude

    ref = new_run(store)
    write(store, ref, rows_of(full_attitude(n=60).samples))
    store.add_event(ref, "step", "rotate", {"attempt": 1})
    store.add_result(ref, made_result())
    store.add_measurement(ref, Measurement("heading error", 0.12, "deg", -0.5, 0.5, "pass",
                                           "st 1"))
    store.finish_run(ref, "finished", "completed", "pass", keys.bench_signer(BENCH_PW))
    return ref


def check(path: Path, run: RunRef, keys: KeyStore | None) -> ChainStatus:
    with Store.open(path) as store:
        return verify_run(store, run.id, None if keys is None else keys.trust_at)


def test_every_commit_adds_one_record_and_the_end_seals_the_head(store: Store,
                                                                 keys: KeyStore) -> None:
    ref = sealed_run(store, keys)
    records = store.chain_records(ref)
    # start, one sample batch, the event, the result, the measurement, the end
    assert [list(r.covers) for r in records] == [
        ["runs", "audit"], ["samples"], ["events"], ["results", "audit"], ["measurements"],
        ["runs.end", "audit"]]
    assert [r.n for r in records] == list(range(1, 7))
    seal = store.seal(ref)
    assert seal is not None and (seal.n, seal.head, seal.signer) == (6, records[-1].digest,
                                                                      "bench-1")
    status = verify_run(store, ref, keys.trust_at)
    assert status.ok and status.describe() == "chain intact, sealed by bench-1"
    assert (status.records, status.verified) == (6, 6)
    # without the lab CA the signature is still checked, and the output says what was not
    assert verify_run(store, ref).describe() == (
        "chain intact, sealed by bench-1 (its certificate not checked: no lab CA "
        "certificate given)")


def test_the_digest_is_of_the_stored_rows(store: Store, keys: KeyStore) -> None:
    ref = sealed_run(store, keys)
    samples = next(r for r in store.chain_records(ref) if "samples" in r.covers)
    first, last = samples.covers["samples"]
    assert last - first + 1 == 60 == store.get_run(ref).sample_count
    assert store.chained_content(ref, samples.covers) == samples.content_sha256
    assert content_digest([]) != samples.content_sha256


@pytest.mark.parametrize("what, statement, at", [
    ("a sample's reading", "UPDATE samples SET mx = mx + 0.1 WHERE id = 7", 2),
    ("a deleted sample", "DELETE FROM samples WHERE id = 30", 2),
    ("an added sample", "INSERT INTO samples (run_id, seq, t_host_s, t_device_s, gx, gy, gz,"
                        " mx, my, mz) SELECT run_id, 999, t_host_s, t_device_s, gx, gy, gz, "
                        "mx, my, mz FROM samples WHERE id = 3", 7),
    ("the result's K", "UPDATE results SET K = '[[1,0,0],[0,1,0],[0,0,1]]'", 4),
    ("the rms figure", "UPDATE results SET metrics = json_set(metrics, "
                       "'$.field_error_rms_uT', 0.001)", 4),
    ("a verification value", "UPDATE measurements SET value = value + 0.1", 5),
    ("the operator", "UPDATE runs SET operator = 'someone else'", 1),
    ("the start date", "UPDATE runs SET started_at = '2026-01-01T00:00:00+00:00'", 1),
    ("the verdict", "UPDATE runs SET verdict = 'fail'", 6),
    ("an audit row", "DELETE FROM audit WHERE action = 'result.add'", 4),
    ("an event", "DELETE FROM events", 3),
])
def test_an_edit_after_dropping_the_triggers_is_tampered_at_its_record(
        store: Store, path: Path, keys: KeyStore, what: str, statement: str, at: int) -> None:
    ref = sealed_run(store, keys)
    tamper(path, statement)
    status = check(path, ref, keys)
    assert status.state == "tampered" and not status.ok, what
    assert status.describe().startswith(f"TAMPERED at record {at}: "), status.describe()


def test_a_chain_recomputed_after_an_edit_does_not_match_the_seal(
        store: Store, path: Path, keys: KeyStore) -> None:
    ref = sealed_run(store, keys)
    tamper(path, "UPDATE samples SET mx = mx + 0.1 WHERE id = 7")
    recompute_chain(path, ref.id)
    status = check(path, ref, keys)
    assert status.state == "tampered"
    assert "recomputed after a change" in status.describe()


def test_a_seal_re_signed_with_a_key_the_lab_ca_did_not_issue_is_not_trusted(
        store: Store, path: Path, keys: KeyStore, tmp_path: Path) -> None:
    ref = sealed_run(store, keys)
    tamper(path, "UPDATE samples SET mx = mx + 0.1 WHERE id = 7")
    recompute_chain(path, ref.id)
    forger = KeyStore(tmp_path / "forged")  # a CA of their own, a bench of the same name
    forger.init_lab("x" * 8, "Magbench lab", "bench-1")
    signer = forger.bench_signer("x" * 8)
    with Store.open(path) as s:
        head = s.chain_records(ref)[-1]
        signature = signer.sign(seal_message(ref.uid, head.n, head.digest))
    tamper(path, f"UPDATE seals SET head = '{head.digest}', signature = x'{signature.hex()}', "
                 f"certificate = '{signer.certificate_pem}'")
    status = check(path, ref, keys)
    assert status.state == "untrusted" and not status.ok
    assert "not issued by the lab CA" in status.describe()
    assert check(path, ref, None).state == "sealed"  # only the lab CA tells them apart


def test_a_deleted_seal_leaves_an_unsealed_run_that_cannot_pass(
        store: Store, path: Path, keys: KeyStore) -> None:
    ref = sealed_run(store, keys)
    tamper(path, "DELETE FROM seals")
    status = check(path, ref, keys)
    assert status.state == "unsealed" and not status.ok


def test_a_revoked_bench_key_still_verifies_what_it_sealed_before(
        store: Store, tmp_path: Path) -> None:
    ks = KeyStore(tmp_path / "keys")
    ks.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW)
    ref = sealed_run(store, ks)
    later = dt.datetime.now(dt.UTC) + dt.timedelta(minutes=5)
    ks.rotate_bench(CA_PW, BENCH_PW, now=later)
    assert verify_run(store, ref, ks.trust_at).ok


def test_a_seal_by_a_compromised_key_is_not_trusted(store: Store, tmp_path: Path) -> None:
    ks = KeyStore(tmp_path / "keys")
    ks.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW)
    ref = sealed_run(store, ks)
    ks.rotate_bench(CA_PW, BENCH_PW, reason="key-compromise",
                    now=dt.datetime.now(dt.UTC) + dt.timedelta(minutes=5))
    status = verify_run(store, ref, ks.trust_at)
    assert status.state == "untrusted" and "key_compromise" in status.describe()


def test_a_run_without_a_bench_key_is_unsealed_not_tampered(store: Store) -> None:
    ref = new_run(store)
    store.add_event(ref, "step", "rotate")
    store.finish_run(ref, "finished", "completed")
    status = verify_run(store, ref)
    assert status.describe() == ("unsealed (not sealed: no bench key), chain verified up to "
                                 "record 3")


def test_a_seal_signs_this_run_and_head_only() -> None:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "b")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(1).not_valid_before(now)
            .not_valid_after(now + dt.timedelta(days=1)).sign(key, hashes.SHA256()))
    signer = KeySigner("b", cert, key)
    sig = signer.sign(seal_message("R-1", 3, "ab" * 32))
    key.public_key().verify(sig, seal_message("R-1", 3, "ab" * 32), ec.ECDSA(hashes.SHA256()))
    assert seal_message("R-1", 3, "ab" * 32) != seal_message("R-2", 3, "ab" * 32)


# --- kill -9 ------------------------------------------------------------------------------
CHILD = """
import sys, time
from bench.ports import Sample
from bench.store import Store
store = Store.open(sys.argv[1])
run = store.create_run("kill-test", "1", {}, {}, {}, "ci")
writer = store.sample_writer(run, max_delay_s=0.05)
print(run.id, flush=True)
i = 0
while True:
    writer.add(Sample(time.time(), 0.01 * i, i, (0.0, 0.0, 9.8), (40.0, 0.0, 30.0 + i * 1e-3),
                      segment="rev 1"))
    if i % 50 == 0:
        store.add_event(run, "step", f"step {i}")
    i += 1
    time.sleep(0.002)
"""


@pytest.mark.subprocess
def test_kill_9_mid_run_is_unsealed_interrupted_with_its_chain_verified(path: Path) -> None:
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=REPO,
                             stdout=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        run_id = int(child.stdout.readline())
        with Store.open(path) as watcher:
            deadline = time.monotonic() + 60
            while len(watcher.chain_records(run_id)) < 20 and time.monotonic() < deadline:
                time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
        child.stdout.close()
    with Store.open(path) as store:
        store.mark_interrupted()
        committed = len(store.chain_records(run_id))
        assert committed >= 20
        status = verify_run(store, run_id)
    assert status.state == "unsealed"
    assert status.describe() == (f"unsealed (interrupted), chain verified up to record "
                                 f"{committed}")


def test_a_blob_or_an_infinity_cannot_pass_for_text() -> None:
    assert content_digest([("events", (1, "ab"))]) != content_digest([("events", (1, b"\xab"))])
    assert content_digest([("events", (1, "inf"))]) != content_digest(
        [("events", (1, float("inf")))])
    assert content_digest([("events", (1, float("inf")))]) != content_digest(
        [("events", (1, float("-inf")))])


def test_a_long_run_of_many_commits_verifies(store: Store) -> None:
    """More records than SQLite's expression depth (1000): the check of which rows are in
    the chain once built one SQL expression over every record, and failed."""
    from sim_drivers.datasets import full_attitude

    ref = new_run(store)
    for r in rows_of(full_attitude(n=1200).samples):  # one commit per sample
        write(store, ref, [r])
    store.finish_run(ref, "finished", "completed")
    status = verify_run(store, ref)
    assert (status.state, status.records, status.verified) == ("unsealed", 1202, 1202)
