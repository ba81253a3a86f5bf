"""The state layout: one owner of what each state column is.

A layout is a list of :class:`Entry` (one per state column, in column order),
built from a :class:`~needlefuse.fusion.FilterConfig`, the number of planes
and whether a grid template is in the state.  Everything the rest of the
package needs about the columns is derived here: the names, the kernels'
column table (kind, power, plane), the prior, the process noise, and named
slices (the loads of each plane, the biases, the template).

Order (the kernels, the pins and the online/batch equality rely on it):
the loads of y (polynomial powers ``0..order``, then the tip load), with two
planes the loads of x (the same kinds), then the sensor biases (Fy, Mx; two
planes also Fx, My), then (two planes, a template) the template's moment of
y and of x.

A new kind of state is one entry here (its kind, prior and noise, in
:func:`layout_of`) plus its row in the kernels' measurement rows
(``fusion/_kernels.py``: a new ``COL_*`` constant and its case in
``_ft_rows`` / ``_ft_rows2`` / ``_shape_row``).  An Fz bias also needs the
Fz channel, which the filter does not read today: its sample columns
(packed for both paths by ``fusion/_step.pack``) and its update in
``_steps`` (docs/fusion.md, "Adding a state kind").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import _kernels as K

if TYPE_CHECKING:
    from ._config import FilterConfig

__all__ = ["Entry", "Layout", "layout_of"]


@dataclass(frozen=True)
class Entry:
    """One state column: its name, kernel kind (``K.COL_*``), power (polynomial
    loads), plane (``K.PLANE_*``), prior 1-sigma, and random-walk variances per
    metre of insertion, per second and per radian of roll."""

    name: str
    kind: int
    power: int
    plane: int
    prior_sigma: float
    q_per_m: float
    q_per_s: float
    q_per_rad: float
    group: str  # "loads", "bias" or "template"


@dataclass(frozen=True)
class Layout:
    """The columns of one filter (:func:`layout_of`)."""

    entries: tuple[Entry, ...]
    planes: int

    @property
    def n(self) -> int:
        return len(self.entries)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entries)

    def cols(self) -> NDArray:
        """The kernels' ``(3, n)`` int64 table: kind, power, plane."""
        return np.array([[e.kind for e in self.entries], [e.power for e in self.entries],
                         [e.plane for e in self.entries]], dtype=np.int64)

    def prior(self) -> tuple[NDArray, NDArray]:
        """Prior mean (zero) and diagonal covariance."""
        sig = [e.prior_sigma for e in self.entries]
        return np.zeros(len(sig)), np.diag(np.square(sig))

    def process_noise(self) -> NDArray:
        """``(2, n)`` per metre and per second (one plane); ``(3, n)`` with per radian (two)."""
        rows = [[e.q_per_m for e in self.entries], [e.q_per_s for e in self.entries]]
        if self.planes == 2:
            rows.append([e.q_per_rad for e in self.entries])
        return np.array(rows, dtype=float)

    def indices(self, group: str, plane: int | None = None) -> NDArray:
        """Columns of ``group`` ("loads", "bias", "template"), of one plane if given."""
        return np.array([i for i, e in enumerate(self.entries)
                         if e.group == group and (plane is None or e.plane == plane)], dtype=np.int64)


def _loads(cfg: FilterConfig, plane: int, suffix: str, planes: int) -> list[Entry]:
    per_m_q = cfg.rw_q_n_per_m_per_sqrt_m**2
    out = [Entry(f"q{i}_n_per_m{suffix}", K.COL_POLY, i, plane, cfg.prior_sigma_q_n_per_m, per_m_q,
                 per_m_q * cfg.rw_time_fraction, cfg.rw_q_n_per_m_per_sqrt_rad**2, "loads")
           for i in range(cfg.order + 1)]
    if cfg.tip_load:
        kind = K.COL_TIP_NEEDLE if planes == 2 and cfg.tip_in_needle_frame else K.COL_TIP
        per_m_t = cfg.rw_tip_n_per_sqrt_m**2
        out.append(Entry(f"tip_n{suffix}", kind, 0, plane, cfg.prior_sigma_tip_n, per_m_t,
                         per_m_t * cfg.rw_time_fraction, cfg.rw_tip_n_per_sqrt_rad**2, "loads"))
    return out


def _biases(cfg: FilterConfig, planes: int) -> list[Entry]:
    if not cfg.bias_states:
        return []
    fy_s, mx_s = cfg.rw_bias_fy_n_per_sqrt_s**2, cfg.rw_bias_mx_nm_per_sqrt_s**2
    # the x pair of a sensor as its y pair (the same gauges); biases do not move with depth or roll
    pairs = [("bias_fy_n", K.COL_BIAS_FY, K.PLANE_Y, cfg.prior_sigma_bias_fy_n, fy_s),
             ("bias_mx_nm", K.COL_BIAS_MX, K.PLANE_Y, cfg.prior_sigma_bias_mx_nm, mx_s)]
    if planes == 2:
        pairs += [("bias_fx_n", K.COL_BIAS_FX, K.PLANE_X, cfg.prior_sigma_bias_fy_n, fy_s),
                  ("bias_my_nm", K.COL_BIAS_MY, K.PLANE_X, cfg.prior_sigma_bias_mx_nm, mx_s)]
    return [Entry(name, kind, 0, plane, sig, 0.0, q_s, 0.0, "bias") for name, kind, plane, sig, q_s in pairs]


def _template(cfg: FilterConfig) -> list[Entry]:
    q_m = cfg.rw_template_nm_per_sqrt_m**2
    return [Entry(f"template_nm_{p}", K.COL_TEMPLATE, 0, plane, cfg.prior_sigma_template_nm, q_m,
                  q_m * cfg.rw_time_fraction, 0.0, "template")
            for p, plane in (("y", K.PLANE_Y), ("x", K.PLANE_X))]


def layout_of(cfg: FilterConfig, planes: int = 1, template: bool = False) -> Layout:
    """The layout of a filter with ``cfg``'s loads and biases, ``planes`` (1: the y
    plane's planar filter; 2: both) and (two planes) the template's reaction."""
    if planes == 1:
        entries = _loads(cfg, K.PLANE_Y, "", 1) + _biases(cfg, 1)
    else:
        entries = _loads(cfg, K.PLANE_Y, "_y", 2) + _loads(cfg, K.PLANE_X, "_x", 2) + _biases(cfg, 2)
        if template:
            entries += _template(cfg)
    return Layout(tuple(entries), int(planes))
