"""``magbench report RUN``: one run as a self-contained HTML file.

The file is written under a temporary name in the same folder and renamed into place, so
a reader (a mail client, a browser refreshing it) never sees half a report and a failure
leaves nothing behind; an existing file is replaced only with ``--force``, because a
report that was sent or archived must not change under its reader's feet.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import secrets
from pathlib import Path

from bench.app import arguments as a
from bench.app.store_commands import _store
from bench.errors import UserInputError


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench report``."""
    report = sub.add_parser("report", help="one run as a self-contained HTML report")
    report.add_argument("run", metavar="RUN", help="run id or uid (R-YYYYMMDD-NNNN)")
    report.add_argument("--out", type=Path, metavar="FILE",
                        help="where to write it (default ./RUN.html, RUN the run's uid)")
    report.add_argument("--force", action="store_true", help="overwrite an existing --out")
    report.add_argument("--config", type=Path, metavar="FILE")
    report.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from reports.html_report import render_run_report

    with _store(args.config) as store:
        run = store.get_run(args.run)  # a bad id or uid: UserInputError, one line
        out = Path(args.out) if args.out is not None else Path(f"{run.uid}.html")
        _check_target(out, args.force)
        text = render_run_report(store, run)
    write_text_atomic(out, text, overwrite=args.force)
    print(out)
    return 0


def _check_target(out: Path, force: bool) -> None:
    """Refuse, before any work, a folder, a missing folder, or (without ``--force``) an
    existing file."""
    if out.is_dir():
        raise UserInputError(f"--out {out} is a folder; give a file name, e.g. "
                             f"{out / 'report.html'}")
    if not out.parent.is_dir():
        raise UserInputError(f"--out {out}: folder {out.parent} does not exist; create it "
                             "or choose another path")
    if out.exists() and not force:
        raise UserInputError(f"{out} exists; use --force to overwrite it, or --out FILE to "
                             "write another")


def write_text_atomic(path: Path, text: str, overwrite: bool) -> None:
    """``text`` to ``path`` via a temporary file in the same folder, then renamed (with
    ``overwrite``) or linked (without: a file that appeared meanwhile is kept); on any
    failure the temporary file is removed and ``path`` is left as it was.  The file gets
    the permissions the umask gives, like any file the user writes."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            _link_or_move(tmp, path)
    except FileExistsError:
        raise UserInputError(f"{path} exists; use --force to overwrite it") from None
    except OSError as exc:
        raise UserInputError(f"{path}: cannot write the report ({exc.strerror or exc}); "
                             "check the folder's space and permissions") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def _link_or_move(tmp: Path, path: Path) -> None:
    """Put ``tmp`` at ``path`` without replacing a file there: a hard link refuses
    atomically; where the file system has none (FAT, some shares), check, then rename."""
    try:
        os.link(tmp, path)  # FileExistsError if a file appeared since the check
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        if path.exists():
            raise FileExistsError(str(path)) from None
        os.replace(tmp, path)
