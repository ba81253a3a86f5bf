"""The reduced filter's reported sigma (``kf``) against a Monte Carlo of its real error.

``fusion/_errormodel.py`` claims that ``kf`` reports the standard deviation
of its actual tip error in the fuller world model (loads, tip load, drifting
sensor biases).  Checked here without the kernels: draw thousands of worlds
from that model, simulate the sensor, run the two-state filter on each (plain
numpy, rows from ``model/``), and compare the spread of the tip errors with
the reported sigma.
"""

import numpy as np
import pytest

from needlefuse.fusion import VARIANT_CONFIGS, OnlineEstimator, filter_insertion
from needlefuse.model import ForceTorqueStream, LoadModel, Needle, ParameterError

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
C = NEEDLE.clamp_offset_m
# the noise is the config's (no data needed); wide tip-load and bias priors, so
# that what the filter leaves out dominates its error and the check has teeth
CFG = VARIANT_CONFIGS["kf"].with_(
    noise_window=0, prior_sigma_bias_fy_n=0.005, prior_sigma_bias_mx_nm=5e-4, rw_tip_n_per_sqrt_m=1.0
)


def _insertion(n=300):
    t = np.arange(n) * 2e-3
    depth = np.linspace(0.03, 0.09, n)  # fast, so that the loads' random walk matters
    return t, depth


def _monte_carlo_tip_errors(t, depth, n_runs, seed):
    """Tip errors (n_runs, N) of the 2-state filter in worlds drawn from the 5-state model."""
    rng = np.random.default_rng(seed)
    world = CFG.world()
    wm = LoadModel.polynomial(world.order, tip_load=True)
    fm = LoadModel.polynomial(CFG.order, tip_load=False)
    hw = wm.base_map(NEEDLE, depth)  # (N, 2, 3): [F_b, M_b] of q0, q1, F_t
    hf = fm.base_map(NEEDLE, depth)
    gw, gf = wm.tip_map(NEEDLE, depth), fm.tip_map(NEEDLE, depth)
    x0w, p0w = world.prior()
    qw = world.process_noise()
    _, p = CFG.prior()
    qf = CFG.process_noise()
    r = np.array([CFG.ft_sigma_fy_n**2, CFG.ft_sigma_mx_nm**2])
    xw = x0w + rng.standard_normal((n_runs, x0w.size)) * np.sqrt(np.diag(p0w))
    xh = np.zeros((n_runs, 2))
    errors = np.empty((n_runs, t.size))
    for k in range(t.size):
        dsp = abs(depth[k] - depth[k - 1]) if k else 0.0
        tsp = t[k] - t[k - 1] if k else 0.0
        xw += rng.standard_normal(xw.shape) * np.sqrt(qw[0] * dsp + qw[1] * tsp)
        p = p + np.diag(qf[0] * dsp + qf[1] * tsp)
        if depth[k] >= CFG.min_depth_m:
            # sensor rows: Fy = F_b + bias_fy, Mx = M_b - c F_b + bias_mx
            row_w = [
                np.r_[hw[k, 0], 1.0, 0.0],
                np.r_[hw[k, 1] - C * hw[k, 0], 0.0, 1.0],
            ]
            row_f = [hf[k, 0], hf[k, 1] - C * hf[k, 0]]
            for m in range(2):
                z = xw @ row_w[m] + rng.standard_normal(n_runs) * np.sqrt(r[m])
                s = row_f[m] @ p @ row_f[m] + r[m]
                gain = p @ row_f[m] / s
                xh += np.outer(z - xh @ row_f[m], gain)
                p = p - np.outer(gain, row_f[m] @ p)
        errors[:, k] = xh @ gf[k] - xw[:, :3] @ gw[k]
    return errors


def test_reported_sigma_is_the_spread_of_the_real_error():
    t, depth = _insertion()
    res = filter_insertion(NEEDLE, ForceTorqueStream(t, depth, np.zeros((t.size, 6))), config=CFG)
    errors = _monte_carlo_tip_errors(t, depth, n_runs=4000, seed=1)
    for k in (0, 50, 150, 299):
        empirical = errors[:, k].std()
        # the sample std of 4000 Gaussian draws is within ~1.1 % (1 sigma) of the truth
        assert res.tip_sigma_m[k] == pytest.approx(empirical, rel=0.06), k
    # and it is far from the filter's own covariance, which ignores the tip load and biases
    own = filter_insertion(
        NEEDLE, ForceTorqueStream(t, depth, np.zeros((t.size, 6))),
        config=CFG.with_(sigma_includes_tip_load=False, sigma_includes_bias=False),
    )
    assert own.tip_sigma_m[-1] < 0.6 * res.tip_sigma_m[-1]
    # the estimate itself is the reduced filter's, unchanged
    np.testing.assert_array_equal(own.tip_m, res.tip_m)


def test_online_sigma_and_shape_sigma_equal_the_batch_path():
    t, depth = _insertion(200)
    rng = np.random.default_rng(3)
    w = rng.normal(0, 0.01, (t.size, 6))
    w[17] = np.nan  # a dropped sample keeps the previous estimate
    res = filter_insertion(NEEDLE, ForceTorqueStream(t, depth, w), config=CFG)
    est = OnlineEstimator(NEEDLE, "kf", config=CFG)
    sig = np.array([est.add_ft(a, b, c).tip_sigma_m for a, b, c in zip(t, depth, w)])
    ok = np.isfinite(res.tip_sigma_m)
    np.testing.assert_array_equal(sig[ok], res.tip_sigma_m[ok])
    _, shape_sigma = est.deflection([0.1, NEEDLE.length_m])
    assert shape_sigma[-1] == pytest.approx(sig[-1], rel=1e-9)  # the tip row is the shape row at L
    assert 0 < shape_sigma[0] < shape_sigma[-1]


def test_error_model_needs_a_filter_without_detections():
    with pytest.raises(ParameterError, match="use_ultrasound=False"):
        VARIANT_CONFIGS["kf"].with_(use_ultrasound=True)
