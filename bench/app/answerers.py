"""Operator sessions: who answers a procedure's questions (the terminal, or the simulated
bench answering by itself).  The core only knows the ``Operator`` protocol."""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TextIO

from bench.run.operator import OperatorAbort


class TerminalOperator:
    """Answers at the terminal; typing ``abort`` at any question aborts the run."""

    def __init__(self, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stdout

    def _ask(self, text: str) -> str:
        self.stdout.write(text)
        self.stdout.flush()
        line = self.stdin.readline()
        if not line:
            raise OperatorAbort("no operator input (end of input)")
        answer = line.strip()
        if answer.lower() == "abort":
            raise OperatorAbort("operator typed abort")
        return answer

    def prompt(self, message: str, kind: str = "info", data: Mapping[str, Any] | None = None
               ) -> None:
        self._ask(f"\n>>> {message}\n    press Enter when done (or type abort): ")

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Mapping[str, Any] | None = None) -> str:
        listing = ", ".join(f"{i + 1}) {o}" for i, o in enumerate(options))
        while True:
            answer = self._ask(f"\n>>> {message}\n    {listing}: ")
            if answer in options:
                return answer
            if answer.isdigit() and 1 <= int(answer) <= len(options):
                return options[int(answer) - 1]


Handler = Callable[[Mapping[str, Any]], Any]


class AutoOperator:
    """Answers by itself: for the simulated bench and tests.

    ``handlers`` map a prompt kind to an action (e.g. move the simulated magnet); a
    ``choose`` takes the handler's answer or the first option.
    ``abort_on`` makes it abort at the n-th ask of a kind (to test aborts).
    """

    def __init__(self, handlers: Mapping[str, Handler] | None = None,
                 abort_on: tuple[str, int] | None = None) -> None:
        self.handlers = dict(handlers or {})
        self.abort_on = abort_on
        self.asked: list[tuple[str, str]] = []

    def _handle(self, kind: str, message: str, data: Mapping[str, Any] | None) -> Any:
        self.asked.append((kind, message))
        if self.abort_on is not None:
            abort_kind, nth = self.abort_on
            if kind == abort_kind and sum(k == kind for k, _ in self.asked) >= nth:
                raise OperatorAbort(f"automatic operator aborts at {kind} #{nth}")
        handler = self.handlers.get(kind)
        return handler(data or {}) if handler else None

    def prompt(self, message: str, kind: str = "info", data: Mapping[str, Any] | None = None
               ) -> None:
        self._handle(kind, message, data)

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Mapping[str, Any] | None = None) -> str:
        answer = self._handle(kind, message, data)
        return answer if answer in options else options[0]
