"""``magbench web``: the read-only web pages over the bench's store (or, ``--lab``, the lab
store).  Starlette and uvicorn (the ``web`` extra) load when the command runs."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
from pathlib import Path

from bench.app.arguments import PORT, Subparsers
from bench.errors import UserInputError

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def add_parsers(sub: Subparsers) -> None:
    """``magbench web``."""
    web = sub.add_parser("web", help="the lab's runs, certificates, approvals, nightly trends "
                                     "and benches on a read-only web page")
    web.add_argument("--config", type=Path, metavar="FILE")
    web.add_argument("--keys", type=Path, metavar="DIR",
                     help="the keys folder whose lab CA checks seals and signatures "
                          "(default: keys/ beside the store)")
    web.add_argument("--host", default="127.0.0.1",
                     help="the address to listen on (default 127.0.0.1; any other needs "
                          "--auth)")
    web.add_argument("--port", type=PORT, default=8080)
    web.add_argument("--auth", type=Path, metavar="FILE",
                     help="users and hashed passwords (HTTP basic auth; serve behind TLS)")
    web.add_argument("--tls-cert", type=Path, metavar="PEM",
                     help="serve HTTPS with this certificate (and --tls-key); or put a TLS "
                          "proxy in front")
    web.add_argument("--tls-key", type=Path, metavar="PEM", help="the certificate's key")
    web.add_argument("--nightly", type=Path, metavar="DIR",
                     help="the nightly's output folder: its last night's failures and kept "
                          "files on the nightly page")
    web.add_argument("--lab", action="store_true",
                     help="read the lab store ([lab] url) instead of this bench's journal")
    web.add_argument("--hash-password", metavar="NAME",
                     help="print NAME's line for the --auth file (the password from "
                          "MAGBENCH_WEB_PASSWORD or a prompt) and exit")
    web.set_defaults(func=cmd_web)


def check_host(host: str, auth: Path | None) -> None:
    """Refuse an address other than the loopback without ``--auth``."""
    try:
        loopback = host in LOOPBACK or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and auth is None:
        raise UserInputError(f"--host {host}: other machines could read the pages; give "
                             "--auth FILE (hashed passwords, README *Web*) to listen there")


def cmd_web(args: argparse.Namespace) -> int:
    if args.hash_password is not None:
        return _hash_password(args.hash_password)
    check_host(args.host, args.auth)
    if (args.tls_cert is None) != (args.tls_key is None):
        raise UserInputError("give --tls-cert and --tls-key together (or neither, behind a "
                             "TLS proxy)")
    for given in (args.tls_cert, args.tls_key):
        if given is not None and not given.is_file():
            raise UserInputError(f"{given}: no such file")
    from bench.app.web.auth import PasswordFile

    auth = PasswordFile(args.auth) if args.auth is not None else None
    source = open_source(args)
    try:
        import uvicorn

        from bench.app.web.app import create_app

        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="magbench web: %(message)s")
        app = create_app(source, auth)
        app.state.web.nightly_dir = args.nightly
        where = f"[{args.host}]" if ":" in args.host else args.host
        scheme = "https" if args.tls_cert else "http"
        print(f"magbench web: {source.label} on {scheme}://{where}:{args.port}/ (read only; "
              "Ctrl-C stops)", file=sys.stderr)
        uvicorn.run(app, host=args.host, port=args.port, access_log=False, log_level="warning",
                    ssl_certfile=args.tls_cert, ssl_keyfile=args.tls_key)
    finally:
        source.close()
    return 0


def open_source(args: argparse.Namespace):  # -> bench.app.web.source.Source
    """The store the pages read: the bench's journal, or (``--lab``) the lab store."""
    from bench.app.key_commands import keys_folder
    from bench.config import load_config
    from bench.integrity.keys import KeyStore

    config = load_config(args.config)
    folder = keys_folder(args, config)
    keys = KeyStore(folder) if folder.is_dir() else None
    if args.lab:
        from bench.app.web.lab_source import LabSource

        return LabSource.connect(config, keys)
    from bench.app.web.source import JournalSource

    return JournalSource(Path(config.store.path), keys)


def _hash_password(name: str) -> int:
    from bench.app.key_commands import read_passphrase
    from bench.app.web.auth import hash_password

    password = read_passphrase(None, "MAGBENCH_WEB_PASSWORD", f"Password for {name}: ",
                               confirm=True, option="--hash-password")
    print(hash_password(name, password))
    return 0
