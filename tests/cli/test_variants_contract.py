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


@pytest.fixture(scope="module")
def rolled_trial(tmp_path_factory):
    """A hand-written format-1.1 trial: roll with a 180-degree flip, x references, x detections."""
    from _rotation import hand_trial, write_hand_log

    from needlefuse.data import read_log

    path = write_hand_log(tmp_path_factory.mktemp("roll") / "r.h5",
                          [hand_trial("t1", "gel", seed=7, flips_m=(0.05,), n=400)])
    log = read_log(path)
    return log.needle, log.trials["t1"]


def _extra_roll(trial: Trial, phi: float) -> Trial:
    """The same insertion seen by a sensor turned by a further phi: the wrench
    rotated by -phi into the new sensor frame, the roll increased by phi."""
    w = np.array(trial.ft.wrench)
    c, s = np.cos(phi), np.sin(phi)
    out = w.copy()
    out[:, 0], out[:, 1] = c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1]
    out[:, 3], out[:, 4] = c * w[:, 3] + s * w[:, 4], -s * w[:, 3] + c * w[:, 4]
    ft = dataclasses.replace(trial.ft, wrench=out, roll_rad=trial.ft.roll_rad + phi)
    return dataclasses.replace(trial, ft=ft)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_contract_with_roll(name, rolled_trial):
    """Format 1.1: world-frame estimates, whatever the sensor's roll; both planes
    from the closed forms."""
    needle, trial = rolled_trial
    v = VARIANTS[name]
    est = v.run(needle, trial)
    n = len(trial.ft)
    assert est.tip_m.shape == (n,)
    valid = trial.ft.valid & (trial.ft.depth_m >= 0.005)
    assert np.isfinite(est.tip_m[valid]).all() and np.isnan(est.tip_m[~trial.ft.valid]).all()
    # the y tip follows the world-frame truth (a few mm, one sign) through the flip
    truth_end = 2.7e-3  # tests/_rotation.py's load gives ~2.7 mm at the end
    assert est.tip_m[valid][-1] == pytest.approx(truth_end, rel=0.25)
    if name.startswith("model"):
        assert est.tip_x_m is not None and est.params_x is not None
        assert est.tip_x_m.shape == (n,) and np.isfinite(est.tip_x_m[valid]).all()
    if est.tip_x_m is not None:
        assert est.tip_x_m.shape == (n,)
        if est.tip_x_sigma_m is not None:
            assert (est.tip_x_sigma_m[np.isfinite(est.tip_x_m)] > 0).all()
    # a further constant roll of the sensor changes nothing in the world frame
    turned = v.run(needle, _extra_roll(trial, 2.1))
    # closed forms: exactly; the two-plane filter keeps the sensor's biases and
    # per-channel noise (measured from each channel's first samples) in the sensor
    # frame, so a turned sensor changes its noise estimates slightly: a few
    # hundredths of a mm (docs/fusion.md; exact there with noise_window=0)
    tol = {"rtol": 1e-7, "atol": 1e-12} if name.startswith("model") else {"rtol": 0, "atol": 6e-5}
    np.testing.assert_allclose(turned.tip_m, est.tip_m, **tol)
    if est.tip_x_m is not None:
        np.testing.assert_allclose(turned.tip_x_m, est.tip_x_m, **tol)
