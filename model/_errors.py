"""The root of needlefuse's exception hierarchy.

It lives in the lowest layer so that every other layer can derive from it
without importing anything but ``model``.

``NeedlefuseError``
    ``UnidentifiableError`` (also a ``ValueError``): more load parameters than
    the measurements can determine.
    ``needlefuse.data.LogFormatError`` (also a ``ValueError``): a log that does
    not follow the format.
"""

from __future__ import annotations

__all__ = ["NeedlefuseError", "UnidentifiableError"]


class NeedlefuseError(Exception):
    """Base class of every error that needlefuse raises on purpose."""


class UnidentifiableError(NeedlefuseError, ValueError):
    """The measurements cannot determine the requested load parameters."""
