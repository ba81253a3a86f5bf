"""kf-us's reported sigma scaled by the variance scale measured from the detections.

Independent truth: a Monte Carlo over linear-Gaussian worlds drawn from the
filter's own prior and random walks with every variance (prior, random walks,
F/T and detection noise) multiplied by a known ``lam``.  The Kalman gain is
the same for every ``lam``, so the unscaled sigma covers ~0.43 at ``lam = 4``
and ~0.98 at ``lam = 1/4``; an honest one covers 68 % in both.
"""

import math

import numpy as np
import pytest
from _synthetic import MODEL, NEEDLE, C, L, feed_online, synthetic
from _synthetic import run_arrays as _run

from needlefuse.fusion import FilterConfig, OnlineEstimator, run_filter
from needlefuse.fusion import _sigmascale as SC
from needlefuse.model import ForceTorqueStream, UltrasoundStream

# No measured F/T noise (the stated one is exact) and no gates: the world is linear-Gaussian.
WORLD_CFG = FilterConfig(noise_window=0, gate_chi2=0.0, ft_gate_chi2=0.0)
#: Knot spacing of the world's loads (m of insertion): a tissue's correlation length.
KNOT_M = 0.02


def scaled_world(lam, seed, n=9000, us_rate=20.0, latency=0.09, knot_m=KNOT_M):
    """Loads and biases drawn from the filter's own random walks and prior, every
    variance (and both sensors' noise) x ``lam``.

    The loads are the random walk at knots every ``knot_m`` of insertion,
    linear in between: a needle is smooth over the 0.4 s of a detection
    triplet (which measures the detection noise), a random walk of the
    filter's size is not (0.5 mm per 50 ms at the tip; with knots every 2 mm
    the kinks alone read as 2.3x the detection noise).  Between knots the
    world wanders less than the filter assumes, so the right scale is somewhat
    below ``lam`` (~0.8 ``lam``); the test asks for honest coverage.
    """
    rng = np.random.default_rng(seed)
    cfg = WORLD_CFG
    t = np.arange(n) * 1e-3
    depth = 0.03 + 0.005 * t
    x0, p0 = cfg.prior()
    qd = cfg.process_noise()
    knots = np.arange(depth[0], depth[-1] + knot_m, knot_m)
    t_k = np.interp(knots, depth, t, right=t[-1] + knot_m / 0.005)
    q = qd[0][None, :] * np.diff(knots)[:, None] + qd[1][None, :] * np.diff(t_k)[:, None]
    xk = np.vstack([rng.standard_normal(x0.size) * np.sqrt(lam * np.diag(p0)),
                    np.zeros((q.shape[0], x0.size))])
    xk[1:] = xk[0] + np.cumsum(rng.standard_normal(q.shape) * np.sqrt(lam * q), axis=0)
    x = np.stack([np.interp(depth, knots, xk[:, i]) for i in range(x0.size)], axis=1)
    # the biases drift in time like the sensor's (a random walk per sample)
    tq = qd[1][3:] * 1e-3
    x[:, 3:] = xk[0, 3:] + np.vstack([np.zeros((1, 2)), np.cumsum(
        rng.standard_normal((n - 1, 2)) * np.sqrt(lam * tq), axis=0)])
    loads, b_fy, b_mx = x[:, :3], x[:, 3], x[:, 4]
    fm = np.einsum("nij,nj->ni", MODEL.base_map(NEEDLE, depth), loads)  # rows from model/
    w = np.zeros((n, 6))
    s = math.sqrt(lam)
    w[:, 1] = fm[:, 0] + b_fy + rng.normal(0, s * cfg.ft_sigma_fy_n, n)
    w[:, 3] = fm[:, 1] - C * fm[:, 0] + b_mx + rng.normal(0, s * cfg.ft_sigma_mx_nm, n)
    ut = np.arange(0.02, t[-1] - 0.2, 1.0 / us_rate) + rng.uniform(0, 0.002, 1)
    uz = L - 0.003
    k = np.searchsorted(t, ut, side="right") - 1  # the state is constant within a step
    g = MODEL.shape_map(NEEDLE, np.interp(ut, t, depth), np.full((ut.size, 1), uz))[:, 0]
    sigma_stated = 0.15e-3
    r = sigma_stated**2 + cfg.us_model_sigma_m**2
    uy = np.einsum("nk,nk->n", g, loads[k]) + rng.normal(0, math.sqrt(lam * r), ut.size)
    us = UltrasoundStream(ut, np.full(ut.size, uz), uy, np.full(ut.size, sigma_stated),
                          ut + latency + rng.uniform(0, 0.02, ut.size))
    tip = np.einsum("nk,nk->n", MODEL.tip_map(NEEDLE, depth), loads)
    return ForceTorqueStream(t, depth, w), us, tip


@pytest.mark.slow  # 40 filter runs: seconds with the JIT, many minutes without (CI's no-JIT pass skips it)
@pytest.mark.parametrize("lam, unscaled_range", [(4.0, (0.35, 0.50)), (0.25, (0.93, 1.0))])
def test_scaled_sigma_covers_68_percent_in_a_world_whose_variances_are_lam_times_larger(
    lam, unscaled_range
):
    hits, hits0, n_pts, lams = 0, 0, 0, []
    for seed in range(40):
        ft, us, tip = scaled_world(lam, seed)
        run = run_filter(NEEDLE, ft, us, config=WORLD_CFG)
        off = run_filter(NEEDLE, ft, us, config=WORLD_CFG.with_(sigma_from_innovations=False))
        e, e0 = run.estimate, off.estimate
        # the estimate is the unscaled filter's, bit for bit; only the sigma moves
        np.testing.assert_array_equal(e.tip_m, e0.tip_m)
        np.testing.assert_array_equal(e.state, e0.state)
        late = slice(5000, None, 25)  # after ~2.5 s of folded detections, every 25 ms
        err = np.abs(e.tip_m[late] - tip[late])
        hits += int(np.sum(err <= e.tip_sigma_m[late]))
        hits0 += int(np.sum(err <= e0.tip_sigma_m[late]))
        n_pts += err.size
        lams.append(run.sigma_scale[-1])
    cov, cov0 = hits / n_pts, hits0 / n_pts
    # 40 worlds x 160 correlated points: the coverage's sampling error is ~0.015
    # (20 worlds gave 0.671 at lam = 4 and 0.740 at lam = 1/4)
    assert 0.62 <= cov <= 0.76, (cov, cov0, np.median(lams))
    assert unscaled_range[0] <= cov0 <= unscaled_range[1]
    assert 0.6 * lam < np.median(lams) < 1.05 * lam


def test_a_misstated_detection_noise_is_measured_not_trusted():
    """The log says 2x the real detection sigma: b (measured from detection triplets)
    finds ~1/4, so the scale does not collapse (NIS alone would read the overstated R
    as an over-cautious P: with b = 1 the scale falls to the floor)."""
    ft, us, _ = scaled_world(1.0, 3)
    us2 = UltrasoundStream(us.time_s, us.z_m, us.deflection_m, us.sigma_m * 2.0, us.available_time_s)
    cfg = WORLD_CFG
    r_stated = 0.3e-3**2 + cfg.us_model_sigma_m**2
    r_true = 0.15e-3**2 + cfg.us_model_sigma_m**2
    b, lam = _measured_noise_scale(ft, us2, cfg)
    assert b == pytest.approx(r_true / r_stated, rel=0.25)
    assert 0.5 < lam < 2.0


def _measured_noise_scale(ft, us, cfg):
    """``b`` and the final scale of a whole run (``b`` read by a spy on the accounting)."""
    seen = []
    orig = SC.SigmaScale.value

    def spy(self):
        seen.append(self.noise_scale)
        return orig(self)

    SC.SigmaScale.value = spy
    try:
        run = run_filter(NEEDLE, ft, us, config=cfg)
    finally:
        SC.SigmaScale.value = orig
    return seen[-1], run.sigma_scale[-1]


def test_sigma_scale_by_hand():
    """One detection, then a triplet: the formulas of the module, by hand."""
    sc = SC.SigmaScale(4.0)
    assert sc.value() == 1.0 and sc.noise_scale == 1.0  # no detection: the prior
    row = np.array([2.0, 0.0])
    p = np.diag([1.0, 5.0])  # h P h' = 4
    x = np.array([0.5, 7.0])
    sc.add(0.0, 4.0, 1.0, row, x, p)  # innovation 4 - 1 = 3, S = 5
    h, n, r = 4 / 5, 9 / 5, 1 / 5
    assert sc.value() == pytest.approx((4 + h * n - 1.0 * h * r) / (4 + h * h), rel=1e-12)
    sc.add(0.1, 1.0, 1.0, row, x, p)  # innovation 0
    sc.add(0.3, 3.0, 1.0, row, x, p)  # innovation 2: triplet (t 0, 0.1, 0.3)
    e0, e1, e2 = 3.0, 0.0, 2.0
    wgt = 0.1 / 0.3
    d = e1 - ((1 - wgt) * e0 + wgt * e2)
    b = (4 + d * d / (1 + (1 - wgt) ** 2 + wgt**2)) / (4 + 1)
    assert sc.noise_scale == pytest.approx(b, rel=1e-12)
    a1 = h * n + 0.0 + h * (4 / 5)
    a2 = 3 * h * r
    a3 = 3 * h * h
    assert sc.value() == pytest.approx(max((4 + a1 - b * a2) / (4 + a3), SC.LAMBDA_FLOOR), rel=1e-12)


def test_online_sigma_equals_the_batch_path_with_trimming_late_and_dropped_detections():
    t, depth, w, us, _ = synthetic(n=12000, latency=0.08, outlier=40)
    ua = us["us_available_time_s"].copy()
    ua[::9] += 0.7  # too late for a 0.5 s history: dropped by both paths
    ua[3::11] += 0.3  # late, out of order: replays
    us = dict(us, us_available_time_s=ua)
    cfg = FilterConfig(history_s=0.5)
    res = _run(t, depth, w, config=cfg, **us)
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    got = feed_online(est, t, depth, w, us)
    sig = np.array([e.tip_sigma_m for e in got])
    skipped = np.array([e.skipped for e in got])
    assert est._len < t.size  # the buffer was trimmed
    np.testing.assert_array_equal(sig[~skipped], res.tip_sigma_m[~skipped])
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w),
                     UltrasoundStream(us["us_time_s"], us["us_z_m"], us["us_deflection_m"],
                                      us["us_sigma_m"], ua), config=cfg)
    assert est.sigma_scale == run.sigma_scale[-1] != 1.0
    # and the shape sigma online carries the same scale
    off = OnlineEstimator(NEEDLE, "kf-us", config=cfg.with_(sigma_from_innovations=False))
    # (a fresh run without the scale: same state, sigma without sqrt(lam))
    feed_online(off, t, depth, w, us)
    np.testing.assert_array_equal(off.state, est.state)
    z = np.array([0.1, L])
    _, s_on = est.deflection(z)
    _, s_off = off.deflection(z)
    np.testing.assert_allclose(s_on, s_off * math.sqrt(est.sigma_scale), rtol=1e-12)


def test_no_detections_or_kf_leave_sigma_unscaled():
    t, depth, w, us, _ = synthetic(n=4000)
    ft = ForceTorqueStream(t, depth, w)
    a = run_filter(NEEDLE, ft, None)
    b = run_filter(NEEDLE, ft, None, config=FilterConfig(sigma_from_innovations=False))
    np.testing.assert_array_equal(a.estimate.tip_sigma_m, b.estimate.tip_sigma_m)
    assert (a.sigma_scale == 1.0).all()
    est = OnlineEstimator(NEEDLE, "kf")
    assert est.sigma_scale == 1.0
    with pytest.raises(ValueError, match="sigma_scale_pseudo_detections"):
        FilterConfig(sigma_scale_pseudo_detections=0.0)


def test_online_sigma_equals_the_batch_path_in_both_planes():
    """Rolled insertion, x detections partly missing, a trimmed 0.5 s history: the
    scale (from the y coordinate of each detection) online equals batch, bit for bit."""
    from _synthetic import synthetic3d

    d = synthetic3d(n=7000, roll0=0.2, flips_at_m=(0.05,), flip_s=0.2)
    us = d["us"]
    ux = us["us_deflection_x_m"].copy()
    ux[1::4] = np.nan
    cfg = FilterConfig(history_s=0.5)
    run = run_filter(NEEDLE, ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=d["roll"]),
                     UltrasoundStream(us["us_time_s"], us["us_z_m"], us["us_deflection_m"], us["us_sigma_m"],
                                      us["us_available_time_s"], deflection_x_m=ux), config=cfg)
    res = run.estimate
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg, planes=2)
    got = np.array([(e.tip_sigma_m, e.tip_x_sigma_m, e.skipped)
                    for e in feed_online(est, d["t"], d["depth"], d["w"], us, d["roll"], ux)])
    ok = ~got[:, 2].astype(bool)
    np.testing.assert_array_equal(got[ok, 0], res.tip_sigma_m[ok])
    np.testing.assert_array_equal(got[ok, 1], res.tip_x_sigma_m[ok])
    assert est._len < d["t"].size  # trimmed
    assert est.sigma_scale == run.sigma_scale[-1] != 1.0
