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
    exerts them on the sensor, moments about the sensor centre, in the
    **sensor frame** (which turns with the needle); an all-NaN row is a
    dropped sample.

    Format 1.1 additions (None: absent, the 1.0 meaning):

    ``roll_rad``
        ``(N,)`` roll angle θ of the needle (and sensor) about ``z`` at each
        sample, radians; None means 0 (sensor frame = world frame).  Use
        :func:`~needlefuse.model.world_base_loads` to get world-frame loads.
    ``template_force``
        ``(N, 2)`` lateral force ``[Fx, Fy]`` (N, world frame) that a
        sensorised grid template exerts on the needle; an all-NaN row is a
        dropped sample.
    """

    time_s: NDArray
    depth_m: NDArray
    wrench: NDArray
    roll_rad: NDArray | None = None
    template_force: NDArray | None = None

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def valid(self) -> NDArray:
        """Mask of samples that are not dropped."""
        return ~np.isnan(self.wrench).all(axis=1)


@dataclass(frozen=True, eq=False)
class UltrasoundStream:
    """Needle detections: deflection ``deflection_m`` at position ``z_m`` along
    the needle, acquired at ``time_s``, usable online from ``available_time_s``.

    ``deflection_m`` is the world-frame ``y`` position of the needle axis;
    ``deflection_x_m`` (format 1.1, optional) its ``x`` position, NaN where
    only ``y`` was detected."""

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
