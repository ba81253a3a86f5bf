"""The measurement streams every estimator consumes (force/torque, ultrasound).

They live in the lowest layer so that ``fusion`` takes them directly and
``data`` reads and writes them; arrays are float64 numpy arrays in SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["ForceTorqueStream", "UltrasoundStream"]


@dataclass(frozen=True, eq=False)
class ForceTorqueStream:
    """Base force/torque samples.

    ``wrench`` rows are ``[Fx, Fy, Fz, Mx, My, Mz]`` (N, N·m) as the needle
    exerts them on the sensor, moments about the sensor centre; an all-NaN row
    is a dropped sample.  ``roll_rad`` (format 1.1, optional): the needle's
    roll about its axis per sample; the sensor turns with it, so the wrench
    is in the rotated sensor frame (None: roll 0, format 1.0).
    """

    time_s: NDArray
    depth_m: NDArray
    wrench: NDArray
    roll_rad: NDArray | None = None

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def valid(self) -> NDArray:
        """Mask of samples that are not dropped."""
        return ~np.isnan(self.wrench).all(axis=1)


@dataclass(frozen=True, eq=False)
class UltrasoundStream:
    """Needle detections: deflection ``deflection_m`` at position ``z_m`` along
    the needle, acquired at ``time_s``, usable online from ``available_time_s``;
    ``deflection_x_m`` (format 1.1, optional) the x-plane deflection, NaN where
    only y was detected."""

    time_s: NDArray
    z_m: NDArray
    deflection_m: NDArray
    sigma_m: NDArray | None = None
    available_time_s: NDArray | None = None
    deflection_x_m: NDArray | None = None

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def available_s(self) -> NDArray:
        """When each detection becomes available (``time_s`` when not logged)."""
        return self.time_s if self.available_time_s is None else self.available_time_s
