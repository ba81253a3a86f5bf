"""Estimator variants by their spec names (evaluation.md), behind one contract.

Every variant takes a needle and a trial and returns a :class:`TrialEstimate`
with one row per force/torque sample (NaN where the variant gives no
estimate: dropped samples, depths below the model's minimum).  The shared
contract test (``tests/cli/test_variants_contract.py``) runs over every entry
of :data:`VARIANTS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from needlefuse.data import Trial
from needlefuse.fusion import VARIANT_CONFIGS, filter_insertion
from needlefuse.model import (
    PAPER_MODELS,
    ClosedFormEstimator,
    LoadModel,
    Needle,
    base_loads,
)

__all__ = ["TrialEstimate", "Variant", "VARIANTS", "get_variant", "variant_names"]


@dataclass(frozen=True, eq=False)
class TrialEstimate:
    """A variant's output for one trial, aligned with the trial's ``ft`` samples.

    Attributes
    ----------
    time_s, depth_m : (N,) arrays, copied from the trial's ft stream.
    tip_m : (N,) estimated tip deflection, NaN where there is none.
    tip_sigma_m : (N,) 1-sigma of ``tip_m`` for variants that report one, else None.
    params : (N, k) load magnitudes of ``load_model``.
    final_cov : (k, k) covariance of the last estimate's parameters, or None.
    """

    time_s: NDArray
    depth_m: NDArray
    tip_m: NDArray
    params: NDArray
    load_model: LoadModel
    tip_sigma_m: NDArray | None = None
    final_cov: NDArray | None = None

    @property
    def last_valid(self) -> int | None:
        """Index of the last sample with an estimate, or None."""
        idx = np.flatnonzero(np.isfinite(self.tip_m))
        return int(idx[-1]) if idx.size else None

    def shape_at(self, needle: Needle, index: int, z_m: NDArray) -> NDArray:
        """Estimated deflection at ``z_m`` for sample ``index``."""
        g = self.load_model.shape_map(needle, self.depth_m[index], z_m)
        return g @ self.params[index]


@dataclass(frozen=True)
class Variant:
    """One estimator variant.

    ``run(needle, trial) -> TrialEstimate``.  ``causal`` means an estimate at
    time ``t`` uses only data available at ``t``; ``reports_uncertainty`` means
    ``tip_sigma_m`` is filled.
    """

    name: str
    description: str
    run: Callable[[Needle, Trial], TrialEstimate]
    reports_uncertainty: bool = False
    causal: bool = True
    uses_ultrasound: bool = False


def _closed_form(name: str) -> Callable[[Needle, Trial], TrialEstimate]:
    model = PAPER_MODELS[name]

    def run(needle: Needle, trial: Trial) -> TrialEstimate:
        est = ClosedFormEstimator(needle, model)
        f_b, m_b = base_loads(trial.ft.wrench, needle.clamp_offset_m)
        e = est.estimate(trial.ft.depth_m, f_b, m_b)
        return TrialEstimate(
            time_s=trial.ft.time_s,
            depth_m=trial.ft.depth_m,
            tip_m=e.tip_m,
            params=e.params,
            load_model=model,
        )

    return run


VARIANTS: dict[str, Variant] = {
    "model1": Variant(
        "model1",
        "paper Model 1: uniform load reduced to a point load at its centroid + tip load",
        _closed_form("model1"),
    ),
    "model2": Variant(
        "model2", "paper Model 2: uniform distributed load + tip load", _closed_form("model2")
    ),
    "model3": Variant(
        "model3", "paper Model 3: uniform + triangular distributed load", _closed_form("model3")
    ),
}


def _kalman(name: str, *, smooth: bool = False) -> Callable[[Needle, Trial], TrialEstimate]:
    base = "kf-us" if name.startswith("kf-us") else "kf"

    def run(needle: Needle, trial: Trial) -> TrialEstimate:
        cfg = VARIANT_CONFIGS[base]
        us = trial.us if cfg.use_ultrasound else None
        kwargs = {}
        if us is not None and len(us):
            kwargs = dict(
                us_time_s=us.time_s,
                us_z_m=us.z_m,
                us_deflection_m=us.deflection_m,
                us_sigma_m=us.sigma_m,
                us_available_time_s=us.available_time_s,
            )
        res = filter_insertion(
            needle, trial.ft.time_s, trial.ft.depth_m, trial.ft.wrench,
            config=cfg, smooth=smooth, **kwargs,
        )
        return TrialEstimate(
            time_s=trial.ft.time_s,
            depth_m=trial.ft.depth_m,
            tip_m=res.tip_m,
            tip_sigma_m=res.tip_sigma_m,
            params=res.params,
            load_model=res.load_model,
            final_cov=res.final_cov,
        )

    return run


VARIANTS.update(
    {
        "kf": Variant(
            "kf", "Kalman filter over load parameters, force/torque only (online)",
            _kalman("kf"), reports_uncertainty=True,
        ),
        "kf-us": Variant(
            "kf-us", "the same filter with ultrasound fused in (online, latency-aware replay)",
            _kalman("kf-us"), reports_uncertainty=True, uses_ultrasound=True,
        ),
        "kf-us-smoothed": Variant(
            "kf-us-smoothed", "kf-us followed by a Rauch-Tung-Striebel smoother (offline)",
            _kalman("kf-us-smoothed", smooth=True), reports_uncertainty=True, causal=False,
            uses_ultrasound=True,
        ),
    }
)


def variant_names() -> list[str]:
    return list(VARIANTS)


def get_variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(
            f"unknown estimator variant {name!r}; expected one of {', '.join(VARIANTS)}"
        ) from None
