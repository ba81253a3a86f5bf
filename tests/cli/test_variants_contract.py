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


# --- template data (format 1.1, grid template): sensed and unsensed ------------------------------

def _cut_any(trial: Trial, t_end: float) -> Trial:
    """``_cut`` for a trial with any 1.1 content: every per-sample array of the F/T
    stream and every per-detection array of the ultrasound stream truncated."""
    k = int(np.searchsorted(trial.ft.time_s, t_end, side="right"))
    n = len(trial.ft)
    ft = dataclasses.replace(trial.ft, **{
        f.name: getattr(trial.ft, f.name)[:k] for f in dataclasses.fields(trial.ft)
        if isinstance(getattr(trial.ft, f.name), np.ndarray) and len(getattr(trial.ft, f.name)) == n})
    us = trial.us
    if us is not None:
        keep = us.available_s <= t_end
        m = len(us)
        us = dataclasses.replace(us, **{
            f.name: getattr(us, f.name)[keep] for f in dataclasses.fields(us)
            if isinstance(getattr(us, f.name), np.ndarray) and len(getattr(us, f.name)) == m})
    return dataclasses.replace(trial, ft=ft, us=us)


@pytest.fixture(scope="module")
def template_logs(tmp_path_factory):
    """One hand-written template trial (tests/_template_logs.py: independent beam
    integrals, template reaction from u(z_g) = 0, roll 0.4 rad with a flip at 70 mm),
    written with and without ft/template_force; the same trial with a template
    that never reaches the free needle (gap > L), and without a template."""
    from _template_logs import template_trial, write_template_log

    from needlefuse.data import read_log

    d = tmp_path_factory.mktemp("tpl-contract")
    tr = template_trial("t1", "gel", seed=11, roll0=0.4, flip_at=0.07, n=400, dropped_template=(50, 300))
    far = template_trial("t1", "gel", seed=12, gap=0.2, n=300, dropped_template=())
    logs = {
        "sensed": read_log(write_template_log(d / "sensed.h5", [tr])),
        "unsensed": read_log(write_template_log(d / "unsensed.h5", [tr], sensed=False)),
        "far": read_log(write_template_log(d / "far.h5", [far], sensed=False)),
    }
    return tr, logs


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_contract_with_sensed_template(name, template_logs):
    """Sensed template: every variant estimates both planes, NaN exactly where the
    wrench or (closed forms, while the template acts) its measured force is missing, near the
    log's exact deflection; deterministic, causal where it says so, invariant to a
    further constant sensor roll, ultrasound changing exactly the variants using it."""
    tr, logs = template_logs
    needle, trial = logs["sensed"].needle, logs["sensed"].trials["t1"]
    v = VARIANTS[name]
    est = v.run(needle, trial)
    n = len(trial.ft)
    assert est.tip_m.shape == est.time_s.shape == (n,)
    assert est.tip_x_m is not None and est.tip_x_m.shape == (n,)
    # the template acts at rows 50 and 300 (z_g = L - b - gap > 0 there), where its force is dropped
    zg = needle.length_m - trial.ft.depth_m - tr.gap_m
    assert zg[50] > 0 and zg[300] > 0
    missing = np.zeros(n, bool)
    # the dropped wrench row, and for the closed forms the two dropped template rows
    # (they cannot subtract an unknown force); a filter carries the template's
    # reaction in its state, so a dropped reading is just a sample without that
    # measurement and still has an estimate
    missing[[9] if v.tuned_as else [9, 50, 300]] = True
    usable = ~missing & (trial.ft.depth_m >= 0.005)
    assert np.isnan(est.tip_m[missing]).all() and np.isnan(est.tip_x_m[missing]).all()
    assert np.isfinite(est.tip_m[usable]).all() and np.isfinite(est.tip_x_m[usable]).all()
    if v.reports_uncertainty:
        assert (est.tip_sigma_m[usable] > 0).all()
        if est.tip_x_sigma_m is not None:
            assert (est.tip_x_sigma_m[usable] > 0).all()
    # near the truth: the log's reference is the exact beam deflection (+ 30 um noise);
    # the deflection reaches ~1.4 mm in y, the closed forms' model error is ~0.2 mm MAE
    ok = np.isfinite(est.tip_m)
    for tip, ref in ((est.tip_m, tr.ref_y_m), (est.tip_x_m, tr.ref_x_m)):
        err = np.interp(tr.ref_time_s, est.time_s[ok], tip[ok]) - ref
        assert np.mean(np.abs(err)) < 0.3e-3
    np.testing.assert_array_equal(v.run(needle, trial).tip_m, est.tip_m)
    t_cut = float(trial.ft.time_s[n // 2])
    early = v.run(needle, _cut_any(trial, t_cut))
    m = len(early.tip_m)
    if v.causal:
        np.testing.assert_array_equal(early.tip_m, est.tip_m[:m])
        np.testing.assert_array_equal(early.tip_x_m, est.tip_x_m[:m])
    else:
        assert not np.allclose(early.tip_m, est.tip_m[:m], equal_nan=True)
    no_us = v.run(needle, dataclasses.replace(trial, us=None))
    assert np.array_equal(no_us.tip_m, est.tip_m, equal_nan=True) != v.uses_ultrasound
    # the template force is logged in W: turning the sensor further changes nothing
    turned = v.run(needle, _extra_roll(trial, 2.1))
    tol = {"rtol": 1e-7, "atol": 1e-12} if name.startswith("model") else {"rtol": 0, "atol": 6e-5}
    np.testing.assert_allclose(turned.tip_m, est.tip_m, **tol)
    np.testing.assert_allclose(turned.tip_x_m, est.tip_x_m, **tol)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_contract_with_unsensed_template(name, template_logs):
    """Without ft/template_force the base wrench does not determine the tissue
    loads: a variant either refuses the trial (UnidentifiableError with a reason
    naming the template) or, if it can resolve the template another way (ultrasound
    beyond it), meets the sensed contract's accuracy."""
    from needlefuse.model import UnidentifiableError

    tr, logs = template_logs
    needle, trial = logs["unsensed"].needle, logs["unsensed"].trials["t1"]
    v = VARIANTS[name]
    try:
        est = v.run(needle, trial)
    except UnidentifiableError as err:
        assert "template" in str(err)
        if not v.uses_ultrasound:
            # force/torque alone: the spec's reason, pointing at what would help
            assert "ultrasound" in str(err)
        return
    assert v.uses_ultrasound, "a force/torque-only variant cannot resolve an unsensed template"
    ok = np.isfinite(est.tip_m)
    err = np.interp(tr.ref_time_s, est.time_s[ok], est.tip_m[ok]) - tr.ref_y_m
    assert np.mean(np.abs(err)) < 0.3e-3


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_contract_template_that_never_acts(name, template_logs):
    """A template that never reaches the free needle (gap > L, no force logged) gives
    exactly the estimates of the same trial without a template."""
    _, logs = template_logs
    needle, trial = logs["far"].needle, logs["far"].trials["t1"]
    assert (needle.length_m - trial.ft.depth_m - trial.template_gap_m <= 0).all()
    v = VARIANTS[name]
    est = v.run(needle, trial)
    plain = v.run(needle, dataclasses.replace(trial, template_gap_m=None))
    np.testing.assert_array_equal(est.tip_m, plain.tip_m)
    np.testing.assert_array_equal(est.tip_x_m, plain.tip_x_m)
    if v.reports_uncertainty:
        np.testing.assert_array_equal(est.tip_sigma_m, plain.tip_sigma_m)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_variant_judged_run_is_the_run_and_kfs_figure_is_its_prediction_nis(name):
    """``run_judged`` (what evaluate calls) gives the run's estimate bit for bit, and a
    consistency figure exactly for a filter that does not fuse the trial's detections: the
    NIS of each detection against its prediction, as ``detection_predictions`` computes it
    in a pass of its own."""
    from needlefuse.cli.evaluation._variants import filter_planes, run_judged
    from needlefuse.fusion import VARIANT_CONFIGS, detection_predictions

    v = VARIANTS[name]
    est, nis = run_judged(name, NEEDLE, TRIAL)
    plain = v.run(NEEDLE, TRIAL)
    for field in ("tip_m", "tip_sigma_m", "params", "tip_x_m"):
        a, b = getattr(est, field), getattr(plain, field)
        assert (a is None) == (b is None), field
        if a is not None:
            np.testing.assert_array_equal(a, b, err_msg=field)
    assert est.counts == plain.counts
    if v.tuned_as is None or v.uses_ultrasound:
        assert nis is None
    else:
        pred = detection_predictions(NEEDLE, TRIAL.ft, TRIAL.us, config=VARIANT_CONFIGS[v.tuned_as],
                                     planes=filter_planes(TRIAL), template_gap_m=TRIAL.template_gap_m)
        assert len(nis) == len(TRIAL.us) > 0
        np.testing.assert_array_equal(nis, pred.nis())
        # without detections there is nothing to judge by
        assert run_judged(name, NEEDLE, dataclasses.replace(TRIAL, us=None))[1] is None
