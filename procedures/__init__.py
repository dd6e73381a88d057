"""The bench procedures, by the name a technician types after ``magbench run``."""

from __future__ import annotations

from bench.errors import UserInputError
from bench.procedure import Procedure


def registry() -> dict[str, type[Procedure]]:
    from procedures.azimuth_sweep import AzimuthSweep
    from procedures.drilling_sim import DrillingSim
    from procedures.multi_position import MultiPosition
    from procedures.verification import Verification

    return {p.name: p for p in (AzimuthSweep, DrillingSim, MultiPosition, Verification)}


def get_procedure(name: str) -> Procedure:
    procedures = registry()
    if name not in procedures:
        raise UserInputError(f"unknown procedure {name!r}; choose one of "
                             f"{', '.join(sorted(procedures))}")
    return procedures[name]()
