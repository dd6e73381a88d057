"""docs/lab-roles.sql is the roles step that ``lab migrate`` applies (no server needed)."""

from __future__ import annotations

from pathlib import Path

from bench.lab.roles import roles_sql
from bench.lab.schema import MIRRORED


def test_the_documented_sql_is_the_migrations_step() -> None:
    doc = Path(__file__).parents[2] / "docs" / "lab-roles.sql"
    assert doc.read_text(encoding="utf-8") == roles_sql(MIRRORED), \
        "regenerate docs/lab-roles.sql from bench.lab.roles.roles_sql(MIRRORED)"
