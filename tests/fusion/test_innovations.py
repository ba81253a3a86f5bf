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
