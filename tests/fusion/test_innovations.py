"""kf's detection predictions (fusion/_innovations.py), computed for all detections at once,
against a per-detection reference built from the public estimate alone."""

import numpy as np
import pytest

from needlefuse.fusion import VARIANT_CONFIGS, detection_predictions, run_filter
from needlefuse.fusion._filter import load_model_of
from needlefuse.model import ForceTorqueStream, UltrasoundStream
from tests._synthetic import NEEDLE, synthetic


@pytest.mark.parametrize("error_model", [True, False])
def test_kf_residuals_are_the_detection_minus_the_estimate_at_its_acquisition_sample(error_model):
    t, b, w, u, _ = synthetic(n=3000, seed=6)
    cfg = VARIANT_CONFIGS["kf"]
    if not error_model:
        cfg = cfg.with_(sigma_includes_tip_load=False, sigma_includes_bias=False)
    assert cfg.has_error_model == error_model
    us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"],
                          u["us_available_time_s"])
    ft = ForceTorqueStream(t, b, w)
    pred = detection_predictions(NEEDLE, ft, us, config=cfg)
    est = run_filter(NEEDLE, ft, None, config=cfg).estimate
    model = load_model_of(cfg)
    ref = np.full(len(us), np.nan)
    for j in range(len(us)):  # the reference, one detection at a time
        k = int(np.searchsorted(t, us.time_s[j], side="right")) - 1
        if k < 0 or not np.isfinite(est.tip_m[k]):
            continue
        depth = float(np.interp(us.time_s[j], t, b))
        g = model.shape_map(NEEDLE, depth, np.array([us.z_m[j]]))[0]
        ref[j] = us.deflection_m[j] - g @ est.state[k, : g.size]
    np.testing.assert_array_equal(np.isnan(pred.residual_m), np.isnan(ref))
    ok = np.isfinite(ref)
    assert ok.sum() > 50
    np.testing.assert_allclose(pred.residual_m[ok], ref[ok], rtol=1e-9, atol=1e-15)
    r = u["us_sigma_m"] ** 2 + cfg.us_model_sigma_m**2
    assert (pred.variance_m2[ok] > r[ok]).all() and np.isfinite(pred.variance_m2[ok]).all()


def _fields(run):
    e = run.estimate
    out = [e.tip_m, e.tip_sigma_m, e.state, run.ft_nis, run.sigma_scale]
    return out + [a for a in (e.tip_x_m, e.tip_x_sigma_m) if a is not None]


@pytest.mark.parametrize("case", ["planar", "planar-no-error-model", "two-planes", "template"])
def test_filter_with_predictions_is_run_filter_and_detection_predictions_bit_for_bit(case):
    from needlefuse.fusion import filter_with_predictions
    from tests._synthetic import synthetic3d
    from tests._template_logs import template_trial

    cfg, planes, gap = VARIANT_CONFIGS["kf"], None, None
    if case == "template":
        tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)
        ft = ForceTorqueStream(tr.time_s, tr.depth_m, tr.wrench, roll_rad=tr.roll_rad,
                               template_force=tr.template_force)
        u = tr.us
        us = UltrasoundStream(u["time_s"], u["z_m"], u["deflection_m"], u["sigma_m"], u["time_s"] + 0.07)
        planes, gap = 2, 0.02
    elif case == "two-planes":
        d = synthetic3d(n=3000, seed=3, roll0=0.3)
        u = d["us"]
        ft = ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=d["roll"])
        us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"],
                              u["us_available_time_s"], deflection_x_m=u["us_deflection_x_m"])
        planes = 2
    else:
        t, b, w, u, _ = synthetic(n=3000, seed=6)
        ft = ForceTorqueStream(t, b, w)
        us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"],
                              u["us_available_time_s"])
        if case == "planar-no-error-model":
            cfg = cfg.with_(sigma_includes_tip_load=False, sigma_includes_bias=False)
    run, pred = filter_with_predictions(NEEDLE, ft, us, config=cfg, planes=planes, template_gap_m=gap)
    ref_run = run_filter(NEEDLE, ft, None, config=cfg, planes=planes, template_gap_m=gap)
    ref_pred = detection_predictions(NEEDLE, ft, us, config=cfg, planes=planes, template_gap_m=gap)
    for a, b in zip(_fields(run), _fields(ref_run), strict=True):
        np.testing.assert_array_equal(a, b)
    assert run.ft_summary() == ref_run.ft_summary()
    for f in ("residual_m", "variance_m2", "residual_x_m", "variance_x_m2"):
        np.testing.assert_array_equal(getattr(pred, f), getattr(ref_pred, f))
    assert np.isfinite(pred.nis()).sum() > 10
