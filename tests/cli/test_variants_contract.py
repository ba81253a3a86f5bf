"""One contract, run over every estimator variant (scikit-learn style)."""

import dataclasses

import numpy as np
import pytest

from needlefuse.cli.evaluation import VARIANTS
from needlefuse.data import ForceTorqueStream, InsertionProtocol, Trial, simulate_log

LOG = simulate_log("gelatin-160", n_trials=1, seed=4, protocol=InsertionProtocol(final_depth_m=0.05))
NEEDLE = LOG.needle
TRIAL = LOG.trials["t1"]


def _cut(trial: Trial, t_end: float) -> Trial:
    """The same trial, with every stream ending at t_end (as seen online at t_end)."""
    k = int(np.searchsorted(trial.ft.time_s, t_end, side="right"))
    ft = ForceTorqueStream(trial.ft.time_s[:k], trial.ft.depth_m[:k], trial.ft.wrench[:k])
    us = trial.us
    keep = us.available_s <= t_end
    us = dataclasses.replace(
        us, time_s=us.time_s[keep], z_m=us.z_m[keep], deflection_m=us.deflection_m[keep],
        sigma_m=None if us.sigma_m is None else us.sigma_m[keep],
        available_time_s=None if us.available_time_s is None else us.available_time_s[keep],
    )
    return dataclasses.replace(trial, ft=ft, us=us)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_contract(name):
    v = VARIANTS[name]
    assert v.name == name and v.description
    est = v.run(NEEDLE, TRIAL)
    n = len(TRIAL.ft)
    # one row per force/torque sample, in SI, NaN exactly where there is no estimate
    assert est.time_s.shape == est.depth_m.shape == est.tip_m.shape == (n,)
    assert est.params.shape == (n, est.load_model.n_params)
    dropped = ~TRIAL.ft.valid
    assert dropped.any()  # the simulated trial has dropped rows, so this is checked
    assert np.isnan(est.tip_m[dropped]).all()
    assert np.isfinite(est.tip_m[~dropped & (TRIAL.ft.depth_m >= 0.005)]).all()
    assert np.nanmax(np.abs(est.tip_m)) < 0.05  # metres, a few mm here
    # an uncertainty exactly for the variants that say they report one
    assert (est.tip_sigma_m is not None) == v.reports_uncertainty
    if v.reports_uncertainty:
        assert (est.tip_sigma_m[np.isfinite(est.tip_m)] > 0).all()
    # deterministic
    np.testing.assert_array_equal(v.run(NEEDLE, TRIAL).tip_m, est.tip_m)
    # causal variants: the estimate at t uses only data available at t
    t_cut = float(TRIAL.ft.time_s[len(TRIAL.ft) // 2])
    early = v.run(NEEDLE, _cut(TRIAL, t_cut))
    m = len(early.tip_m)
    if v.causal:
        np.testing.assert_array_equal(early.tip_m, est.tip_m[:m])
    else:
        assert not np.allclose(early.tip_m, est.tip_m[:m], equal_nan=True)
    # ultrasound changes exactly the variants that use it
    no_us = v.run(NEEDLE, dataclasses.replace(TRIAL, us=None))
    same = np.array_equal(no_us.tip_m, est.tip_m, equal_nan=True)
    assert same != v.uses_ultrasound
