"""HTTP basic auth against a file of hashed passwords (``magbench web --auth FILE``).

A line of the file is ``NAME:scrypt$N$r$p$SALT$HASH`` (salt and hash base64); ``#`` starts a
comment.  ``magbench web --hash-password NAME`` prints such a line.  Basic auth sends the
password with every request, so it belongs behind TLS (README, *Web*); a verified header is
remembered by its SHA-256 so a page view does not pay scrypt's deliberate cost each time."""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import os
import re
import threading
from pathlib import Path

from bench.errors import UserInputError

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
_LINE = re.compile(r"^([^:\s]+):scrypt\$(\d+)\$(\d+)\$(\d+)\$([A-Za-z0-9+/=]+)\$([A-Za-z0-9+/=]+)$")


def hash_password(name: str, password: str, salt: bytes | None = None) -> str:
    """The file's line for ``name`` with ``password``."""
    if not name or ":" in name or any(c.isspace() for c in name):
        raise UserInputError(f"user name {name!r}: give a name without ':' or spaces")
    salt = salt or os.urandom(16)
    digest = _scrypt(password, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P)
    return (f"{name}:scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}$"
            f"{base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}")


def _scrypt(password: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, dklen=32,
                          maxmem=256 * 1024 * 1024)


class PasswordFile:
    """The users of ``--auth FILE``; ``check(header)`` is the Authorization header's test."""

    def __init__(self, path: Path) -> None:
        try:
            text = path.read_text()
        except OSError as exc:
            raise UserInputError(f"--auth {path}: cannot read it "
                                 f"({exc.strerror or exc})") from None
        self.users: dict[str, tuple[int, int, int, bytes, bytes]] = {}
        for number, line in enumerate(text.splitlines(), start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            m = _LINE.match(line)
            if m is None:
                raise UserInputError(f"--auth {path}, line {number}: not NAME:scrypt$N$r$p$"
                                     "SALT$HASH; make lines with `magbench web "
                                     "--hash-password NAME`")
            self.users[m[1]] = (int(m[2]), int(m[3]), int(m[4]), base64.b64decode(m[5]),
                                base64.b64decode(m[6]))
        if not self.users:
            raise UserInputError(f"--auth {path}: no users in it; add one with `magbench web "
                                 "--hash-password NAME >> FILE`")
        self._verified: set[bytes] = set()
        self._lock = threading.Lock()

    def check(self, header: str | None) -> str | None:
        """The user a ``Basic`` Authorization header proves, or None."""
        if not header or not header.startswith("Basic "):
            return None
        key = hashlib.sha256(header.encode()).digest()
        try:
            name, _, password = base64.b64decode(header[6:], validate=True).decode().partition(":")
        except (binascii.Error, UnicodeDecodeError):
            return None
        with self._lock:
            if key in self._verified:
                return name
        entry = self.users.get(name)
        if entry is None:
            return None
        n, r, p, salt, digest = entry
        if not hmac.compare_digest(_scrypt(password, salt, n, r, p), digest):
            return None
        with self._lock:
            self._verified.add(key)
        return name
