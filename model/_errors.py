"""The root of needlefuse's exception hierarchy.

It lives in the lowest layer so that every other layer can derive from it
without importing anything but ``model``.  Every error needlefuse raises on
purpose is a :class:`NeedlefuseError`; those about a bad value are also
``ValueError`` s, so ``except ValueError`` keeps working for callers.

``NeedlefuseError``
    ``ParameterError`` (also a ``ValueError``): a parameter or option whose
    value the library cannot use (a negative noise, an unknown variant, a
    depth beyond the needle).  The command line reports it as a usage error
    (exit 2).
    ``DataError`` (also a ``ValueError``): input data that cannot be used (a
    wrench with 4 columns, time running backwards).  The command line
    reports it as bad input data (exit 3).
        ``needlefuse.data.LogFormatError``: a log that does not follow the format.
    ``UnidentifiableError`` (also a ``ValueError``): more load parameters than
    the measurements can determine.
"""

from __future__ import annotations

__all__ = ["DataError", "NeedlefuseError", "ParameterError", "UnidentifiableError"]


class NeedlefuseError(Exception):
    """Base class of every error that needlefuse raises on purpose."""


class ParameterError(NeedlefuseError, ValueError):
    """A parameter or option value that the library cannot use."""


class DataError(NeedlefuseError, ValueError):
    """Input data (samples, detections, files) that the library cannot use."""


class UnidentifiableError(NeedlefuseError, ValueError):
    """The measurements cannot determine the requested load parameters."""
