"""The one result type of a whole-insertion (batch) estimate, for every variant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._loads import LoadModel
from ._needle import Needle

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
    tip_x_m, tip_x_sigma_m, params_x : (N,), (N,), (N, k) the x plane's tip
        deflection, its 1-sigma and load magnitudes (format 1.1), or None.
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

    def __len__(self) -> int:
        return int(self.tip_m.shape[0])

    @property
    def last_valid(self) -> int | None:
        """Index of the last sample with an estimate, or None."""
        idx = np.flatnonzero(np.isfinite(self.tip_m))
        return int(idx[-1]) if idx.size else None

    def shape_at(self, needle: Needle, index: int, z_m: NDArray) -> NDArray:
        """Estimated deflection (m) at positions ``z_m`` for sample ``index``."""
        if self.depth_m is None:
            raise ValueError("this estimate carries no depths; pass z_m to the estimator instead")
        g = self.load_model.shape_map(needle, self.depth_m[index], z_m)
        return g @ self.params[index]
