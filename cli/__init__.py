"""The ``needlefuse`` command line, and the evaluation library behind it.

The library lives in :mod:`needlefuse.cli.evaluation` (importable without
typer or rich).  This package itself loads nothing heavy: :data:`app`,
:func:`main` and :data:`EXIT_CODES` come from ``needlefuse.cli._app`` on
first access, and the console script points at ``needlefuse.cli._app:main``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ._app import EXIT_CODES, app, main

__all__ = ["EXIT_CODES", "app", "main"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module("._app", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
