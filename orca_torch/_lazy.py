"""Packages whose names are imported on first use (PEP 562), so that importing one is light:
``import orca_torch`` and the command line's ``--help`` import no torch."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable


def lazy_attributes(package: str, names: dict[str, str], submodules: Iterable[str] = ()
                    ) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: each of ``names`` (name -> the module
    defining it) is imported when first asked for and then kept; ``submodules`` are
    imported as ``package.name``."""
    subs = frozenset(submodules)

    def __getattr__(name: str) -> object:
        if name in names:
            value = getattr(importlib.import_module(names[name]), name)
            setattr(sys.modules[package], name, value)
            return value
        if name in subs:
            return importlib.import_module(f"{package}.{name}")
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *names, *subs})

    return __getattr__, __dir__
