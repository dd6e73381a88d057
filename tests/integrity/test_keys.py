"""The lab CA, the bench key and the approvers' keys (bench.integrity.keys,
bench.app.key_commands)."""

from __future__ import annotations

import argparse
import datetime as dt
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bench.app import key_commands
from bench.errors import UserInputError
from bench.integrity.keys import KeyStore, validate_name

NOW = dt.datetime(2026, 12, 16, 10, 0, tzinfo=dt.UTC)
CA_PW = "ca-secret-1"
BENCH_PW = "bench-secret-2"
LI_PW = "li-secret-3"


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.fixture
def keys(tmp_path: Path) -> KeyStore:
    ks = KeyStore(tmp_path / "keys")
    ks.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW, now=NOW)
    return ks


def test_init_creates_ca_and_bench_key_private(tmp_path: Path):
    ks = KeyStore(tmp_path / "keys")
    result = ks.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW, now=NOW)
    assert result.created_ca and result.created_bench
    assert _mode(ks.folder) == 0o700
    assert _mode(ks.approvers_dir) == 0o700
    for key in (ks.ca_key, ks.bench_key):
        assert _mode(key) == 0o600
    for cert in (ks.ca_cert, ks.bench_cert, ks.crl_path):
        assert cert.exists() and not _mode(cert) & 0o022
    ca = ks.ca_certificate()
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    usage = ca.extensions.get_extension_for_class(x509.KeyUsage).value
    assert usage.key_cert_sign and usage.crl_sign
    assert ca.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)[0].value == \
        "Magbench lab"
    assert not list(ks.folder.glob(".*.part"))


def test_init_is_idempotent(keys: KeyStore):
    ca_before = keys.ca_cert.read_bytes()
    bench_before = keys.bench_cert.read_bytes()
    result = keys.init_lab("another", "Other lab", "bench-2", now=NOW)
    assert not result.created_ca and not result.created_bench
    assert "kept the existing lab CA" in result.lines()[0]
    assert keys.ca_cert.read_bytes() == ca_before
    assert keys.bench_cert.read_bytes() == bench_before


def test_init_reissues_a_missing_bench_key_with_the_ca_passphrase(keys: KeyStore):
    ca_before = keys.ca_cert.read_bytes()
    keys.bench_key.unlink()
    keys.bench_cert.unlink()
    with pytest.raises(UserInputError, match="wrong passphrase"):
        keys.init_lab("wrong", "Magbench lab", "bench-1", BENCH_PW)
    assert not keys.bench_cert.exists() and not keys.bench_key.exists()
    result = keys.init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW)
    assert not result.created_ca and result.created_bench
    assert keys.ca_cert.read_bytes() == ca_before
    keys.verify(x509.load_pem_x509_certificate(keys.bench_cert.read_bytes()))


def test_bench_and_approver_certificates_verify_against_the_ca(keys: KeyStore):
    approver = keys.add_approver("Li Wei", "Technical manager", CA_PW, LI_PW, now=NOW)
    ca = keys.ca_certificate()
    for path in (keys.bench_cert, approver.cert):
        cert = x509.load_pem_x509_certificate(path.read_bytes())
        cert.verify_directly_issued_by(ca)  # signature and issuer
        assert cert.issuer == ca.subject
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        keys.verify(cert)
    cert = x509.load_pem_x509_certificate(approver.cert.read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "Li Wei"
    assert cert.subject.get_attributes_for_oid(NameOID.TITLE)[0].value == "Technical manager"
    assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.content_commitment
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.EMAIL_PROTECTION in eku
    assert x509.ObjectIdentifier("1.3.6.1.4.1.311.10.3.12") in eku
    assert _mode(keys.approver_key_path("Li Wei")) == 0o600


def test_a_certificate_from_another_ca_does_not_verify(keys: KeyStore, tmp_path: Path):
    other = KeyStore(tmp_path / "other")
    other.init_lab(CA_PW, "Other lab", "bench-9", now=NOW)
    with pytest.raises(UserInputError, match="not issued by the lab CA"):
        keys.verify(x509.load_pem_x509_certificate(other.bench_cert.read_bytes()))


def test_registering_an_approver_without_the_ca_passphrase_fails(keys: KeyStore):
    before = _files(keys.folder)
    with pytest.raises(UserInputError, match="the lab CA: wrong passphrase"):
        keys.add_approver("Li Wei", "Technical manager", "not-the-ca-passphrase", LI_PW)
    with pytest.raises(UserInputError, match="must not be empty"):
        keys.add_approver("Li Wei", "Technical manager", "", LI_PW)
    assert _files(keys.folder) == before
    assert keys.approvers() == []


def test_the_bench_passphrase_is_not_the_ca_passphrase(keys: KeyStore):
    with pytest.raises(UserInputError, match="wrong passphrase"):
        keys.add_approver("Li Wei", "Technical manager", BENCH_PW, LI_PW)


def test_a_duplicate_approver_is_refused(keys: KeyStore):
    keys.add_approver("Li Wei", "Technical manager", CA_PW, LI_PW)
    cert_before = keys.approver_cert_path("Li Wei").read_bytes()
    for name in ("Li Wei", "li wei"):
        with pytest.raises(UserInputError, match="exists"):
            keys.add_approver(name, "Quality manager", CA_PW, "x-secret")
    assert keys.approver_cert_path("Li Wei").read_bytes() == cert_before
    assert [a.name for a in keys.approvers()] == ["Li Wei"]


@pytest.mark.parametrize("name", ["", "   ", "../evil", "a/b", "a\\b", ".hidden", "tab\there",
                                  "x" * 65, "bad:name"])
def test_bad_names_are_refused(keys: KeyStore, name: str):
    with pytest.raises(UserInputError):
        keys.add_approver(name, "Technical manager", CA_PW, LI_PW)
    assert keys.approvers() == []


def test_validate_name_keeps_a_normal_name():
    assert validate_name("  Zhāng Wěi  ", "name") == "Zhāng Wěi"


def test_revoke_puts_the_serial_on_a_crl_signed_by_the_ca(keys: KeyStore):
    li = keys.add_approver("Li Wei", "Technical manager", CA_PW, LI_PW, now=NOW)
    keys.add_approver("Wang Fang", "Quality manager", CA_PW, "wang-secret", now=NOW)
    with pytest.raises(UserInputError, match="wrong passphrase"):
        keys.revoke("Li Wei", "wrong")
    revoked = keys.revoke("Li Wei", CA_PW, now=NOW + dt.timedelta(days=1))
    assert revoked.revoked and revoked.serial == li.serial
    crl = x509.load_pem_x509_crl(keys.crl_path.read_bytes())
    ca = keys.ca_certificate()
    assert crl.issuer == ca.subject and crl.is_signature_valid(ca.public_key())
    entry = crl.get_revoked_certificate_by_serial_number(li.serial)
    assert entry is not None
    assert entry.extensions.get_extension_for_class(x509.CRLReason).value.reason == \
        x509.ReasonFlags.cessation_of_operation
    assert crl.extensions.get_extension_for_class(x509.CRLNumber).value.crl_number == 2
    listed = {a.name: a for a in keys.approvers()}
    assert listed["Li Wei"].revoked and not listed["Wang Fang"].revoked
    assert not keys.approver_key_path("Li Wei").exists()  # the key is gone
    old = x509.load_pem_x509_certificate(revoked.cert.read_bytes())
    with pytest.raises(UserInputError, match="revoked"):
        keys.verify(old)
    # rotation: the same person gets a new key and certificate under the same name
    new = keys.add_approver("Li Wei", "Technical manager", CA_PW, "li-new-secret")
    assert new.serial != li.serial and not new.revoked
    keys.verify(x509.load_pem_x509_certificate(new.cert.read_bytes()))


def test_rotate_bench_revokes_the_old_certificate(keys: KeyStore):
    old = x509.load_pem_x509_certificate(keys.bench_cert.read_bytes())
    with pytest.raises(UserInputError, match="wrong passphrase"):
        keys.rotate_bench("wrong", "new-bench-secret")
    assert keys.bench_cert.read_bytes() == old.public_bytes(serialization.Encoding.PEM)
    kept = keys.rotate_bench(CA_PW, "new-bench-secret", now=NOW + dt.timedelta(days=1))
    new = x509.load_pem_x509_certificate(keys.bench_cert.read_bytes())
    assert new.serial_number != old.serial_number
    assert new.subject == old.subject
    keys.verify(new)
    with pytest.raises(UserInputError, match="revoked"):
        keys.verify(x509.load_pem_x509_certificate(kept.read_bytes()))
    serialization.load_pem_private_key(keys.bench_key.read_bytes(), b"new-bench-secret")
    assert _mode(keys.bench_key) == 0o600


def test_a_forged_crl_is_refused(keys: KeyStore, tmp_path: Path):
    other = KeyStore(tmp_path / "other")
    other.init_lab(CA_PW, "Magbench lab", "bench-1", now=NOW)
    keys.crl_path.write_bytes(other.crl_path.read_bytes())
    with pytest.raises(UserInputError, match="not signed by the lab CA"):
        keys.approvers()


def test_private_keys_need_their_passphrase(keys: KeyStore):
    keys.add_approver("Li Wei", "Technical manager", CA_PW, LI_PW)
    for path, passphrase in ((keys.ca_key, CA_PW), (keys.bench_key, BENCH_PW),
                             (keys.approver_key_path("Li Wei"), LI_PW)):
        data = path.read_bytes()
        assert b"ENCRYPTED PRIVATE KEY" in data
        with pytest.raises(TypeError):
            serialization.load_pem_private_key(data, None)
        with pytest.raises(ValueError):
            serialization.load_pem_private_key(data, b"wrong")
        serialization.load_pem_private_key(data, passphrase.encode())


def test_a_real_ca_without_its_key_here_is_explained(keys: KeyStore):
    keys.ca_key.unlink()
    with pytest.raises(UserInputError, match="real CA"):
        keys.add_approver("Li Wei", "Technical manager", CA_PW, LI_PW)


def test_no_ca_yet_is_explained(tmp_path: Path):
    with pytest.raises(UserInputError, match="keys init"):
        KeyStore(tmp_path / "keys").add_approver("Li Wei", "TM", CA_PW, LI_PW)


# -- the commands, in process (not yet on the CLI) ----------------------------------------


def _ns(**kw) -> argparse.Namespace:
    base = {"keys": None, "config": None, "passphrase_file": None, "ca_passphrase_file": None}
    return argparse.Namespace(**{**base, **kw})


@pytest.fixture
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.delenv(key_commands.CA_ENV, raising=False)
    monkeypatch.delenv(key_commands.KEY_ENV, raising=False)
    monkeypatch.setattr("sys.stdin.isatty", lambda: False, raising=False)
    return monkeypatch


def test_cli_init_add_list_revoke(tmp_path: Path, env, capsys):
    folder = tmp_path / "keys"
    env.setenv(key_commands.CA_ENV, CA_PW)
    env.setenv(key_commands.KEY_ENV, BENCH_PW)
    assert key_commands.cmd_keys_init(_ns(keys=folder)) == 0
    assert "created the lab CA" in capsys.readouterr().out
    assert key_commands.cmd_keys_init(_ns(keys=folder)) == 0
    assert "kept the existing lab CA" in capsys.readouterr().out
    env.setenv(key_commands.KEY_ENV, LI_PW)
    assert key_commands.cmd_approvers_add(_ns(keys=folder, name="Li Wei",
                                              role="Technical manager")) == 0
    assert "approver Li Wei (Technical manager)" in capsys.readouterr().out
    assert key_commands.cmd_approvers_list(_ns(keys=folder, json=False)) == 0
    assert "Li Wei\tTechnical manager" in capsys.readouterr().out
    assert key_commands.cmd_approvers_revoke(_ns(keys=folder, name="Li Wei",
                                                 reason="left")) == 0
    assert "revoked approver Li Wei" in capsys.readouterr().out
    assert key_commands.cmd_approvers_list(_ns(keys=folder, json=True)) == 0
    assert '"revoked": true' in capsys.readouterr().out


def test_cli_approvers_add_without_the_ca_passphrase_fails(tmp_path: Path, env):
    folder = tmp_path / "keys"
    KeyStore(folder).init_lab(CA_PW, "Magbench lab", "bench-1", BENCH_PW)
    before = _files(folder)
    env.setenv(key_commands.KEY_ENV, LI_PW)  # the approver's own, but not the CA's
    with pytest.raises(UserInputError, match="MAGBENCH_CA_PASSPHRASE"):
        key_commands.cmd_approvers_add(_ns(keys=folder, name="Li Wei", role="TM"))
    wrong = tmp_path / "wrong.txt"
    wrong.write_text("not-it\n")
    with pytest.raises(UserInputError, match="wrong passphrase"):
        key_commands.cmd_approvers_add(_ns(keys=folder, name="Li Wei", role="TM",
                                           ca_passphrase_file=wrong))
    assert _files(folder) == before


def test_cli_passphrase_files(tmp_path: Path, env):
    folder = tmp_path / "keys"
    ca_file, key_file = tmp_path / "ca.txt", tmp_path / "key.txt"
    ca_file.write_text(CA_PW + "\n")
    key_file.write_text(BENCH_PW + "\n")
    assert key_commands.cmd_keys_init(_ns(keys=folder, ca_passphrase_file=ca_file,
                                          passphrase_file=key_file)) == 0
    serialization.load_pem_private_key((folder / "ca.key.pem").read_bytes(), CA_PW.encode())
    serialization.load_pem_private_key((folder / "bench.key.pem").read_bytes(),
                                       BENCH_PW.encode())
    with pytest.raises(UserInputError, match="no such file"):
        key_commands.read_passphrase(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(UserInputError, match="empty"):
        key_commands.read_passphrase(tmp_path / "empty.txt")


def test_keys_folder_defaults_beside_the_store(tmp_path: Path):
    config = tmp_path / "bench.toml"
    config.write_text(f'[store]\npath = "{tmp_path / "data" / "magbench.sqlite"}"\n')
    assert key_commands.keys_folder(_ns(config=config)) == tmp_path / "data" / "keys"
    assert key_commands.keys_folder(_ns(keys=tmp_path / "k")) == tmp_path / "k"


def test_add_parsers_parses_the_commands(tmp_path: Path):
    parser = argparse.ArgumentParser()
    key_commands.add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["approvers", "add", "Li Wei", "--role", "TM",
                              "--keys", str(tmp_path), "--ca-passphrase-file", "ca.txt"])
    assert args.func is key_commands.cmd_approvers_add
    assert (args.name, args.role, args.ca_passphrase_file) == ("Li Wei", "TM", Path("ca.txt"))
    assert parser.parse_args(["keys", "init"]).func is key_commands.cmd_keys_init
    assert parser.parse_args(["keys", "rotate-bench"]).func is \
        key_commands.cmd_keys_rotate_bench
    assert parser.parse_args(["approvers", "list"]).func is key_commands.cmd_approvers_list
    args = parser.parse_args(["approvers", "revoke", "Li Wei", "--reason", "superseded"])
    assert (args.func, args.reason) == (key_commands.cmd_approvers_revoke, "superseded")
