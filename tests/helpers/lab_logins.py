"""Lab logins for the role tests (no tests here): ``magbench lab add-…`` through the CLI,
the login's URL on the test server's socket (trust authentication there: the password
file is checked by the TLS tests, where the server asks for it), and each login dropped
after its test (roles are shared by every database of the server)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bench.app import cli
from bench.lab.roles import login_name
from helpers.postgres import ADMIN


def as_login(url: str, login: str) -> str:
    """The admin's URL ``url`` for ``login`` instead."""
    return url.replace(f"//{ADMIN}@", f"//{login}@", 1)


@contextlib.contextmanager
def logins(pg: Any, url: str, folder: Path) -> Iterator[Any]:
    """``add(kind, name)`` creates a login by the CLI (its password file in ``folder``)
    and returns its URL; every login made is dropped at the end."""
    import psycopg

    made: list[str] = []

    def add(kind: str, name: str) -> str:
        login = login_name(kind, name)
        assert cli.main(["lab", f"add-{kind}", name, "--url", url, "--password-file",
                         str(folder / f"{login}.pgpass")]) == 0
        made.append(login)
        return as_login(url, login)

    try:
        yield add
    finally:
        with psycopg.connect(pg.url(), autocommit=True) as conn:
            for login in made:
                conn.execute(f"DROP ROLE IF EXISTS {login}")
