"""``magbench keys init`` and ``magbench approvers add|list|revoke``: the lab CA, the bench key
and the approvers' keys (``bench.integrity.keys``; the layout and the procedures are in
docs/keys.md).

Two secrets are never the same one: the lab CA's passphrase (``--ca-passphrase-file`` or
``MAGBENCH_CA_PASSPHRASE``) and the passphrase of the key being created, the bench's or an
approver's (``--passphrase-file`` or ``MAGBENCH_KEY_PASSPHRASE``).  Without either, a
terminal prompts for it; without a terminal it is a one-line error.
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys
from pathlib import Path

from bench.app.arguments import Subparsers
from bench.config import BenchConfig, load_config
from bench.errors import UserInputError
from bench.integrity.chain import Trust
from bench.integrity.keys import REVOCATION_REASONS, InitResult, KeySigner, KeyStore

KEY_ENV = "MAGBENCH_KEY_PASSPHRASE"
CA_ENV = "MAGBENCH_CA_PASSPHRASE"


def read_passphrase(file: Path | None, env: str = KEY_ENV, prompt: str = "Passphrase: ",
                    *, confirm: bool = False, option: str = "--passphrase-file") -> str:
    """A passphrase from ``file`` (its first line), else the ``env`` variable, else a
    prompt on the terminal (twice when ``confirm``: a new key's passphrase)."""
    if file is not None:
        try:
            text = Path(file).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise UserInputError(f"{option} {file}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise UserInputError(f"{option} {file}: cannot read it ({exc})") from None
        lines = text.splitlines()
        passphrase = lines[0] if lines else ""
        if not passphrase:
            raise UserInputError(f"{option} {file}: its first line is empty")
        return passphrase
    passphrase = os.environ.get(env)
    if passphrase:
        return passphrase
    if not (sys.stdin.isatty() and sys.stderr.isatty()):
        raise UserInputError(f"no passphrase: give {option} FILE or set {env} "
                             "(there is no terminal to ask on)")
    passphrase = getpass.getpass(prompt)
    if not passphrase:
        raise UserInputError("the passphrase must not be empty")
    if confirm and getpass.getpass("Again: ") != passphrase:
        raise UserInputError("the two passphrases differ; nothing was written")
    return passphrase


def keys_folder(args: argparse.Namespace, config: BenchConfig | None = None) -> Path:
    """``--keys DIR``, else ``keys/`` in the store's folder (the config's [store] path)."""
    if getattr(args, "keys", None) is not None:
        return Path(args.keys)
    config = config or load_config(getattr(args, "config", None))
    return Path(config.store.path).parent / "keys"


def bench_sealer(args: argparse.Namespace, config: BenchConfig) -> KeySigner | None:
    """The bench key to seal runs with (its passphrase asked for now, before anything
    moves), or None when this bench has no key: its runs are then recorded unsealed."""
    keys = KeyStore(keys_folder(args, config))
    if not keys.has_bench:
        return None
    return keys.bench_signer(read_passphrase(getattr(args, "passphrase_file", None), KEY_ENV,
                                             "Bench key passphrase (seals the run): ",
                                             option="--passphrase-file"))


def lab_keys(args: argparse.Namespace, config: BenchConfig, needed_for: str) -> KeyStore:
    """The keys folder, which must hold the lab CA's certificate (``needed_for``: why)."""
    keys = KeyStore(keys_folder(args, config))
    if not keys.has_ca:
        raise UserInputError(f"no lab CA certificate in {keys.folder}: {needed_for}; give "
                             "--keys DIR (docs/keys.md)")
    return keys


def lab_trust(args: argparse.Namespace, config: BenchConfig) -> Trust | None:
    """How to check a seal's or a signature's certificate: against the lab CA of the keys
    folder, or None where there is no CA (the signature is still checked)."""
    keys = KeyStore(keys_folder(args, config))
    return keys.trust_at if keys.has_ca else None


def _ca_passphrase(args: argparse.Namespace, *, confirm: bool = False) -> str:
    return read_passphrase(getattr(args, "ca_passphrase_file", None), CA_ENV,
                           "Lab CA passphrase: ", confirm=confirm,
                           option="--ca-passphrase-file")


def _key_passphrase(args: argparse.Namespace, prompt: str) -> str:
    return read_passphrase(getattr(args, "passphrase_file", None), KEY_ENV, prompt,
                           confirm=True, option="--passphrase-file")


def cmd_keys_init(args: argparse.Namespace) -> int:
    config = load_config(getattr(args, "config", None))
    keys = KeyStore(keys_folder(args, config))
    if keys.has_ca and keys.has_bench:  # nothing to sign: no passphrase asked for
        keys.ca_certificate()
        result = InitResult(False, False, keys.ca_cert, keys.bench_cert)
    else:
        ca_pw = _ca_passphrase(args, confirm=not keys.has_ca)
        bench_pw = _key_passphrase(args, "Bench key passphrase: ")
        result = keys.init_lab(ca_pw, config.laboratory.name or config.station.laboratory,
                               config.station.name, bench_pw)
    for line in result.lines():
        print(line)
    return 0


def cmd_keys_rotate_bench(args: argparse.Namespace) -> int:
    keys = KeyStore(keys_folder(args))
    if not keys.has_bench:
        raise UserInputError(f"no bench key in {keys.folder}: run `magbench keys init`")
    ca_pw = _ca_passphrase(args)
    bench_pw = _key_passphrase(args, "New bench key passphrase: ")
    kept = keys.rotate_bench(ca_pw, bench_pw, getattr(args, "reason", "superseded"))
    print(f"new bench key: {keys.bench_cert}; the old certificate is revoked and kept "
          f"as {kept}")
    return 0


def cmd_approvers_add(args: argparse.Namespace) -> int:
    keys = KeyStore(keys_folder(args))
    keys.ca_certificate()  # no CA: say so before asking for any passphrase
    ca_pw = _ca_passphrase(args)
    approver_pw = _key_passphrase(args, f"Passphrase for {args.name}'s new key: ")
    approver = keys.add_approver(args.name, args.role, ca_pw, approver_pw)
    print(f"approver {approver.name} ({approver.role}): certificate {approver.serial:x}, "
          f"valid until {approver.not_after:%Y-%m-%d}")
    print(f"  {approver.cert}")
    return 0


def cmd_approvers_list(args: argparse.Namespace) -> int:
    keys = KeyStore(keys_folder(args))
    approvers = keys.approvers()
    if getattr(args, "json", False):
        print(json.dumps([a.to_dict() for a in approvers], indent=2))
        return 0
    if not approvers:
        print(f"no approvers in {keys.folder}")
        return 0
    for a in approvers:
        state = "REVOKED" if a.revoked else f"valid until {a.not_after:%Y-%m-%d}"
        print(f"{a.name}\t{a.role}\t{a.serial:x}\t{state}")
    return 0


def cmd_approvers_revoke(args: argparse.Namespace) -> int:
    keys = KeyStore(keys_folder(args))
    keys.ca_certificate()
    ca_pw = _ca_passphrase(args)
    approver = keys.revoke(args.name, ca_pw, getattr(args, "reason", "left"))
    print(f"revoked approver {approver.name}: certificate {approver.serial:x} is on "
          f"{keys.crl_path}")
    return 0


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--keys", type=Path, metavar="DIR",
                        help="the keys folder (default: keys/ beside the store)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")


def add_bench_key_options(parser: argparse.ArgumentParser, sealed: str) -> None:
    """``--keys`` and ``--passphrase-file`` of a command whose runs the bench key seals
    (``bench_sealer`` reads them); ``sealed``: what it seals, for the help."""
    parser.add_argument("--keys", type=Path, metavar="DIR",
                        help=f"the keys folder whose bench key seals {sealed} (default: "
                             "keys/ beside the store)")
    parser.add_argument("--passphrase-file", type=Path, metavar="FILE",
                        help=f"the bench key's passphrase (else ${KEY_ENV}, else a prompt "
                             "before anything starts)")


def _ca_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ca-passphrase-file", type=Path, metavar="FILE",
                        help=f"the lab CA's passphrase (else ${CA_ENV}, else a prompt)")


def _key_option(parser: argparse.ArgumentParser, whose: str) -> None:
    parser.add_argument("--passphrase-file", type=Path, metavar="FILE",
                        help=f"the passphrase of {whose} (else ${KEY_ENV}, else a prompt)")


def add_parsers(sub: Subparsers) -> None:
    """``keys`` and ``approvers``, on the CLI's subcommands."""
    keys = sub.add_parser("keys", help="the lab CA and the bench key")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    init = keys_sub.add_parser("init", help="create the lab CA (first use) and the bench key")
    _common(init)
    _ca_option(init)
    _key_option(init, "the new bench key")
    init.set_defaults(func=cmd_keys_init)
    rot = keys_sub.add_parser("rotate-bench", help="a new bench key; the old one revoked")
    rot.add_argument("--reason", choices=sorted(REVOCATION_REASONS), default="superseded",
                     help="why (default: superseded)")
    _common(rot)
    _ca_option(rot)
    _key_option(rot, "the new bench key")
    rot.set_defaults(func=cmd_keys_rotate_bench)

    appr = sub.add_parser("approvers", help="the people who approve certificates")
    appr_sub = appr.add_subparsers(dest="approvers_command", required=True, metavar="ACTION")
    add = appr_sub.add_parser("add", help="issue an approver's key and certificate")
    add.add_argument("name", metavar="NAME")
    add.add_argument("--role", required=True, metavar="ROLE",
                     help="e.g. 'Technical manager'")
    _common(add)
    _ca_option(add)
    _key_option(add, "the approver's new key")
    add.set_defaults(func=cmd_approvers_add)

    lst = appr_sub.add_parser("list", help="the approvers, current and revoked")
    _common(lst)
    lst.add_argument("--json", action="store_true", help="as JSON")
    lst.set_defaults(func=cmd_approvers_list)

    rev = appr_sub.add_parser("revoke", help="revoke an approver (the CA's CRL)")
    rev.add_argument("name", metavar="NAME")
    rev.add_argument("--reason", choices=sorted(REVOCATION_REASONS), default="left",
                     help="why (default: left)")
    _common(rev)
    _ca_option(rev)
    rev.set_defaults(func=cmd_approvers_revoke)
