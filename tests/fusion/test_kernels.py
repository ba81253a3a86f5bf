"""The event kernels (fusion/_kernels.py): each detection is applied exactly once.

A detection acquired before the first accepted F/T update is held and
released right after that update (docs/fusion.md, "Detections before any F/T
data are held").  The truth here is one scalar Kalman update written out in
numpy with the model layer's shape row, applied to the state of an estimator
fed the same samples without the detection: applied once, the state after the
first update is that; applied twice it is not.
"""

import numpy as np
import pytest

from needlefuse.fusion import OnlineEstimator, run_filter
from needlefuse.fusion._filter import load_model_of
from needlefuse.model import ForceTorqueStream, Needle, UltrasoundStream

NEEDLE = Needle(length_m=0.19, flexural_rigidity_nm2=0.0207, clamp_offset_m=0.05275)
P_TIP = 0.05  # N: a pure tip load
WRENCH = [0.0, P_TIP, 0.0, -P_TIP * (0.19 + 0.05275), 0.0, 0.0]
Z_DET = 0.185
U_DET = P_TIP * Z_DET**2 * (3 * 0.19 - Z_DET) / (6 * 0.0207)  # the cantilever's deflection there


def _once(est_without, depth_at_acq):
    """The state of ``est_without`` after one scalar update with the detection (numpy)."""
    x, p = est_without.state, est_without.covariance
    cfg = est_without.config
    g = np.zeros(x.size)
    nl = load_model_of(cfg).n_params
    g[:nl] = load_model_of(cfg).shape_map(NEEDLE, depth_at_acq, Z_DET)
    r = cfg.us_sigma_m**2 + cfg.us_model_sigma_m**2
    s = g @ p @ g + r
    return x + p @ g * ((U_DET - g @ x) / s)


def _depths(n_shallow, n):
    b = np.full(n, 0.06)
    b[:n_shallow] = 0.5 * OnlineEstimator(NEEDLE, "kf-us", warm_up=False).config.min_depth_m
    return b


@pytest.mark.parametrize("n_shallow", [0, 5])
def test_a_held_detection_is_applied_once_at_the_first_update_online(n_shallow):
    # n_shallow = 0: the detection comes before any sample (pending, then held);
    # 5: it arrives late while the needle is shallower than min_depth_m (held)
    n = n_shallow + 3
    b = _depths(n_shallow, n)
    t_acq = -1e-3 if n_shallow == 0 else 1.5e-3
    est, ref = OnlineEstimator(NEEDLE, "kf-us"), OnlineEstimator(NEEDLE, "kf-us")
    if n_shallow == 0:
        est.add_us(t_acq, Z_DET, U_DET)
    for k in range(n_shallow + 1):  # up to and including the first updating sample
        if k == 3 and n_shallow:
            est.add_us(t_acq, Z_DET, U_DET)  # acquired between samples 1 and 2, arrives now
        est.add_ft(k * 1e-3, b[k], WRENCH)
        ref.add_ft(k * 1e-3, b[k], WRENCH)
    # the depth at acquisition: of sample 0 before any sample, else interpolated (constant here)
    expected = _once(ref, b[0] if n_shallow == 0 else b[1])
    assert est.ultrasound_summary()["used"] == 1
    np.testing.assert_allclose(est.state, expected, rtol=1e-9, atol=1e-15)


def test_a_held_detection_is_applied_once_in_batch_and_online_alike():
    n_shallow, n = 5, 40
    t = np.arange(n) * 1e-3
    b = _depths(n_shallow, n)
    w = np.tile(WRENCH, (n, 1))
    us = UltrasoundStream(np.array([1.5e-3]), np.array([Z_DET]), np.array([U_DET]), np.array([0.2e-3]),
                          np.array([3.5e-3]))
    batch = run_filter(NEEDLE, ForceTorqueStream(t, b, w), us, config=OnlineEstimator(
        NEEDLE, "kf-us", warm_up=False).config).estimate
    est = OnlineEstimator(NEEDLE, "kf-us")
    tips = []
    for k in range(n):
        if k == 4:
            est.add_us(1.5e-3, Z_DET, U_DET, sigma_m=0.2e-3)
        tips.append(est.add_ft(t[k], b[k], w[k]).tip_m)
    np.testing.assert_array_equal(np.array(tips)[n_shallow:], batch.tip_m[n_shallow:])
    np.testing.assert_array_equal(est.state, batch.state[-1])
