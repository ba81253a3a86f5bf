"""needlefuse: needle deflection from base force/torque, with ultrasound fused in.

The layers are subpackages: :mod:`needlefuse.model`, :mod:`needlefuse.data`,
:mod:`needlefuse.fusion` and :mod:`needlefuse.cli` (with the evaluation
library :mod:`needlefuse.cli.evaluation`).  This module imports nothing heavy.
"""

import os as _os
import sys as _sys

if _sys.argv and _os.path.basename(_sys.argv[0] or "") in ("needlefuse", "needlefuse.exe"):
    # the console script: Ctrl-C from here on is one line and exit 130 (the library never
    # touches signals; see needlefuse.cli._startup)
    from needlefuse.cli import _startup

    _startup.install()

from typing import Any as _Any  # noqa: E402

__all__ = ["__version__"]

#: The installed version (read from the package metadata on first access).
__version__: str


def __getattr__(name: str) -> _Any:
    # looked up on first use: importlib.metadata costs ~0.1 s of every command's start-up
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("needlefuse")
        except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
            value = "unknown"
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
