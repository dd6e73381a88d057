"""What the command modules share to declare their subcommands: the parser whose mistakes
are one line, the argument types with their limits, the exit codes every command may return,
and a command loaded only when it runs.

Each command module registers its own subcommands with an ``add_parsers(sub)`` function;
``bench.app.cli`` calls them in order and keeps the top-level parser and the dispatch.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import math
from collections.abc import Callable
from typing import NoReturn, TypeAlias

from bench.run.procedure import SEED_MAX

EXIT_USAGE, EXIT_TERMINATED = 2, 143  # README's exit codes; a command's own are in its module
MAX_SPEED = 1000.0  # simulated seconds per wall second; beyond it the host cannot keep up

Command = Callable[[argparse.Namespace], int]
# what each module's add_parsers(sub) takes: the subcommands of `magbench` (or of a group)
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a mistake is one stderr line (and exit 2) like every other mistake."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"magbench: error: {self.prog}: {message}; see "
                              f"`{self.prog} --help`\n")


def date(text: str) -> dt.date:
    """An argparse type: a YYYY-MM-DD date."""
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date; use YYYY-MM-DD") from None


def number(low: float | None = None, high: float | None = None, *, open_low: bool = False,
           integer: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number (or integer) within the limits."""
    def parse(text: str) -> float:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r}: give a finite number")
        if low is not None and (value <= low if open_low else value < low) \
                or high is not None and value > high:
            lo = "" if low is None else f"{'>' if open_low else '≥'} {low:g}"
            hi = "" if high is None else f"≤ {high:g}"
            bounds = " and ".join(filter(None, (lo, hi)))
            raise argparse.ArgumentTypeError(f"{text}: must be {bounds}")
        return value
    return parse


SPEED = number(0.0, MAX_SPEED, open_low=True)
SEED = number(0, SEED_MAX, integer=True)
ITERATIONS = number(1, 100_000, integer=True)
POPULATION = number(4, 500, integer=True)
PORT = number(0, 65535, integer=True)
FINITE = number()  # the place and the field: resolve_reference words their ranges
SEEDS = number(1, 1000, integer=True)
WORKERS = number(1, 256, integer=True)
TIMEOUT = number(0.0, 86_400.0, open_low=True)


def lazy(module: str, name: str) -> Command:
    """A command function of ``bench.app.<module>``, imported when the command runs (for
    the commands whose modules import heavy libraries: ReportLab, pyhanko, Textual)."""
    def command(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(f"bench.app.{module}"), name)(args)
    return command
