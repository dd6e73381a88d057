"""The lab store's URL: where it comes from, and a password in it refused in one line
(no server needed)."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import quote

import pytest
from helpers.lab_bench import a_ca_file

from bench.app import cli
from bench.config import config_from_dict
from bench.errors import UserInputError
from bench.lab.connection import lab_url, with_tls
from bench.lab.reader import lab_uid, split_run_key


def test_the_url_comes_from_the_option_then_the_environment_then_the_config(
        monkeypatch, tmp_path) -> None:
    ca = a_ca_file(tmp_path)
    tls = f"?sslmode=verify-full&sslrootcert={quote(str(ca), safe='')}"
    config = config_from_dict({"lab": {"url": "postgresql://b2@lab/magbench",
                                       "ca_file": str(ca)}})
    monkeypatch.delenv("MAGBENCH_LAB_URL", raising=False)
    assert lab_url(config) == "postgresql://b2@lab/magbench" + tls
    monkeypatch.setenv("MAGBENCH_LAB_URL", "postgresql://env@lab/magbench")
    assert lab_url(config) == "postgresql://env@lab/magbench" + tls
    assert lab_url(config, "postgresql://given@lab/x") == "postgresql://given@lab/x" + tls


@pytest.mark.parametrize("url", ["postgresql://b2@/magbench",
                                 "postgresql://b2@/magbench?host=/run/postgresql",
                                 "postgresql:///magbench?host=%2Ftmp&sslmode=disable"])
def test_the_local_socket_needs_no_tls(url, monkeypatch) -> None:
    monkeypatch.delenv("PGHOST", raising=False)
    monkeypatch.delenv("PGHOSTADDR", raising=False)
    assert with_tls(url, None) == url


@pytest.mark.parametrize("url, ca, message", [
    ("postgresql://b2@lab/magbench", None, "set [lab] ca_file"),
    ("postgresql://b2@/magbench?host=lab,/tmp", None, "set [lab] ca_file"),
    ("postgresql://b2@/magbench?hostaddr=10.0.0.5", None, "set [lab] ca_file"),
    ("postgresql://b2@lab/magbench?sslmode=verify-ca", "ca", "sslmode=verify-ca is refused"),
    ("postgresql://b2@lab/magbench", "/nonexistent/ca.pem", "no such file")])
def test_the_network_takes_verify_full_against_an_existing_ca_file(url, ca, message,
                                                                   tmp_path) -> None:
    ca_file = str(a_ca_file(tmp_path)) if ca == "ca" else ca
    with pytest.raises(UserInputError, match=re.escape(message)):
        with_tls(url, ca_file)


def test_pghost_in_the_environment_counts_as_the_network(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("PGHOST", "lab-db")
    with pytest.raises(UserInputError, match="set \\[lab\\] ca_file"):
        with_tls("postgresql://b2@/magbench", None)


@pytest.mark.parametrize("url", ["postgresql://b2:secret@lab/magbench",
                                 "postgresql://b2@lab/magbench?password=secret"])
def test_a_url_with_a_password_is_refused_from_anywhere(url, monkeypatch, tmp_path: Path,
                                                        capsys) -> None:
    monkeypatch.setenv("MAGBENCH_LAB_URL", url)
    with pytest.raises(UserInputError, match=r"^MAGBENCH_LAB_URL: holds a password"):
        lab_url(config_from_dict({}))
    monkeypatch.delenv("MAGBENCH_LAB_URL")
    config = tmp_path / "bench.toml"
    config.write_text(f'[lab]\nurl = "{url}"\n', encoding="utf-8")
    assert cli.main(["sync", "--once", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[lab] url: holds a password" in err
    assert "secret" not in err  # the password is not echoed
    assert cli.main(["lab", "migrate", "--url", url]) == 2
    assert "--url: holds a password" in capsys.readouterr().err


def test_no_lab_configured_and_no_station_code_are_one_line_each(tmp_path, capsys,
                                                                 monkeypatch) -> None:
    monkeypatch.delenv("MAGBENCH_LAB_URL", raising=False)
    config = tmp_path / "bench.toml"
    config.write_text(f'[store]\npath = "{tmp_path / "s.sqlite"}"\n', encoding="utf-8")
    assert cli.main(["runs", "--station", "all", "--config", str(config)]) == 2
    assert "no lab store configured" in capsys.readouterr().err
    assert cli.main(["lab", "register", "--config", str(config)]) == 2
    assert "[station] code is not set" in capsys.readouterr().err


def test_lab_uids_and_run_keys() -> None:
    assert lab_uid("B2", "R-20261222-B2-0001") == "R-20261222-B2-0001"
    assert lab_uid("B2", "R-20261220-0003") == "B2:R-20261220-0003"
    assert split_run_key("b2:r-20261220-0003") == ("B2", "R-20261220-0003")
    assert split_run_key("R-20261222-B2-0001") == ("B2", "R-20261222-B2-0001")
    assert split_run_key("R-20261222-0001") == (None, "R-20261222-0001")
    assert split_run_key("17") == (None, "17")
