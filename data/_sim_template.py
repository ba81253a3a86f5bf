"""The grid template of prostate brachytherapy: a stiff lateral support on the needle.

The needle passes through a hole of a grid template fixed in the world on the
undeflected axis, ``gap`` in front of the tissue entry point.  In needle
coordinates the hole sits at ``z_g = L - b - gap``: it moves toward the clamp
as the needle advances and stops acting once ``z_g <= 0`` (it is then behind
the clamp).  The hole is a stiff lateral spring ``k_t`` with a small radial
clearance ``delta`` (both planes: a round hole); see ``docs/simulator.md``.

The contact is solved without iteration.  With the spring in the system
matrix (``K_s = K + k_t N N^T``) let ``d0`` be the solution for the tissue
and bevel loads with the spring anchored on the axis, ``w`` the one for a
unit anchor offset (load ``k_t N``), ``u0 = N . d0`` (one value per plane)
and ``g = N . w`` (in ``(0, 1)``, the same for both planes: the round tube
and isotropic springs share one matrix).  Every solution is
``d = d0 + c w`` with the anchor offset ``c`` (per plane):

* free (the needle does not touch the wall): the spring must carry nothing,
  ``u = c``, so ``c = u0 / (1 - g)``; valid while ``|c| <= delta``;
* in contact: the spring is anchored on the wall, ``c = delta n``, and since
  ``u = u0 + g c`` is parallel to ``n``, ``n = u0 / |u0|`` exactly.

The template's force on the needle is ``-k_t (u(z_g) - c)``, which is 0 when
free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import ParameterError

from ._params import check_range
from ._sim_beam import BeamFE

__all__ = ["DEFAULT_TEMPLATE_GAP_M", "GridTemplate", "TemplateStep", "solve_with_template"]

#: The template preset's gap (``simulate --template-gap 20``, mm).
DEFAULT_TEMPLATE_GAP_M = 0.020


@dataclass(frozen=True)
class GridTemplate:
    """A grid template the needle passes through (``simulate --template-gap``).

    Parameters
    ----------
    gap_m : float
        Distance from the template (its hole) to the tissue entry point,
        ``>= 0``; logged as the trial attribute ``template_gap_m``.
    sensed : bool
        A sensorised template: the force it exerts on the needle is logged as
        ``ft/template_force`` (with the noise of :class:`SensorModel`'s
        ``template_*`` fields).
    stiffness_n_per_m : float
        Lateral stiffness of the hole (contact plus template mount).  The
        default 1e6 N/m lets the needle into the wall by ~0.1 um per 0.1 N,
        which is rigid next to the needle (``3 EI / z^3`` is 2.3e3 N/m at
        ``z = 30`` mm and only reaches 1e6 N/m at ``z ~ 4`` mm).
    clearance_m : float
        Radial clearance between the needle and the hole (an 18G needle of
        1.27 mm in a hole of ~1.32 mm: 25 um).  ``0`` is a pin joint.
    """

    gap_m: float = DEFAULT_TEMPLATE_GAP_M
    sensed: bool = True
    stiffness_n_per_m: float = 1.0e6
    clearance_m: float = 25e-6

    def __post_init__(self) -> None:
        check_range("gap_m", self.gap_m, 0.0, unit="m")
        check_range("stiffness_n_per_m", self.stiffness_n_per_m, 0.0, low_open=True, unit="N/m")
        check_range("clearance_m", self.clearance_m, 0.0, unit="m")
        if not math.isfinite(float(self.gap_m)):
            raise ParameterError(f"gap_m must be finite, got {self.gap_m!r}")
        object.__setattr__(self, "gap_m", float(self.gap_m))
        object.__setattr__(self, "sensed", bool(self.sensed))

    def position_m(self, length_m: float, depth_m: ArrayLike) -> NDArray:
        """``z_g = L - b - gap`` in needle coordinates (acting only while ``> 0``)."""
        return float(length_m) - np.asarray(depth_m, float) - self.gap_m


@dataclass(frozen=True, eq=False)
class TemplateStep:
    """One static solve with the template: nodal dofs ``(n_nodes, 2, P)``, clamp
    loads ``V(0)``, ``M(0)`` and the template's force on the needle ``(P,)``
    of each of the ``P`` planes, and whether the needle touches the wall."""

    dofs: NDArray
    base_force_n: NDArray
    base_moment_nm: NDArray
    template_force_n: NDArray
    contact: bool


def solve_with_template(
    fe: BeamFE,
    ke: NDArray,
    loads: NDArray,
    tip_force_n: ArrayLike,
    z_g_m: float,
    template: GridTemplate,
) -> TemplateStep:
    """Solve the needle with the tissue springs ``ke``, element loads ``loads``
    ``(n_el, 4, P)``, tip forces ``(P,)`` and the template at ``z_g_m``.

    ``P = 1`` is the planar simulation, ``P = 2`` both planes ``[x, y]``
    (the clearance is radial: a round hole).  With ``z_g_m <= 0`` the
    template does not act (a plain solve, zero template force).
    """
    tip = np.asarray(tip_force_n, float).reshape(-1)
    P = loads.shape[-1]
    if not z_g_m > 0.0:
        d, v, m = fe.solve_columns(ke, loads, tip)
        return TemplateStep(d, v, m, np.zeros(P), False)
    k = template.stiffness_n_per_m
    e, shp = fe.point_shape(z_g_m)
    ks = ke.copy()
    ks[e] += k * np.outer(shp, shp)
    # columns: the P planes' loads with the spring on the axis, then the unit anchor offset
    cols = np.zeros(loads.shape[:-1] + (P + 1,))
    cols[..., :P] = loads
    cols[e, :, P] = k * shp
    d, v, m = fe.solve_columns(ks, cols, np.concatenate([tip, [0.0]]))
    de = np.concatenate([d[e], d[e + 1]]).reshape(4, -1)  # [u_e, th_e, u_e+1, th_e+1] per column
    u_g = shp @ de
    u0, g = u_g[:P], float(u_g[P])
    free = u0 / (1.0 - g)
    r0 = float(np.sqrt(np.sum(u0 * u0)))
    contact = bool(np.sqrt(np.sum(free * free)) > template.clearance_m)
    c = template.clearance_m * u0 / r0 if contact else free
    dofs = d[..., :P] + d[..., P : P + 1] * c
    u_at = u0 + g * c
    force = -k * (u_at - c) if contact else np.zeros(P)
    return TemplateStep(dofs, v[:P] + c * v[P], m[:P] + c * m[P], force, contact)
