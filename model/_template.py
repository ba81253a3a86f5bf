"""The grid template of prostate brachytherapy as a point load (log format 1.1).

The template is a plate with holes, fixed in the world frame ``gap_m`` in
front of the tissue entry point; the needle passes through one hole on the
undeflected axis.  In needle coordinates (``z`` from the clamp tip) the hole
sits at ``z_g = L - b - gap``: it moves toward the clamp as the needle
advances and stops acting once ``z_g <= 0``.  Its lateral reaction ``R`` (per
plane) is one more point load on the needle: the base sees
``F_b = (tissue) + R`` and ``M_b = -(moment of the tissue loads) - R z_g``
(log-format-v1.md, **Template**).

With a measured ``R`` (``ft/template_force``) the closed forms take it out of
the base loads, solve for the tissue loads, and add its own bending.  Without
one the base force/torque cannot separate ``R`` from the tissue loads (see
``docs/mechanics.md``): :func:`template_reaction` raises
:class:`~needlefuse.model.UnidentifiableError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._errors import DataError, UnidentifiableError
from ._loads import point_load_response
from ._needle import Needle

__all__ = ["TemplateReaction", "template_position_m", "template_reaction"]

#: Why a force/torque-only estimator refuses a log with an unsensed template.
UNSENSED_REASON = (
    "the needle passes through a grid template without a measured template force "
    "(ft/template_force): the base force/torque determine only the needle between "
    "clamp and template, not the tissue loads; ultrasound beyond the template is needed"
)


def template_position_m(length_m: float, depth_m: ArrayLike, gap_m: float) -> NDArray:
    """Position ``z_g = L - b - gap`` of the template hole from the clamp tip.

    Parameters
    ----------
    length_m : float
        Free needle length ``L``.
    depth_m : array_like
        Inserted length ``b`` per sample.
    gap_m : float
        Template to tissue entry point (the trial's ``template_gap_m``).

    Returns
    -------
    ndarray
        ``z_g`` in m where the template acts (``z_g > 0``), NaN where it no
        longer does (at or behind the clamp) and for NaN depths.  Test
        ``np.isfinite(z_g)`` or ``z_g > 0`` (both False on NaN).

    Examples
    --------
    >>> template_position_m(0.19, [0.05, 0.17, 0.18], 0.02)
    array([0.12, nan, nan])
    """
    zg = float(length_m) - np.asarray(depth_m, dtype=float) - float(gap_m)
    with np.errstate(invalid="ignore"):
        return np.where(zg > 0.0, zg, np.nan)


@dataclass(frozen=True, eq=False)
class TemplateReaction:
    """The measured template force on the needle over an insertion.

    Attributes
    ----------
    gap_m : float
        The trial's ``template_gap_m``.
    position_m : (N,) ``z_g`` per F/T sample, NaN where the template does not act.
    force_n : (N, 2) ``[R_x, R_y]``: the lateral force the template exerts on
        the needle, world frame (N), as measured; NaN rows are dropped samples.
    """

    gap_m: float
    position_m: NDArray
    force_n: NDArray

    @property
    def acting(self) -> NDArray:
        """Samples where the template acts on the free needle (``z_g > 0``)."""
        return np.isfinite(self.position_m)

    def plane_force(self, plane: str) -> tuple[NDArray, NDArray]:
        """``(R, z_g)`` of ``plane`` (``"y"`` or ``"x"``) per sample, both 0
        where the template does not act (its force then bends nothing); a
        dropped (NaN) ``R`` stays NaN where it acts."""
        if plane not in ("x", "y"):
            raise ValueError(f"plane must be 'y' or 'x', got {plane!r}")
        col = {"x": 0, "y": 1}[plane]
        act = self.acting
        r = np.where(act, self.force_n[:, col], 0.0)
        zg = np.where(act, self.position_m, 0.0)
        return r, zg

    def tissue_base_loads(
        self, fb_y: NDArray, mb_y: NDArray, fb_x: NDArray, mb_x: NDArray
    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The base loads of the tissue alone: ``F_b - R`` and ``M_b + R z_g`` per plane.

        A dropped template row where the template acts gives NaN loads (no
        estimate for that sample).
        """
        ry, zg = self.plane_force("y")
        rx, _ = self.plane_force("x")
        return fb_y - ry, mb_y + ry * zg, fb_x - rx, mb_x + rx * zg

    def tissue_wrench(
        self, wrench: ArrayLike, clamp_offset_m: float, roll_rad: ArrayLike | None = None
    ) -> NDArray:
        """Wrench rows with the template force taken out.

        The rows a sensor would read if only the tissue loaded the needle.
        In the world frame (``roll_rad`` None): ``Fy - R_y``,
        ``Mx + R_y (z_g + c)``, ``Fx - R_x``, ``My - R_x (z_g + c)`` (the
        moment of ``R`` about the sensor centre, ``z_g + c`` away), so that
        :func:`~needlefuse.model.world_base_loads` of the result gives
        :meth:`tissue_base_loads`.  With ``roll_rad`` the rows are in the
        sensor frame, rolled by θ: the template's world-frame contribution
        is turned into it (``R(θ)ᵀ``) before it is taken out.  For
        estimators that read a wrench (the filter); ``Fz``/``Mz`` are
        unchanged, and a dropped template row where the template acts makes
        the whole row NaN (a dropped sample).
        """
        w = np.array(wrench, dtype=float)
        ry, zg = self.plane_force("y")
        rx, _ = self.plane_force("x")
        arm = zg + clamp_offset_m
        # the template's share of [Fx, Fy] and [Mx, My] in the world frame
        fx, fy, mx, my = rx, ry, -ry * arm, rx * arm
        if roll_rad is not None:  # into the sensor frame: R(theta)^T
            th = np.asarray(roll_rad, dtype=float)
            ct, st = np.cos(th), np.sin(th)
            fx, fy = ct * fx + st * fy, -st * fx + ct * fy
            mx, my = ct * mx + st * my, -st * mx + ct * my
        w[:, 0] -= fx
        w[:, 1] -= fy
        w[:, 3] -= mx
        w[:, 4] -= my
        # a dropped template row where it acts leaves the whole sample unusable
        w[np.isnan(ry) | np.isnan(rx)] = np.nan
        return w

    def tip_m(self, needle: Needle, plane: str = "y") -> NDArray:
        """Tip deflection by the template force alone: ``R z_g² (3L - z_g) / (6 EI)``."""
        r, zg = self.plane_force(plane)
        return r * point_load_response("deflection", zg, needle.length_m) / (
            needle.flexural_rigidity_nm2
        )

    def deflection_m(
        self, needle: Needle, z_m: ArrayLike, plane: str = "y", index: int | None = None
    ) -> NDArray:
        """Deflection by the template force alone at positions ``z_m``.

        ``index`` None: every sample, shape ``(N,) + z.shape`` (a grid shared
        by all samples, or per-sample positions ``(N, Z)``); an ``index``:
        that sample only, shape ``z.shape``.
        """
        r, zg = self.plane_force(plane)
        z = np.asarray(z_m, dtype=float)
        if index is not None:
            r, zg = r[index], zg[index]
        elif z.ndim >= 1:
            r, zg = r[:, None], zg[:, None]
        return r * point_load_response("deflection", zg, z) / needle.flexural_rigidity_nm2


def template_reaction(
    needle: Needle,
    depth_m: ArrayLike,
    gap_m: float | None,
    template_force: ArrayLike | None,
) -> TemplateReaction | None:
    """The template step of every force/torque estimator.

    Parameters
    ----------
    needle : Needle
    depth_m : (N,) inserted length per F/T sample.
    gap_m : float or None
        ``template_gap_m`` of the trial; None: no template (returns None, the
        format-1.0 computation is untouched).
    template_force : (N, 2) or None
        ``ft/template_force`` (world ``[F_x, F_y]`` on the needle, N).

    Returns
    -------
    TemplateReaction or None
        None without a template (or an unsensed one that never acts on the
        free needle, ``z_g <= 0`` throughout).

    Raises
    ------
    UnidentifiableError
        A template that acts (``z_g > 0`` at some sample) without a measured
        force: the base force/torque cannot determine the tissue loads.
    DataError
        ``template_force`` of the wrong shape.
    """
    if gap_m is None:
        return None
    zg = template_position_m(needle.length_m, depth_m, gap_m)
    if template_force is None:
        if np.isfinite(zg).any():
            raise UnidentifiableError(UNSENSED_REASON)
        return None  # a template that never reaches the free needle changes nothing
    f = np.asarray(template_force, dtype=float)
    if f.shape != zg.shape + (2,):
        raise DataError(f"template_force must have shape {zg.shape + (2,)}, got {f.shape}")
    return TemplateReaction(gap_m=float(gap_m), position_m=zg, force_n=f)
