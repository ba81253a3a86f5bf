"""needlefuse: needle deflection from base force/torque, with ultrasound fused in.

The layers are subpackages: :mod:`needlefuse.model`, :mod:`needlefuse.data`,
:mod:`needlefuse.fusion` and :mod:`needlefuse.cli` (with the evaluation
library :mod:`needlefuse.cli.evaluation`).  This module imports nothing heavy.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__: str = version("needlefuse")
except PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
    __version__ = "unknown"

__all__ = ["__version__"]
