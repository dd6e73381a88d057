"""The one reader protocol: what ``verify_run``, ``show`` and the certificate code read of a
run, whichever store holds it.  The bench's SQLite store (``bench.store.Store``) and the lab
store (``bench.lab.reader.LabStore``) both implement it, so code that reads through it
imports neither (the row types it hands back are ``bench.store.schema``'s records)."""

from __future__ import annotations

from typing import Any, Protocol

from bench.integrity.verification import StoredChain


class RunReader(StoredChain, Protocol):
    """A store's runs, read only: a run, its samples, results, checks, events and
    certificates, and (``StoredChain``) its chain and seal."""

    read_only: bool

    def store_uid(self) -> str | None: ...

    def get_run(self, key: Any) -> Any: ...

    def list_runs(self, limit: int = 50) -> list[Any]: ...

    def segments(self, run: Any) -> list[str]: ...

    def results(self, run: Any) -> list[Any]: ...

    def measurements(self, run: Any) -> list[Any]: ...

    def events(self, run: Any, kind: str | None = None) -> list[Any]: ...

    def certificates(self, run: Any = None) -> list[Any]: ...

    def certificate(self, number: str) -> Any: ...

    def samples(self, run: Any, segments: Any = None) -> Any: ...

    def sample_rows(self, run: Any, segments: Any = None) -> list[Any]: ...
