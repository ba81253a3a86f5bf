"""Typed, in-memory form of a needlefuse experiment log (format 1.x).

Arrays are float64 numpy arrays in SI units, made read-only by the reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from numpy.typing import NDArray

from needlefuse.model import DataError, ForceTorqueStream, Needle, UltrasoundStream

__all__ = [
    "ExperimentLog",
    "ForceTorqueStream",
    "LogFormatError",
    "Reference",
    "ShapeReference",
    "TipReference",
    "Trial",
    "UltrasoundStream",
]


class LogFormatError(DataError):
    """A file that is not a valid needlefuse log.

    ``str(err)`` is one line: ``"<file>: <object>: <problem>"``, e.g.
    ``gelatin.h5: /trials/t3/ft/time_s: not strictly increasing``.
    """

    def __init__(self, file: str, obj: str, problem: str) -> None:
        self.file = str(file)
        self.object = obj
        self.problem = problem
        super().__init__(f"{self.file}: {obj}: {problem}" if obj else f"{self.file}: {problem}")

    def __reduce__(self):
        # picklable across worker processes (evaluate --jobs)
        return (type(self), (self.file, self.object, self.problem))


@dataclass(frozen=True, eq=False)
class TipReference:
    time_s: NDArray
    deflection_m: NDArray


@dataclass(frozen=True, eq=False)
class ShapeReference:
    """Shape snapshots: ``z_m`` and ``deflection_m`` are ``(S, P)``, NaN-padded."""

    time_s: NDArray
    z_m: NDArray
    deflection_m: NDArray


@dataclass(frozen=True, eq=False)
class Reference:
    """Ground truth for evaluation; either part may be absent."""

    source: str = "unknown"
    tip: TipReference | None = None
    shape: ShapeReference | None = None


@dataclass(frozen=True, eq=False)
class Trial:
    """One insertion."""

    name: str
    tissue: str
    ft: ForceTorqueStream
    us: UltrasoundStream | None = None
    reference: Reference | None = None
    description: str = ""


@dataclass(frozen=True, eq=False)
class ExperimentLog:
    """A log file: one needle, trials by name (in file order)."""

    needle: Needle
    trials: dict[str, Trial] = field(default_factory=dict)
    format_version: str = "1.0"
    path: str | None = None
    #: Young's modulus and diameters, when the file gives them (written back).
    needle_geometry: dict[str, float] | None = None
