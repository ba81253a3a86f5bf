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

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

try:
    __version__: str = version("needlefuse")
except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
    __version__ = "unknown"

__all__ = ["__version__"]
