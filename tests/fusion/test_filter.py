"""The load-state Kalman filter against filterpy (the reference) and its own contracts."""

import numba
import numpy as np
import pytest
from _synthetic import EI, MODEL, NEEDLE, C, L, feed_online, synthetic
from _synthetic import run_arrays as _run
from filterpy.kalman import KalmanFilter, rts_smoother

from needlefuse.fusion import (
    VARIANT_CONFIGS,
    FilterConfig,
    OnlineEstimator,
    filter_insertion,
    measure_ft_noise,
)
from needlefuse.fusion import _kernels as K
from needlefuse.fusion._filter import consts_of, work_of
from needlefuse.model import DataError, ForceTorqueStream, LoadModel, UltrasoundStream

# The pure-Python reference pass (NUMBA_DISABLE_JIT=1) runs the kernels as
# Python loops, ~1000x slower: it uses shorter synthetic insertions.
PURE_PYTHON = bool(numba.config.DISABLE_JIT)
SMALL = 600 if PURE_PYTHON else 1500


def filterpy_reference(t, depth, w, us, cfg):
    """The same filter written with filterpy's KalmanFilter, detections on time.

    The layout follows ``cfg`` (load model from ``model/``, then the bias
    states); detections are used when ``cfg.use_ultrasound``.  Returns the
    outputs (at sample k, detections acquired after t_k are not yet
    available) and the full posteriors (all detections of step k applied).
    """
    model = LoadModel.polynomial(cfg.order, tip_load=cfg.tip_load)
    nl = model.n_params
    x0, p0 = cfg.prior()
    q = cfg.process_noise()
    n = x0.size
    kf = KalmanFilter(dim_x=n, dim_z=2)
    kf.x = x0.reshape(n, 1).copy()
    kf.P = p0.copy()
    kf.F = np.eye(n)
    if not cfg.use_ultrasound:
        us = {k: v[:0] for k, v in us.items()}
    ut, uz, uy = us["us_time_s"], us["us_z_m"], us["us_deflection_m"]
    ur = us["us_sigma_m"] ** 2 + cfg.us_model_sigma_m**2
    slot = np.searchsorted(t, ut, side="right") - 1
    last = None
    xs, ps, post_x, post_p = [], [], [], []
    h_b = model.base_map(NEEDLE, depth)  # rows from the model layer, not the kernels
    for k in range(t.size):
        if np.isfinite(w[k]).all():
            dspan = 0.0 if last is None else abs(depth[k] - depth[last])
            tspan = 0.0 if last is None else t[k] - t[last]
            kf.Q = np.diag(q[0] * dspan + q[1] * tspan)
            kf.predict()
            if depth[k] >= cfg.min_depth_m:
                hv, hm = h_b[k]
                h = np.zeros((2, n))
                h[0, :nl] = hv
                h[1, :nl] = hm - C * hv
                if cfg.bias_states:
                    h[0, nl], h[1, nl + 1] = 1.0, 1.0
                z = np.array([[w[k, 1]], [w[k, 3]]])
                kf.update(z, R=np.diag([cfg.ft_sigma_fy_n**2, cfg.ft_sigma_mx_nm**2]), H=h)
            last = k
        for j in np.flatnonzero(slot == k):
            if ut[j] > t[k] and len(xs) == k:
                xs.append(kf.x[:, 0].copy())
                ps.append(kf.P.copy())
            tk1 = min(k + 1, t.size - 1)
            if tk1 > k and ut[j] > t[k]:
                b = depth[k] + (depth[tk1] - depth[k]) * ((ut[j] - t[k]) / (t[tk1] - t[k]))
            else:
                b = depth[k]
            row = np.zeros((1, n))
            row[0, :nl] = model.shape_map(NEEDLE, b, uz[j])
            kf.update(np.array([[uy[j]]]), R=np.array([[ur[j]]]), H=row)
        if len(xs) == k:
            xs.append(kf.x[:, 0].copy())
            ps.append(kf.P.copy())
        post_x.append(kf.x[:, 0].copy())
        post_p.append(kf.P.copy())
    return np.array(xs), np.array(ps), np.array(post_x), np.array(post_p)


CFG_PLAIN = FilterConfig(noise_window=0, gate_chi2=0.0)
# every shipped layout, with the noise fixed (the reference has no noise estimate)
LAYOUTS = {
    "5-state": CFG_PLAIN,
    # the filter's own covariance; the sigma kf reports (its error in the fuller
    # world) is checked against a Monte Carlo in test_errormodel.py
    "kf": VARIANT_CONFIGS["kf"].with_(
        noise_window=0, sigma_includes_tip_load=False, sigma_includes_bias=False
    ),
    "kf-us": VARIANT_CONFIGS["kf-us"].with_(noise_window=0, gate_chi2=0.0),
}


def test_the_shipped_kf_layout_is_the_one_compared():
    cfg = LAYOUTS["kf"]
    assert (cfg.order, cfg.tip_load, cfg.bias_states, cfg.use_ultrasound) == (1, False, False, False)


def _tip_of(cfg, depth, xs, ps):
    model = LoadModel.polynomial(cfg.order, tip_load=cfg.tip_load)
    nl = model.n_params
    g = model.tip_map(NEEDLE, depth)
    return (np.einsum("nk,nk->n", g, xs[:, :nl]),
            np.sqrt(np.einsum("nk,nkl,nl->n", g, ps[:, :nl, :nl], g)))


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_equal_to_filterpy_kalman_filter(layout):
    cfg = LAYOUTS[layout]
    t, depth, w, us, _ = synthetic(n=SMALL)
    ref_x, ref_p, _, _ = filterpy_reference(t, depth, w, us, cfg)
    on_time = dict(us, us_available_time_s=us["us_time_s"])
    res = _run(t, depth, w, config=cfg, **on_time)
    assert res.state.shape == ref_x.shape
    scale = np.abs(ref_x).max(axis=0) + 1e-12
    assert np.max(np.abs(res.state - ref_x) / scale) < 1e-10
    assert np.allclose(res.final_cov, ref_p[-1], rtol=1e-9, atol=1e-18)
    ref_tip, ref_sig = _tip_of(cfg, depth, ref_x, ref_p)
    ok = np.isfinite(res.tip_m)
    assert ok.sum() == np.isfinite(w).all(axis=1).sum()  # only the dropped rows are NaN
    np.testing.assert_allclose(res.tip_m[ok], ref_tip[ok], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(res.tip_sigma_m[ok], ref_sig[ok], rtol=1e-8)


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_rts_smoother_equal_to_filterpy(layout):
    # filterpy's covariance is the filter's own: without the variance scale measured
    # from the detections (offline, all of them; tests/fusion/test_sigmascale.py)
    cfg = LAYOUTS[layout].with_(sigma_from_innovations=False)
    t, depth, w, us, _ = synthetic(n=SMALL // 2)
    res = _run(t, depth, w, config=cfg, smooth=True, **us)
    _, _, ref_x, ref_p = filterpy_reference(t, depth, w, us, cfg)
    n = ref_x.shape[1]
    q = cfg.process_noise()
    valid = np.isfinite(w).all(axis=1)
    vi = np.flatnonzero(valid)
    dspan = np.zeros(t.size)
    tspan = np.zeros(t.size)
    dspan[vi[1:]] = np.abs(np.diff(depth[vi]))
    tspan[vi[1:]] = np.diff(t[vi])
    qs = np.array([np.diag(q[0] * a + q[1] * b) for a, b in zip(dspan, tspan)])
    # filterpy's module-level smoother takes Qs[k] as the noise from k to k + 1
    sx, sp, _, _ = rts_smoother(ref_x[:, :, None], ref_p, Fs=[np.eye(n)] * t.size, Qs=list(qs[1:]) + [qs[0]])
    ref_tip, ref_sig = _tip_of(cfg, depth, sx[:, :, 0], sp)
    ok = np.isfinite(res.tip_m)
    np.testing.assert_allclose(res.tip_m[ok], ref_tip[ok], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.tip_sigma_m[ok], ref_sig[ok], rtol=1e-7)
    np.testing.assert_allclose(res.final_cov, sp[-1], rtol=1e-8, atol=1e-20)


def test_kernel_rows_equal_the_model_layer_maps():
    """The kernels' measurement rows are eqs. 7, 9 and 11 as model/ computes them:
    F/T rows against ``base_map`` (with the clamp-offset moment and the bias
    columns), detection rows against ``shape_map``, the tip readout against ``tip_map``."""
    rng = np.random.default_rng(3)
    for order in range(3):
        for tip in (False, True):
            for bias in (False, True):
                cfg = FilterConfig(order=order, tip_load=tip, bias_states=bias)
                c = consts_of(NEEDLE, cfg)
                model = LoadModel.polynomial(order, tip_load=tip)
                nl = model.n_params
                n = cfg.n_states
                row, h_fy, h_mx = np.zeros(n), np.zeros(n), np.zeros(n)
                w = work_of(c, 1)
                w.x[:] = rng.normal(size=n)
                w.p[:, :] = np.diag(rng.uniform(0.5, 2.0, n))
                for _ in range(10):
                    b = rng.uniform(0, L)
                    z = rng.uniform(0, L)
                    K.shape_row(z, b, L, EI, c.cols[0], c.cols[1], row)
                    np.testing.assert_allclose(
                        row[:nl], model.shape_map(NEEDLE, b, z), rtol=1e-12, atol=1e-16
                    )
                    assert list(row[nl:]) == [0.0] * (n - nl)
                    K.ft_rows(b, L, C, c.cols[0], c.cols[1], h_fy, h_mx)
                    hv, hm = model.base_map(NEEDLE, b)
                    np.testing.assert_allclose(h_fy[:nl], hv, rtol=1e-12, atol=1e-16)
                    np.testing.assert_allclose(h_mx[:nl], hm - C * hv, rtol=1e-12, atol=1e-16)
                    assert list(h_fy[nl:]) == [1.0, 0.0][: n - nl]
                    assert list(h_mx[nl:]) == [0.0, 1.0][: n - nl]
                    g = model.tip_map(NEEDLE, b)
                    tip_m, var = K.readout(c, w, b)
                    assert tip_m == pytest.approx(g @ w.x[:nl], rel=1e-12, abs=1e-16)
                    assert var == pytest.approx(g @ w.p[:nl, :nl] @ g, rel=1e-12)


def test_filter_with_other_state_layouts_runs_and_agrees_online():
    """order 2 without tip load and without bias states: batch equals online too."""
    t, depth, w, us, _ = synthetic(n=800)
    cfg = FilterConfig(order=2, tip_load=False, bias_states=False)
    res = _run(t, depth, w, config=cfg, **us)
    assert res.state.shape == (800, 3) and res.state_names == ("q0_n_per_m", "q1_n_per_m", "q2_n_per_m")
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    tips = _feed_online(est, t, depth, w, us)
    ok = np.isfinite(res.tip_m)
    np.testing.assert_array_equal(tips[ok], res.tip_m[ok])


def test_late_detection_gives_the_same_final_state_as_on_time():
    t, depth, w, us, _ = synthetic(n=2000, latency=0.12)
    late = _run(t, depth, w, **us)
    on_time = _run(t, depth, w, **dict(us, us_available_time_s=us["us_time_s"]))
    np.testing.assert_allclose(late.state[-1], on_time.state[-1], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(late.final_cov, on_time.final_cov, rtol=1e-12, atol=1e-20)
    # ... while on the way the late filter had not seen the detection yet
    first_acq = us["us_time_s"][0]
    k = np.searchsorted(t, first_acq + 0.05)
    assert late.tip_sigma_m[k] > on_time.tip_sigma_m[k]


def test_gate_drops_a_3mm_outlier_and_keeps_a_good_detection():
    t, depth, w, us, _ = synthetic(n=3000, outlier=30)
    res = _run(t, depth, w, **us)
    assert not res.us_used[30]
    assert res.us_nis[30] > 10.83
    assert res.us_used[31] and res.us_used[29]
    assert res.us_used.mean() > 0.9
    # without the gate the outlier is used and pulls the estimate
    nogate = _run(t, depth, w, config=FilterConfig(gate_chi2=0.0), **us)
    assert nogate.us_used[30]


def test_dropped_rows_are_skipped_and_leave_the_state_untouched():
    t, depth, w, us, _ = synthetic(n=1200, nan_rows=(300, 301, 302))
    res = _run(t, depth, w, **us)
    assert np.isnan(res.tip_m[300:303]).all()
    np.testing.assert_array_equal(res.state[300], res.state[299])
    keep = np.isfinite(w).all(axis=1)
    us_shift = dict(us)
    res2 = _run(t[keep], depth[keep], w[keep], **us_shift)
    # same samples without the dropped rows: the same estimates, except where a
    # detection's acquisition interpolates depth across the gap
    np.testing.assert_allclose(res.tip_m[keep][:300], res2.tip_m[:300], rtol=1e-12)


def test_online_estimator_replays_the_batch_path_sample_for_sample():
    t, depth, w, us, _ = synthetic(n=2500, outlier=12)
    ua = us["us_available_time_s"].copy()
    ua[5] = us["us_time_s"][5]  # one on time: it is pending until the next sample
    us = dict(us, us_available_time_s=ua)
    res = _run(t, depth, w, **us)
    est = OnlineEstimator(NEEDLE, "kf-us")
    got = feed_online(est, t, depth, w, us)
    tips, sigmas, skipped = (np.array([getattr(e, a) for e in got])
                             for a in ("tip_m", "tip_sigma_m", "skipped"))
    np.testing.assert_array_equal(skipped, ~np.isfinite(w).all(axis=1))
    np.testing.assert_array_equal(tips[~skipped], res.tip_m[~skipped])
    np.testing.assert_array_equal(sigmas[~skipped], res.tip_sigma_m[~skipped])
    summary = est.ultrasound_summary()
    assert summary["rejected"] >= 1 and summary["used"] == int(res.us_used.sum())


def test_online_estimator_bad_input():
    est = OnlineEstimator(NEEDLE, "kf")
    est.add_ft(0.0, 0.05, [0, 0.01, 0, -0.002, 0, 0])
    with pytest.raises(ValueError, match="time_s must increase"):
        est.add_ft(0.0, 0.05, [0] * 6)
    with pytest.raises(ValueError, match="depth_m must be within"):
        est.add_ft(0.1, 0.5, [0] * 6)
    with pytest.raises(ValueError, match="depth_m must be within"):
        est.add_ft(0.1, -0.01, [0] * 6)
    with pytest.raises(ValueError, match="6 components"):
        est.add_ft(0.1, 0.05, [0] * 5)
    before = est.state
    e = est.add_ft(0.2, 0.05, [np.nan, np.inf, 0, 0, 0, 0])
    assert e.skipped
    np.testing.assert_array_equal(est.state, before)
    with pytest.raises(ValueError, match="z_m"):
        est.add_us(0.1, 0.3, 0.001)
    with pytest.raises(ValueError, match="unknown online variant"):
        OnlineEstimator(NEEDLE, "model3")


def test_shallow_depth_holds_the_prior():
    est = OnlineEstimator(NEEDLE, "kf")
    for k in range(50):
        est.add_ft(k * 1e-3, 0.002, [0, 0.2, 0, -0.05, 0, 0])
    np.testing.assert_array_equal(est.state, est.config.prior()[0])
    assert est.state_names == ("q0_n_per_m", "q1_n_per_m")  # kf: what F/T can identify


def test_measured_ft_noise_recovers_white_noise_under_a_slow_signal():
    rng = np.random.default_rng(5)
    n = 4000
    slow = np.linspace(0, 0.3, n)
    rf, rm = measure_ft_noise(
        slow + rng.normal(0, 0.007, n), 0.01 * slow + rng.normal(0, 3e-4, n), FilterConfig()
    )
    assert np.sqrt(rf) == pytest.approx(0.007, rel=0.05)
    assert np.sqrt(rm) == pytest.approx(3e-4, rel=0.05)


def test_ultrasound_makes_the_tip_more_certain_and_more_accurate():
    t, depth, w, us, p = synthetic(n=3000)
    w[:, 1] += 0.004 * t  # Fy bias drift, which only the detections can expose
    ft_only = _run(t, depth, w, config=FilterConfig(use_ultrasound=False), **us)
    fused = _run(t, depth, w, **us)
    true_tip = np.einsum("nk,nk->n", MODEL.tip_map(NEEDLE, depth), p)
    late = slice(2000, None)
    ok = np.isfinite(fused.tip_m[late])
    err_fused = np.abs(fused.tip_m[late] - true_tip[late])[ok].mean()
    err_ft = np.abs(ft_only.tip_m[late] - true_tip[late])[ok].mean()
    assert err_fused < err_ft
    assert np.nanmedian(fused.tip_sigma_m[late]) < np.nanmedian(ft_only.tip_sigma_m[late])


def _feed_online(est, t, depth, w, us):
    return np.array([e.tip_m for e in feed_online(est, t, depth, w, us)])


def test_long_online_run_with_a_bounded_history_matches_the_batch_path():
    """Beyond the first buffer (4096 samples) the history is trimmed; detections later
    than history_s are dropped by both paths alike."""
    t, depth, w, us, _ = synthetic(n=12000, latency=0.08)
    ua = us["us_available_time_s"].copy()
    ua[::7] += 0.6  # some arrive too late for a 0.5 s history
    us = dict(us, us_available_time_s=ua)
    cfg = FilterConfig(history_s=0.5)
    res = _run(t, depth, w, config=cfg, **us)
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    tips = _feed_online(est, t, depth, w, us)
    ok = np.isfinite(res.tip_m)
    np.testing.assert_array_equal(tips[ok], res.tip_m[ok])
    # the rule: dropped when the newest sample at arrival is more than history_s after acquisition
    arrived = ua <= t[-1]
    newest = t[np.searchsorted(t, ua[arrived], side="left") - 1]
    expected = int(np.sum(newest - us["us_time_s"][arrived] > 0.5))
    assert est.n_us_dropped == expected > 0
    assert est._len < t.size  # the buffer really was trimmed
    # the summary counts every detection since the start, not only those still in the history
    summary = est.ultrasound_summary()
    # (the batch path also applies detections arriving after the last sample: not fed here)
    assert summary["used"] == int(res.us_used[arrived].sum()) > 100
    gate = cfg.gate_chi2
    assert summary["rejected"] == int(np.sum(~res.us_used[arrived] & (res.us_nis[arrived] > gate)))
    assert sum(summary.values()) == int(arrived.sum())


def test_kf_variant_is_the_filtered_model3_and_tracks_it():
    """kf keeps the two load directions F/T determines: on exact order-1 data without
    a tip load it converges to the closed-form Model 3 loads."""
    cfg = VARIANT_CONFIGS["kf"]
    assert (cfg.order, cfg.tip_load, cfg.bias_states, cfg.use_ultrasound) == (1, False, False, False)
    from needlefuse.model import ClosedFormEstimator

    n = 3000
    t = np.arange(n) * 1e-3
    depth = 0.03 + 0.005 * t
    p = np.array([-4.0, 9.0])
    fm = LoadModel.polynomial(1).base_map(NEEDLE, depth) @ p
    rng = np.random.default_rng(2)
    w = np.zeros((n, 6))
    w[:, 1] = fm[:, 0] + rng.normal(0, 0.005, n)
    w[:, 3] = fm[:, 1] - C * fm[:, 0] + rng.normal(0, 2e-4, n)
    res = _run(t, depth, w, config=cfg)
    closed = ClosedFormEstimator(NEEDLE, "model3").estimate_wrench(depth, w)
    truth = LoadModel.polynomial(1).tip_map(NEEDLE, depth) @ p
    late = slice(1000, None)
    err_kf = np.abs(res.tip_m[late] - truth[late]).mean()
    err_m3 = np.abs(closed.tip_m[late] - truth[late]).mean()
    assert err_kf < 0.5 * err_m3  # the same model, with the noise filtered out
    # the directions F/T determines: the filtered loads reproduce the noise-free base loads
    fm_kf = np.einsum("nij,nj->ni", LoadModel.polynomial(1).base_map(NEEDLE, depth), res.params)
    assert np.abs(fm_kf[late, 0] - fm[late, 0]).mean() < 0.2 * 0.005


# -- filter_insertion validates its input like add_ft ----------------------------------


def _good(n=50):
    t = np.arange(n) * 1e-3
    depth = np.full(n, 0.05)
    w = np.zeros((n, 6))
    return t, depth, w


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda t, b, w: (t, b, w[:, :4]), "ft.wrench must have shape"),
        (lambda t, b, w: (t, b, w[0]), "ft.wrench must have shape"),
        (lambda t, b, w: (t[:-1], b, w), "ft.time_s must be 1-D of length N"),
        (lambda t, b, w: (t[:, None], b, w), "ft.time_s must be 1-D of length N"),
        (lambda t, b, w: (t, b[:-2], w), "ft.depth_m must be 1-D of length N"),
        (lambda t, b, w: (t[::-1].copy(), b, w), "ft.time_s must increase strictly"),
        (lambda t, b, w: (np.r_[t[:10], t[9], t[11:]], b, w), "ft.time_s must increase strictly"),
        (lambda t, b, w: (np.r_[t[:10], np.nan, t[11:]], b, w), "ft.time_s must be finite"),
        (lambda t, b, w: (t, np.r_[b[:-1], 0.5], w), r"ft.depth_m must be within \[0, L\]"),
        (lambda t, b, w: (t, np.r_[-0.01, b[1:]], w), r"ft.depth_m must be within \[0, L\]"),
        (lambda t, b, w: (t, np.r_[b[:-1], np.nan], w), r"ft.depth_m must be within \[0, L\]"),
    ],
)
def test_filter_insertion_rejects_bad_force_torque_data(mutate, field):
    t, b, w = mutate(*_good())
    with pytest.raises(DataError, match=field) as info:
        filter_insertion(NEEDLE, ForceTorqueStream(t, b, w))
    assert "\n" not in str(info.value)  # one line


@pytest.mark.parametrize("field", ["z_m", "deflection_m", "sigma_m", "available_time_s"])
def test_filter_insertion_rejects_detection_arrays_of_another_length(field):
    t, b, w = _good()
    arrays = dict(time_s=np.array([0.01, 0.02, 0.03]), z_m=np.full(3, 0.18),
                  deflection_m=np.zeros(3), sigma_m=np.full(3, 1e-4),
                  available_time_s=np.array([0.02, 0.03, 0.04]))
    arrays[field] = arrays[field][:2]
    with pytest.raises(DataError, match=f"us.{field} must have the length of us.time_s"):
        filter_insertion(NEEDLE, ForceTorqueStream(t, b, w), UltrasoundStream(**arrays))


@pytest.mark.parametrize("field", ["z_m", "deflection_m"])
def test_filter_insertion_names_a_missing_detection_array(field):
    t, b, w = _good()
    arrays = dict(time_s=np.array([0.01, 0.02]), z_m=np.full(2, 0.18), deflection_m=np.zeros(2))
    arrays[field] = None
    with pytest.raises(DataError, match=f"us.{field} is missing"):
        filter_insertion(NEEDLE, ForceTorqueStream(t, b, w), UltrasoundStream(**arrays))


def test_filter_insertion_accepts_read_only_and_strided_inputs_with_the_same_result():
    """The boundary copies to writable C-contiguous float64: a read-only or strided
    (or float32-free int) input gives bit-for-bit the result of a plain array."""
    t, depth, w, us, _ = synthetic(n=400)
    plain = _run(t, depth, w, **us)
    big = np.zeros((t.size, 12))
    big[:, ::2] = w
    ro = [a.copy() for a in (t, depth)]
    for a in ro:
        a.setflags(write=False)
    odd = _run(ro[0], ro[1], big[:, ::2], **us)
    np.testing.assert_array_equal(odd.tip_m, plain.tip_m)
    np.testing.assert_array_equal(odd.state, plain.state)


# -- the shape of the core -----------------------------------------------------------


def test_no_kernel_takes_more_than_12_parameters():
    import inspect

    kernels = {name: getattr(K, name) for name in dir(K)
               if hasattr(getattr(K, name), "py_func")
               or (PURE_PYTHON and inspect.isfunction(getattr(K, name)))}
    assert {"run_trial", "on_sample", "on_arrival", "_steps", "scalar_update"} <= set(kernels)
    for name, fn in kernels.items():
        n_params = len(inspect.signature(getattr(fn, "py_func", fn)).parameters)
        assert n_params <= 12, (name, n_params)


@pytest.mark.skipif(PURE_PYTHON, reason="specialisations exist only when compiled")
def test_read_only_strided_and_online_inputs_share_one_specialisation_per_kernel():
    t, depth, w, us, _ = synthetic(n=300)
    ro = [a.copy() for a in (t, depth, w)]
    for a in ro:
        a.setflags(write=False)
    _run(ro[0], ro[1], ro[2][:, :], **us)
    _run(t, depth, np.asfortranarray(w), smooth=True, **us)
    _feed_online(OnlineEstimator(NEEDLE, "kf-us"), t, depth, w, us)
    # one planar specialisation (``two`` typed none; two-plane runs elsewhere in the
    # session add their own, ``two`` a boolean)
    planar = [sig for sig in K.run_trial.signatures if isinstance(sig[-1], numba.types.NoneType)]
    assert len(planar) == 1, K.run_trial.signatures
    assert len(K._rts_backward.signatures) == 1
    # the online estimator calls on_sample / on_arrival with the batch path's argument types
    est = OnlineEstimator(NEEDLE, "kf-us")
    args = (est._c, est._s, est._d, est._w, est._o)
    batch_types = tuple(numba.typeof(a) for a in args)
    assert batch_types == tuple(numba.typeof(a) for a in _batch_groups(t, depth, w, us))


def _batch_groups(t, depth, w, us):
    """The groups filter_insertion hands to run_trial (captured, not rebuilt)."""
    seen = []
    orig = K.run_trial

    def spy(*args):
        seen.append(args)
        return orig(*args)

    import needlefuse.fusion._filter as F

    F.K.run_trial = spy
    try:
        _run(t, depth, w, **us)
    finally:
        F.K.run_trial = orig
    return seen[0][:5]   # without the planes flag (two_flag)


def test_measured_ft_noise_is_the_normal_scaled_mad_of_differences():
    """Against an independent formula: sigma = MAD / Phi^-1(3/4) / sqrt(2) (exact scale,
    1.482602..., not the rounded 1.4826), with the floors."""
    from scipy.stats import norm

    rng = np.random.default_rng(9)
    fy = rng.normal(0, 0.01, 500)
    mx = rng.normal(0, 4e-4, 500)
    cfg = FilterConfig(ft_noise_inflation=1.5)
    rf, rm = measure_ft_noise(fy, mx, cfg)
    for x, r in ((fy, rf), (mx, rm)):
        d = np.diff(x)
        sigma = np.median(np.abs(d - np.median(d))) / norm.ppf(0.75) / np.sqrt(2.0)
        assert r == pytest.approx(sigma**2 * 1.5, rel=1e-12)
    rf0, rm0 = measure_ft_noise(np.zeros(100), np.zeros(100), cfg)
    assert (rf0, rm0) == pytest.approx(((1e-4) ** 2 * 1.5, (1e-6) ** 2 * 1.5))


def test_measured_noise_is_scipys_normal_scaled_mad():
    """measure_ft_noise does scipy's median_abs_deviation(scale="normal") in plain numpy
    (scipy's costs ~0.6 ms a call inside the 1 kHz loop): equal bit for bit."""
    from scipy.stats import median_abs_deviation

    rng = np.random.default_rng(5)
    cfg = FilterConfig()
    for _ in range(50):
        n = int(rng.integers(16, 600))
        fy = rng.normal(0, 0.01, n).cumsum() * 0.01 + rng.normal(0, 0.007, n)
        mx = rng.normal(0, 4e-4, n)
        rf, rm = measure_ft_noise(fy, mx, cfg)
        want_f = max(float(median_abs_deviation(np.diff(fy), scale="normal")) / np.sqrt(2), 1e-4) ** 2
        want_m = max(float(median_abs_deviation(np.diff(mx), scale="normal")) / np.sqrt(2), 1e-6) ** 2
        assert (rf, rm) == (want_f, want_m)


@pytest.mark.parametrize("variant", ["kf", "kf-us"])
def test_warm_up_leaves_the_estimator_as_new(variant):
    """The constructor's warm-up runs every path on a throwaway copy: this one is untouched."""
    warm = OnlineEstimator(NEEDLE, variant)
    cold = OnlineEstimator(NEEDLE, variant, warm_up=False)
    warm.warm_up()  # again, explicitly
    assert warm.n_samples == 0 and warm.ultrasound_summary() == cold.ultrasound_summary()
    np.testing.assert_array_equal(warm.state, cold.state)
    np.testing.assert_array_equal(warm.covariance, cold.covariance)
    t, depth, w, us, _ = synthetic(n=400)
    a = [warm.add_ft(*row).tip_sigma_m for row in zip(t, depth, w)]
    b = [cold.add_ft(*row).tip_sigma_m for row in zip(t, depth, w)]
    np.testing.assert_array_equal(a, b)


_PLANAR_ONLY = """
import sys
sys.path.insert(0, sys.argv[1])
from _synthetic import NEEDLE, feed_online, synthetic, run_arrays
from needlefuse.fusion import VARIANT_CONFIGS, OnlineEstimator, _errormodel as E, _kernels as K
t, depth, w, us, _ = synthetic(n=300)
run_arrays(t, depth, w, **us)
run_arrays(t, depth, w, config=VARIANT_CONFIGS["kf"])
run_arrays(t, depth, w, smooth=True, **us)
feed_online(OnlineEstimator(NEEDLE, "kf-us"), t, depth, w, us)
two_plane = (K._ft_rows2, K._ft_nis2, K._ft_update2, K._store2, K._tips2, K._apply_det2,
             K._shape_row2, K._template_rows, E._template_joint)
print(sum(len(k.signatures) for k in two_plane), len(K.run_trial.signatures))
"""


@pytest.mark.slow
@pytest.mark.skipif(PURE_PYTHON, reason="compilation exists only with the JIT")
def test_a_planar_run_compiles_no_two_plane_kernel():
    """The ``two`` flag (None) prunes the two-plane branches before typing: a fresh
    process that runs only planar filters (batch kf-us, kf, online) never compiles
    a two-plane kernel (the cold-start budget, docs/performance.md)."""
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _PLANAR_ONLY, str(here)], capture_output=True,
                         text=True, timeout=600, check=True).stdout.split()
    assert out == ["0", "1"], out
