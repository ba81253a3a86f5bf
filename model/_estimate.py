"""The one result type of a whole-insertion (batch) estimate, for every variant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._loads import LoadModel
from ._needle import Needle
from ._template import TemplateReaction

__all__ = ["TrialEstimate"]


@dataclass(frozen=True, eq=False)
class TrialEstimate:
    """An estimator's output over an insertion, one row per force/torque sample.

    Closed forms (:class:`~needlefuse.model.ClosedFormEstimator`), the Kalman
    filter (:func:`needlefuse.fusion.filter_insertion`) and the evaluation's
    variants all return this type; NaN marks samples without an estimate
    (dropped rows, depths below the model's minimum).  Per-sample online
    estimates are :class:`needlefuse.fusion.Estimate`.

    Attributes
    ----------
    tip_m : (N,) tip deflection (m).
    params : (N, k) load magnitudes of ``load_model`` (N/m, N).
    load_model : LoadModel
    time_s, depth_m : (N,) the samples' times and depths, or None when the
        estimator was given depths only.
    tip_sigma_m : (N,) 1-sigma of ``tip_m`` for estimators that report one.
    final_cov : (k', k') covariance of the final state (loads first), or None.
    shape_m : (N, Z) deflection at requested positions, or None.
    state : (N, n) full filter state (loads, then any tip load and biases).
    state_names : names of the ``state`` columns, with units.
    us_used : (K,) bool per ultrasound detection (input order): passed the gate.
    us_nis : (K,) normalised innovation squared of each detection.
    counts : what the estimator's safeguards did, by outcome (the filter's
        force/torque samples: used, rejected by its innovation gate,
        implausible, ...), or None.
    tip_x_m : (N,) tip deflection in the world ``x`` plane (m), or None when
        the estimator gives only the ``y`` plane.  ``tip_m``, ``params``,
        ``tip_sigma_m`` and ``shape_m`` always mean the ``y`` plane (world frame).
    tip_x_sigma_m : (N,) 1-sigma of ``tip_x_m``, or None.
    params_x : (N, k) load magnitudes of ``load_model`` in the ``x`` plane, or None.
    shape_x_m : (N, Z) ``x`` deflection at requested positions, or None.
    template : the grid template's measured reaction (format 1.1), or None.
        ``tip_m``, ``tip_x_m`` and the shapes already include its bending;
        ``params``/``params_x`` are the tissue loads alone.
    """

    tip_m: NDArray
    params: NDArray
    load_model: LoadModel
    time_s: NDArray | None = None
    depth_m: NDArray | None = None
    tip_sigma_m: NDArray | None = None
    final_cov: NDArray | None = None
    shape_m: NDArray | None = None
    state: NDArray | None = None
    state_names: tuple[str, ...] = ()
    us_used: NDArray | None = None
    us_nis: NDArray | None = None
    counts: dict[str, int] | None = None
    tip_x_m: NDArray | None = None
    tip_x_sigma_m: NDArray | None = None
    params_x: NDArray | None = None
    shape_x_m: NDArray | None = None
    template: TemplateReaction | None = None

    def __len__(self) -> int:
        return int(self.tip_m.shape[0])

    @property
    def last_valid(self) -> int | None:
        """Index of the last sample with an estimate, or None."""
        idx = np.flatnonzero(np.isfinite(self.tip_m))
        return int(idx[-1]) if idx.size else None

    @property
    def has_x(self) -> bool:
        """Whether the estimate covers the ``x`` plane too (``tip_x_m`` is set)."""
        return self.tip_x_m is not None

    def shape_at(self, needle: Needle, index: int, z_m: NDArray, plane: str = "y") -> NDArray:
        """Estimated deflection (m) at positions ``z_m`` for sample ``index``.

        ``plane="x"`` gives the ``x`` plane from ``params_x`` (ValueError when
        the estimate has none).
        """
        if self.depth_m is None:
            raise ValueError("this estimate carries no depths; pass z_m to the estimator instead")
        if plane not in ("y", "x"):
            raise ValueError(f"plane must be 'y' or 'x', got {plane!r}")
        params = self.params if plane == "y" else self.params_x
        if params is None:
            raise ValueError("this estimate has no x-plane load parameters (params_x)")
        g = self.load_model.shape_map(needle, self.depth_m[index], z_m)
        u = g @ params[index]
        if self.template is not None:  # the template's own bending (tissue loads are in params)
            u = u + self.template.deflection_m(needle, z_m, plane, index=index)
        return u
