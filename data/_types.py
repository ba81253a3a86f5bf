"""Typed, in-memory form of a needlefuse experiment log (format 1.x).

Arrays are float64 numpy arrays in SI units, made read-only by the reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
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
    """Measured tip deflection: ``deflection_m`` in world ``y``;
    ``deflection_x_m`` (format 1.1, optional) in world ``x``."""

    time_s: NDArray
    deflection_m: NDArray
    deflection_x_m: NDArray | None = None


@dataclass(frozen=True, eq=False)
class ShapeReference:
    """Shape snapshots: ``z_m`` and ``deflection_m`` are ``(S, P)``, NaN-padded;
    ``deflection_x_m`` (format 1.1, optional) the ``x`` deflection, same shape."""

    time_s: NDArray
    z_m: NDArray
    deflection_m: NDArray
    deflection_x_m: NDArray | None = None


@dataclass(frozen=True, eq=False)
class Reference:
    """Ground truth for evaluation; either part may be absent."""

    source: str = "unknown"
    tip: TipReference | None = None
    shape: ShapeReference | None = None


@dataclass(frozen=True, eq=False)
class Trial:
    """One insertion.

    ``template_gap_m`` (format 1.1): the needle passes through a grid
    template this far in front of the tissue entry point (None: no template).
    """

    name: str
    tissue: str
    ft: ForceTorqueStream
    us: UltrasoundStream | None = None
    reference: Reference | None = None
    description: str = ""
    template_gap_m: float | None = None

    @property
    def has_roll(self) -> bool:
        """Whether the force/torque stream carries a roll angle."""
        return self.ft.roll_rad is not None

    @property
    def has_x_data(self) -> bool:
        """Whether any x-plane detection or reference is present."""
        ref = self.reference
        return bool(
            (self.us is not None and self.us.deflection_x_m is not None)
            or (ref is not None and ref.tip is not None and ref.tip.deflection_x_m is not None)
            or (ref is not None and ref.shape is not None and ref.shape.deflection_x_m is not None)
        )

    @property
    def is_format_1_1(self) -> bool:
        """Whether the trial uses any object that format 1.0 does not have."""
        return (
            self.has_roll
            or self.has_x_data
            or self.template_gap_m is not None
            or self.ft.template_force is not None
        )

    def summary(self) -> str:
        """One line: name, tissue, samples, duration, depth, detections, reference."""
        ft = self.ft
        n = len(ft)
        dropped = n - int(ft.valid.sum())
        span = float(ft.time_s[-1] - ft.time_s[0]) if n else 0.0
        depth_mm = float(ft.depth_m.max()) * 1e3 if n else 0.0
        parts = [
            f"{self.name} ({self.tissue}): {n} force/torque samples"
            + (f" ({dropped} dropped)" if dropped else ""),
            f"{span:.1f} s",
            f"to {depth_mm:.1f} mm",
            f"{len(self.us) if self.us is not None else 0} ultrasound detections",
        ]
        ref = self.reference
        if ref is not None:
            tip = len(ref.tip.time_s) if ref.tip is not None else 0
            shapes = len(ref.shape.time_s) if ref.shape is not None else 0
            parts.append(f"reference ({ref.source}): {tip} tip, {shapes} shapes")
        if self.has_roll:
            assert ft.roll_rad is not None
            span_deg = float(np.degrees(np.ptp(ft.roll_rad))) if n else 0.0
            parts.append(f"roll (range {span_deg:.0f} deg)")
        if self.has_x_data:
            parts.append("x data")
        if self.template_gap_m is not None:
            sensed = "sensed" if self.ft.template_force is not None else "not sensed"
            parts.append(f"template at {self.template_gap_m * 1e3:g} mm gap ({sensed})")
        return ", ".join(parts)

    def __repr__(self) -> str:
        return f"<Trial {self.summary()}>"

    __str__ = summary


@dataclass(frozen=True, eq=False)
class ExperimentLog:
    """A log file: one needle, trials by name (in file order)."""

    needle: Needle
    trials: dict[str, Trial] = field(default_factory=dict)
    format_version: str = "1.0"
    path: str | None = None
    #: Young's modulus and diameters, when the file gives them (written back).
    needle_geometry: dict[str, float] | None = None

    def summary(self) -> str:
        """A few lines: file, format version, needle, then one line per trial (no arrays)."""
        head = (
            f"ExperimentLog {self.path or '(in memory)'}: format {self.format_version}, "
            f"needle {self.needle.length_m * 1e3:g} mm, {len(self.trials)} trials"
        )
        return "\n".join([head, *(f"  {t.summary()}" for t in self.trials.values())])

    def __repr__(self) -> str:
        return f"<{self.summary()}>"

    __str__ = summary
