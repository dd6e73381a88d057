"""What the pages read, from the bench's own journal (``JournalSource``).

A source answers in the store's own records (``Run``, ``StoredCertificate``, ``TrendRow``)
with the station code beside each run, so a page does not care whether one bench or the whole
lab is behind it; ``bench.app.web.lab_source`` is the lab store's."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from bench.config import STATION_CODE_PATTERN
from bench.integrity.chain import ChainStatus, Trust
from bench.integrity.keys import KeyStore
from bench.integrity.reader import RunReader
from bench.integrity.verification import verify_run
from bench.store import Run, Store, TrendRow
from bench.store.runs import RunFilter


@dataclass(frozen=True)
class BenchState:
    """One station as the benches page shows it."""

    code: str
    name: str
    store_uid: str | None
    last_run: Run | None
    last_sync: str | None  # None: never synced (or a bench on its own)
    pending_runs: int | None  # runs ended but not in the lab store yet (None: unknown)
    key_state: str  # e.g. "bench key bench-1, valid until 2027-12-01" or "no bench key"
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Filed:
    """A run or a certificate with the station it belongs to."""

    station: str
    item: Any


class Source(Protocol):
    """What the pages read (the journal's and the lab store's)."""

    label: str  # what the pages say they show: the store's path, the lab's database
    keys: KeyStore | None  # the lab's keys: CA, approvers (None: no keys folder)

    def stations(self) -> list[str]: ...

    def procedures(self) -> list[str]: ...

    def find_runs(self, where: RunFilter, offset: int, limit: int
                  ) -> tuple[list[Filed], int]: ...

    def run(self, station: str | None, key: str) -> tuple[RunReader, Filed]: ...

    def integrity(self, reader: RunReader, run: Run) -> ChainStatus: ...

    def certificates(self) -> list[Filed]: ...

    def certificate(self, number: str) -> tuple[RunReader, Filed]: ...

    def certificate_file(self, number: str, name: str) -> bytes: ...

    def trends(self) -> list[TrendRow]: ...

    def benches(self) -> list[BenchState]: ...

    def close(self) -> None: ...


def key_state(keys: KeyStore | None) -> str:
    """The bench key as the benches page states it."""
    if keys is None or not keys.has_bench:
        return "no bench key: runs are not sealed"
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(keys.bench_cert.read_bytes())
    return (f"bench key {cert.subject.rfc4514_string()}, valid until "
            f"{cert.not_valid_after_utc:%Y-%m-%d}")


class JournalSource:
    """One bench's SQLite journal, opened read-only (the pages never write)."""

    def __init__(self, store_path: Path, keys: KeyStore | None) -> None:
        self.store = Store.open(store_path, read_only=True)
        self.path, self.label = store_path, str(store_path)
        self.keys = keys
        self._trust: Trust | None = keys.trust_at if keys is not None and keys.has_ca else None
        self.code = self._code()

    def _code(self) -> str:
        """The bench's station code, or its name where it has none (not in the lab)."""
        runs = self.store.list_runs(1)
        return station_of(runs[0], runs[0].station or "this bench") if runs else "this bench"

    def stations(self) -> list[str]:
        """The station codes to filter by (none for a bench without a code)."""
        return [self.code] if _CODE.match(self.code) else []

    def procedures(self) -> list[str]:
        return self.store.procedures()

    def find_runs(self, where: RunFilter, offset: int, limit: int
                  ) -> tuple[list[Filed], int]:
        runs, total = self.store.find_runs(where, offset, limit)
        return [Filed(station_of(r, self.code), r) for r in runs], total

    def run(self, station: str | None, key: str) -> tuple[RunReader, Filed]:
        run = self.store.get_run(key)
        return self.store, Filed(station_of(run, self.code), run)

    def integrity(self, reader: RunReader, run: Run) -> ChainStatus:
        """The run's chain and seal, checked on a connection of its own (a long run's check
        takes seconds; the pages' queries go on meanwhile on theirs)."""
        with Store.open(self.path, read_only=True) as own:
            return verify_run(own, run.uid, self._trust)

    def certificates(self) -> list[Filed]:
        return [Filed(self.code, c) for c in self.store.certificates()]

    def certificate(self, number: str) -> tuple[RunReader, Filed]:
        return self.store, Filed(self.code, self.store.certificate(number))

    def certificate_file(self, number: str, name: str) -> bytes:
        return self.store.certificate_file(number, name)

    def trends(self) -> list[TrendRow]:
        return self.store.trends()

    def benches(self) -> list[BenchState]:
        last = self.store.list_runs(1)
        name = ((last[0].bench_config.get("station") or {}).get("name") or "this bench") \
            if last else "this bench"
        return [BenchState(self.code, name, self.store.store_uid(), last[0] if last else None,
                           None, None, key_state(self.keys),
                           ("a bench on its own: its journal, no lab sync",))]

    def close(self) -> None:
        self.store.close()


_CODE = re.compile(rf"^{STATION_CODE_PATTERN}$")


def station_of(run: Run, default: str) -> str:
    return (run.bench_config.get("station") or {}).get("code") or default
