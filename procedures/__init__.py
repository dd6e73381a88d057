"""The bench procedures, by the name a technician types after ``magbench run``.

Every module of this package that defines a ``Procedure`` subclass with a ``name`` is a
procedure: adding one is adding its file (and its test).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil

from bench.errors import UserInputError
from bench.run.procedure import Procedure


def registry() -> dict[str, type[Procedure]]:
    found: dict[str, type[Procedure]] = {}
    for module_info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{module_info.name}")
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, Procedure) and cls.__module__ == module.__name__ \
                    and not inspect.isabstract(cls):
                found[cls.name] = cls
    return found


def get_procedure(name: str) -> Procedure:
    procedures = registry()
    if name not in procedures:
        raise UserInputError(f"unknown procedure {name!r}; choose one of "
                             f"{', '.join(sorted(procedures))}")
    return procedures[name]()
