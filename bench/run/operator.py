"""The operator channel: how a procedure asks the person at the bench for something.

A procedure only calls ``prompt`` / ``choose``; who answers is the caller's
choice: the terminal, the console, or the simulated bench answering by itself.  Every ask
carries a ``kind`` (e.g. ``"move_magnet"``, ``"reclamp"``) and data, so an automatic
operator can act on it (move the simulated magnet) and the store can record it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol


class OperatorAbort(Exception):
    """The operator chose to abort the run."""


class Operator(Protocol):
    def prompt(self, message: str, kind: str = "info", data: Mapping[str, Any] | None = None
               ) -> None:
        """Tell the operator to do something and wait until it is done."""

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Mapping[str, Any] | None = None) -> str:
        """Pick one of ``options``."""
