"""Benches that issue certificates against a lab store (no tests here): one set of
lock-step runs (``approval_lab``'s) copied into each bench's journal under a store identity
of its own (a lock-step calibration costs seconds; the lab tells benches apart by their
store_uid), its configuration pointed at the lab, registered."""

from __future__ import annotations

import datetime as dt
import re
import sqlite3
import uuid
from pathlib import Path
from typing import Any

from bench.app import cli


def copy_journal(source: Path, target: Path) -> str:
    """``source``'s journal as ``target`` with a new store_uid (the append-only triggers of
    its identity dropped for the change and put back); the new uid."""
    src, dst = sqlite3.connect(source), sqlite3.connect(target)
    try:
        src.backup(dst)
        triggers = [sql for (sql,) in dst.execute(
            "SELECT sql FROM sqlite_master WHERE type = 'trigger' AND tbl_name = "
            "'store_identity'")]
        names = [n for (n,) in dst.execute("SELECT name FROM sqlite_master WHERE type = "
                                           "'trigger' AND tbl_name = 'store_identity'")]
        new = str(uuid.uuid4())
        with dst:
            for name in names:
                dst.execute(f"DROP TRIGGER {name}")
            dst.execute("UPDATE store_identity SET store_uid = ?", (new,))
            for sql in triggers:
                dst.execute(sql)
        return new
    finally:
        src.close()
        dst.close()


def bench_config(lab: dict[str, Any], folder: Path, code: str, url: str, *,
                 prefix: str = "TCL") -> Path:
    """The lab's configuration for bench ``code``: its own journal, the lab's URL."""
    folder.mkdir(parents=True, exist_ok=True)
    store = folder / f"{code}.sqlite"
    text = Path(lab["config"]).read_text(encoding="utf-8")
    text = re.sub(r'(?m)^path = ".*"$', f'path = "{store}"', text, count=1)
    text = text.replace('certificate_prefix = "TCL"', f'certificate_prefix = "{prefix}"')
    text += (f'[station]\nname = "Bench {code}"\ncode = "{code}"\n'
             f'[lab]\nurl = "{url}"\ntimeout_s = 3\n')
    path = folder / f"{code}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def join_bench(lab: dict[str, Any], folder: Path, code: str, url: str, **kw: Any) -> Path:
    """A bench with the lab's runs in a journal of its own, registered as ``code``."""
    config = bench_config(lab, folder, code, url, **kw)
    copy_journal(Path(lab["store"]), folder / f"{code}.sqlite")
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    return config


def issue_args(lab: dict[str, Any], config: Path, out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    return ["certificate", "issue", lab["runs"]["as_left"], "--customer", "Drillco Ltd",
            "--received", dt.date.today().isoformat(), "--config", str(config),
            "--out", str(out)]


def office_config(folder: Path, url: str) -> Path:
    """An office PC's configuration: only the lab's URL (its keys come with --keys)."""
    path = folder / "office.toml"
    path.write_text(f'[lab]\nurl = "{url}"\ntimeout_s = 3\n', encoding="utf-8")
    return path
