"""Both bending planes and a needle that rolls (format 1.1): the filter against
independent truth (the spec's worked example, filterpy, rotation invariance,
the simulated flips' known loads) and its online/batch contract."""

import numba
import numpy as np
import pytest
from _synthetic import (
    EI,
    MODEL,
    NEEDLE,
    C,
    L,
    detection_rows_ref,
    feed_online,
    rot,
    run3d,
    sensor_rows_ref,
    synthetic3d,
    world_of,
)
from filterpy.kalman import KalmanFilter, rts_smoother

from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig, OnlineEstimator, run_filter
from needlefuse.fusion import _kernels as K
from needlefuse.fusion._filter import columns_of
from needlefuse.model import ForceTorqueStream, ParameterError, UltrasoundStream

PURE_PYTHON = bool(numba.config.DISABLE_JIT)
SMALL = 500 if PURE_PYTHON else 1500
CFG_PLAIN = FilterConfig(noise_window=0, gate_chi2=0.0, ft_gate_chi2=0.0)


def test_derotation_rows_give_the_specs_worked_example():
    # a tip force P along +y_W with the needle rolled by pi/2 reads
    # Fx_S = P, Fy_S = 0, Mx_S = 0, My_S = P (L + c) (log-format-v1.md, format 1.1)
    P = 0.05
    for needle_frame in (True, False):
        cfg = VARIANT_CONFIGS["kf-us"].with_(tip_in_needle_frame=needle_frame)
        cols = columns_of(cfg, 2)
        sc = np.zeros((12, cols.shape[1]))
        K.ft_rows2(0.08, np.pi / 2, L, C, cols, sc)
        x = np.zeros(cols.shape[1])
        # the needle-frame tip of a world +y force at roll pi/2 is along +x_S
        if needle_frame:
            x[5] = P
        else:
            x[2] = P
        fy, mx, fx, my = sc[0] @ x, sc[1] @ x, sc[4] @ x, sc[5] @ x
        assert fx == pytest.approx(P, rel=1e-12)
        assert my == pytest.approx(P * (L + C), rel=1e-12)
        assert abs(fy) < 1e-15 and abs(mx) < 1e-15


@pytest.mark.parametrize("roll", [0.0, 0.4, -2.2, np.pi])
def test_kernel_rows_equal_the_spec_rotation_of_the_model_layer_maps(roll):
    cfg = VARIANT_CONFIGS["kf-us"]
    cols = columns_of(cfg, 2)
    sc = np.zeros((12, 10))
    for depth in (0.01, 0.07, 0.15):
        K.ft_rows2(depth, roll, L, C, cols, sc)
        ref = sensor_rows_ref(depth, roll)
        np.testing.assert_allclose(np.stack([sc[0], sc[1], sc[4], sc[5]]), ref, rtol=1e-12, atol=1e-14)
        for z in (0.05, L):
            gy, gx = np.zeros(10), np.zeros(10)
            K.shape_row2(z, depth, roll, L, EI, cols, K.PLANE_Y, gy)
            K.shape_row2(z, depth, roll, L, EI, cols, K.PLANE_X, gx)
            np.testing.assert_allclose(np.stack([gy, gx]), detection_rows_ref(depth, roll, z), rtol=1e-12,
                                       atol=1e-15)


def filterpy_reference_3d(d, cfg):
    """The two-plane filter with filterpy: z as (4, 1) with a per-call H (rows by
    linearity from the spec's definitions) and full R; detections (y, x) as one
    (2, 1) measurement, or (1, 1) where x is NaN; on time."""
    t, depth, roll, w, us = d["t"], d["depth"], d["roll"], d["w"], d["us"]
    x0, p0 = cfg.prior(2)
    q = cfg.process_noise(2)
    n = x0.size
    kf = KalmanFilter(dim_x=n, dim_z=4)
    kf.x = x0.reshape(n, 1).copy()
    kf.P = p0.copy()
    kf.F = np.eye(n)
    ut, uz, uy, ux = us["us_time_s"], us["us_z_m"], us["us_deflection_m"], us["us_deflection_x_m"]
    ur = us["us_sigma_m"] ** 2 + cfg.us_model_sigma_m**2
    slot = np.searchsorted(t, ut, side="right") - 1
    r_ft = np.diag([cfg.ft_sigma_fy_n**2, cfg.ft_sigma_mx_nm**2] * 2)
    last = None
    xs, post_x, post_p, qs = [], [], [], []
    for k in range(t.size):
        qs.append(np.zeros((n, n)))
        if np.isfinite(w[k]).all():
            dspan = 0.0 if last is None else abs(depth[k] - depth[last])
            tspan = 0.0 if last is None else t[k] - t[last]
            rspan = 0.0 if last is None else abs(roll[k] - roll[last])
            kf.Q = qs[-1] = np.diag(q[0] * dspan + q[1] * tspan + q[2] * rspan)
            kf.predict()
            if depth[k] >= cfg.min_depth_m:
                z = np.array([[w[k, 1]], [w[k, 3]], [w[k, 0]], [w[k, 4]]])
                kf.update(z, R=r_ft, H=sensor_rows_ref(depth[k], roll[k]))
            last = k
        for j in np.flatnonzero(slot == k):
            if ut[j] > t[k] and len(xs) == k:
                xs.append(kf.x[:, 0].copy())
            tk1 = min(k + 1, t.size - 1)
            f = (ut[j] - t[k]) / (t[tk1] - t[k]) if tk1 > k and ut[j] > t[k] else 0.0
            b = depth[k] + (depth[tk1] - depth[k]) * f
            th = roll[k] + (roll[tk1] - roll[k]) * f
            h = detection_rows_ref(b, th, uz[j])
            if np.isfinite(ux[j]):
                kf.update(np.array([[uy[j]], [ux[j]]]), R=np.eye(2) * ur[j], H=h)
            else:
                kf.update(np.array([[uy[j]]]), R=np.array([[ur[j]]]), H=h[:1])
        if len(xs) == k:
            xs.append(kf.x[:, 0].copy())
        post_x.append(kf.x[:, 0].copy())
        post_p.append(kf.P.copy())
    return np.array(xs), kf.P.copy(), (np.array(post_x), np.array(post_p), np.array(qs))


@pytest.mark.slow
def test_equal_to_filterpy_kalman_filter_in_both_planes_with_a_flip():
    mid = 0.02 + 0.01 * (SMALL * 1e-3) * 0.4  # 10 mm/s: a flip 40 % into the insertion
    d = synthetic3d(n=SMALL, roll0=0.3, flips_at_m=(mid,), flip_s=0.2, latency=0.0)
    ux = d["us"]["us_deflection_x_m"].copy()
    ux[::3] = np.nan  # some detections see y only
    d["us"] = dict(d["us"], us_deflection_x_m=ux, us_available_time_s=d["us"]["us_time_s"])
    ref_x, ref_p, _ = filterpy_reference_3d(d, CFG_PLAIN)
    res = run_filter(NEEDLE, ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=d["roll"]),
                     UltrasoundStream(d["us"]["us_time_s"], d["us"]["us_z_m"], d["us"]["us_deflection_m"],
                                      d["us"]["us_sigma_m"], deflection_x_m=ux),
                     config=CFG_PLAIN).estimate
    assert res.state.shape == ref_x.shape == (SMALL, 10)
    scale = np.abs(ref_x).max(axis=0) + 1e-12
    assert np.max(np.abs(res.state - ref_x) / scale) < 1e-9
    assert np.allclose(res.final_cov, ref_p, rtol=1e-8, atol=1e-18)
    # tips from the reference state, world frame, each plane
    ok = np.isfinite(res.tip_m)
    g = MODEL.tip_map(NEEDLE, d["depth"])
    ty = np.array([g[k] @ world_of(ref_x[k], d["roll"][k])[0] for k in range(SMALL)])
    tx = np.array([g[k] @ world_of(ref_x[k], d["roll"][k])[1] for k in range(SMALL)])
    np.testing.assert_allclose(res.tip_m[ok], ty[ok], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.tip_x_m[ok], tx[ok], rtol=1e-8, atol=1e-12)


@pytest.mark.slow
def test_rts_smoother_equal_to_filterpy_in_both_planes():
    d = synthetic3d(n=SMALL // 2, roll0=-0.4, flips_at_m=(0.02 + 0.01 * (SMALL // 2 * 1e-3) * 0.3,),
                    flip_s=0.15)
    d["us"] = dict(d["us"], us_available_time_s=d["us"]["us_time_s"])
    _, _, (post_x, post_p, qs) = filterpy_reference_3d(d, CFG_PLAIN)
    n = post_x.shape[1]
    # filterpy's module-level smoother takes Qs[k] as the noise from k to k + 1
    sx, sp, _, _ = rts_smoother(post_x[:, :, None], post_p, Fs=[np.eye(n)] * post_x.shape[0],
                                Qs=list(qs[1:]) + [qs[0]])
    res = run3d(d["t"], d["depth"], d["w"], d["roll"], config=CFG_PLAIN, smooth=True, **d["us"])
    g = MODEL.tip_map(NEEDLE, d["depth"])
    ty = np.array([g[k] @ world_of(sx[k, :, 0], d["roll"][k])[0] for k in range(sx.shape[0])])
    tx = np.array([g[k] @ world_of(sx[k, :, 0], d["roll"][k])[1] for k in range(sx.shape[0])])
    ok = np.isfinite(res.tip_m)
    np.testing.assert_allclose(res.tip_m[ok], ty[ok], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(res.tip_x_m[ok], tx[ok], rtol=1e-7, atol=1e-12)
    # entry by entry, relative to the states' spreads (cross terms near zero are round-off)
    dd = np.sqrt(np.outer(np.diag(sp[-1]), np.diag(sp[-1])))
    np.testing.assert_allclose(res.final_cov / dd, sp[-1] / dd, rtol=1e-7, atol=1e-9)


def _rotate_sensor(w, theta):
    """The same world loads read by a sensor rolled by a further ``theta``: R(theta)^T per pair."""
    out = w.copy()
    rt = rot(np.array([theta]))[0].T
    out[:, [0, 1]] = w[:, [0, 1]] @ rt.T
    out[:, [3, 4]] = w[:, [3, 4]] @ rt.T
    return out


@pytest.mark.parametrize("variant", ["kf-us", "kf"])
def test_a_constant_roll_gives_the_same_world_frame_estimates_as_the_unrolled_log(variant):
    d = synthetic3d(n=2500, roll0=0.0)
    cfg = VARIANT_CONFIGS[variant].with_(noise_window=0)  # isotropic noise: a rotation changes nothing
    theta = 0.7
    flat = run3d(d["t"], d["depth"], d["w"], np.zeros(d["t"].size), config=cfg, planes=2, **d["us"])
    rolled = run3d(d["t"], d["depth"], _rotate_sensor(d["w"], theta), np.full(d["t"].size, theta),
                   config=cfg, **d["us"])
    ok = np.isfinite(flat.tip_m)
    assert ok.sum() > 2000
    for a, b in ((flat.tip_m, rolled.tip_m), (flat.tip_x_m, rolled.tip_x_m),
                 (flat.tip_sigma_m, rolled.tip_sigma_m), (flat.tip_x_sigma_m, rolled.tip_x_sigma_m)):
        np.testing.assert_allclose(b[ok], a[ok], rtol=1e-8, atol=1e-13)
    np.testing.assert_allclose(rolled.params_x[ok], flat.params_x[ok], rtol=1e-7, atol=1e-9)


def test_the_planar_path_is_kept_without_roll_or_x_data():
    d = synthetic3d(n=800, roll0=0.0)
    us = dict(d["us"])
    us.pop("us_deflection_x_m")
    a = run3d(d["t"], d["depth"], d["w"], None, **us)
    b = run3d(d["t"], d["depth"], d["w"], np.zeros(d["t"].size), **us,
              us_deflection_x_m=np.full(us["us_time_s"].size, np.nan))
    assert a.tip_x_m is None and b.tip_x_m is None
    np.testing.assert_array_equal(a.tip_m, b.tip_m)
    np.testing.assert_array_equal(a.tip_sigma_m, b.tip_sigma_m)
    assert a.state.shape[1] == 5


def _per_plane_planar(d, cfg=None):
    """Today's planar filter run per plane on the by-hand de-rotated log."""
    w = d["w"]
    R = rot(d["roll"])
    fw = np.einsum("nij,nj->ni", R, w[:, [0, 1]])
    mw = np.einsum("nij,nj->ni", R, w[:, [3, 4]])
    wy = np.zeros_like(w)
    wy[:, 1], wy[:, 3] = fw[:, 1], mw[:, 0]
    wx = np.zeros_like(w)
    wx[:, 1], wx[:, 3] = fw[:, 0], -mw[:, 1]  # plane x: F_b = Fx_W, M_b - c F_b = -My_W
    us = dict(d["us"])
    ux = us.pop("us_deflection_x_m")
    ry = run3d(d["t"], d["depth"], wy, config=cfg, planes=1, **us)
    rx = run3d(d["t"], d["depth"], wx, config=cfg, planes=1, **dict(us, us_deflection_m=ux))
    return ry.tip_m, rx.tip_m


def _err3d(ty, tx, d):
    return np.hypot(ty - d["tip_y"], tx - d["tip_x"])


def test_flips_are_followed_and_3d_kf_us_beats_the_per_plane_filter():
    d = synthetic3d(n=9000, seed=2, roll0=0.3, flips_at_m=(0.045, 0.075), flip_s=0.2)
    t = d["t"]
    res = run3d(t, d["depth"], d["w"], d["roll"], **d["us"])
    e3 = _err3d(res.tip_m, res.tip_x_m, d)
    e_pp = _err3d(*_per_plane_planar(d), d)
    ok = np.isfinite(e3) & np.isfinite(e_pp)
    assert e3[ok].mean() < 0.95 * e_pp[ok].mean()
    for b_f in (0.045, 0.075):
        tf = np.interp(b_f, d["depth"], t)
        before = np.nanmean(e3[(t > tf - 0.5) & (t < tf)])
        after = (t > tf) & (t < tf + 0.4)
        # the needle-frame tip load turns with the bevel: the error right after
        # the flip stays within about twice what it was, and well below the
        # per-plane filter's.  (Since the tip load's size is re-learnt at each
        # flip, rw_tip_n_per_sqrt_rad 0.45, the transient is 1.3-1.8x here, where
        # this synthetic world keeps it constant; on simulator version 3 not
        # re-learning it diverged: tests/cli/test_3d_reports.py,
        # test_simulated_flips_kf_us_beats_model3.)
        assert np.nanmean(e3[after]) < 2.2 * before
        assert np.nanmean(e3[after]) < 0.8 * np.nanmean(e_pp[after])
        late = (t > tf + 0.5) & (t < tf + 1.0)
        assert np.nanmean(e3[late]) < 1.3 * before
    cov = np.mean((np.abs(res.tip_m - d["tip_y"]) < res.tip_sigma_m)[ok])
    cov_x = np.mean((np.abs(res.tip_x_m - d["tip_x"]) < res.tip_x_sigma_m)[ok])
    assert 0.55 < cov < 0.9 and 0.55 < cov_x < 0.9


def test_kf_us_beats_model3_per_plane_in_3d_and_kf_is_no_worse():
    # the Done-when's comparison on simulated flips: model3 (the closed form,
    # model/, on the by-hand de-rotated wrench of each plane) against the truth
    from needlefuse.model import ClosedFormEstimator

    d = synthetic3d(n=9000, seed=1, roll0=1.3, flips_at_m=(0.045, 0.075))
    w = d["w"]
    R = rot(d["roll"])
    fw = np.einsum("nij,nj->ni", R, w[:, [0, 1]])
    mw = np.einsum("nij,nj->ni", R, w[:, [3, 4]])
    m3 = ClosedFormEstimator(NEEDLE, "model3")
    ty = m3.estimate(d["depth"], fw[:, 1], mw[:, 0] + C * fw[:, 1]).tip_m
    tx = m3.estimate(d["depth"], fw[:, 0], -mw[:, 1] + C * fw[:, 0]).tip_m
    e_m3 = _err3d(ty, tx, d)
    kf = run3d(d["t"], d["depth"], w, d["roll"], config=VARIANT_CONFIGS["kf"])
    kfus = run3d(d["t"], d["depth"], w, d["roll"], **d["us"])
    ok = np.isfinite(e_m3) & np.isfinite(kf.tip_m)
    mae = {k: e[ok].mean() for k, e in (("model3", e_m3), ("kf", _err3d(kf.tip_m, kf.tip_x_m, d)),
                                          ("kf-us", _err3d(kfus.tip_m, kfus.tip_x_m, d)))}
    assert mae["kf-us"] <= 0.45 * mae["model3"]
    assert mae["kf"] <= mae["model3"]


def test_kf_per_plane_sigma_reduces_to_the_planar_one_without_roll():
    # no roll: the planes decouple, and the two-plane kf's y sigma (its error in the
    # fuller world, fusion/_errormodel.py) is the planar kf's
    d = synthetic3d(n=1500, roll0=0.0)
    # fixed noise: the two-plane filter measures one isotropic noise for both
    # lateral pairs (measure_ft_noise_pairs), the planar one per channel
    cfg = VARIANT_CONFIGS["kf"].with_(noise_window=0)
    two = run3d(d["t"], d["depth"], d["w"], np.zeros(d["t"].size), config=cfg, planes=2)
    one = run3d(d["t"], d["depth"], d["w"], None, config=cfg, planes=1)
    ok = np.isfinite(one.tip_m)
    np.testing.assert_allclose(two.tip_m[ok], one.tip_m[ok], rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(two.tip_sigma_m[ok], one.tip_sigma_m[ok], rtol=1e-9)
    # the x plane: the planar kf on the x pair read as a plane (Fy := Fx, Mx := -My)
    wx = np.zeros_like(d["w"])
    wx[:, 1], wx[:, 3] = d["w"][:, 0], -d["w"][:, 4]
    onex = run3d(d["t"], d["depth"], wx, None, config=cfg.with_(noise_window=0), planes=1)
    twox = run3d(d["t"], d["depth"], d["w"], np.zeros(d["t"].size), config=cfg.with_(noise_window=0),
                 planes=2)
    np.testing.assert_allclose(twox.tip_x_m[ok], onex.tip_m[ok], rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(twox.tip_x_sigma_m[ok], onex.tip_sigma_m[ok], rtol=1e-9)


@pytest.mark.parametrize("variant", ["kf-us", "kf"])
def test_online_estimator_replays_the_batch_path_in_both_planes(variant):
    d = synthetic3d(n=2500, roll0=0.2, flips_at_m=(0.032,), flip_s=0.2)
    us = d["us"]
    ux = us["us_deflection_x_m"].copy()
    ux[1::4] = np.nan
    us = dict(us, us_deflection_x_m=ux)
    w = d["w"].copy()
    w[700, 0] += 5.0  # an Fx glitch: gated
    w[900, 4] = 1e300  # an implausible My
    cfg = VARIANT_CONFIGS[variant]
    run = run_filter(NEEDLE, ForceTorqueStream(d["t"], d["depth"], w, roll_rad=d["roll"]),
                     UltrasoundStream(us["us_time_s"], us["us_z_m"], us["us_deflection_m"], us["us_sigma_m"],
                                      us["us_available_time_s"], deflection_x_m=ux), config=cfg)
    res = run.estimate
    est = OnlineEstimator(NEEDLE, variant, planes=2)
    got = np.array([(e.tip_m, e.tip_sigma_m, e.tip_x_m, e.tip_x_sigma_m, e.skipped)
                    for e in feed_online(est, d["t"], d["depth"], w, us, d["roll"], ux)])
    skipped = got[:, 4].astype(bool)
    np.testing.assert_array_equal(skipped, ~np.isfinite(w).all(axis=1))
    for col, ref in enumerate((res.tip_m, res.tip_sigma_m, res.tip_x_m, res.tip_x_sigma_m)):
        np.testing.assert_array_equal(got[~skipped, col], ref[~skipped])
    assert est.ft_summary() == run.ft_summary()
    assert run.ft_summary()["implausible"] == 1
    if variant == "kf-us":
        assert run.ft_summary()["rejected"] >= 1 and bool(run.ft_rejected[700])
        assert est.ultrasound_summary()["used"] == int(res.us_used.sum())
    # the shape of both planes; the tip row is the shape row at L
    uy, sy, ux_, sx = est.deflection([0.1, L], planes="both")
    assert uy[-1] == pytest.approx(got[-1, 0], rel=1e-9, abs=1e-12)
    assert ux_[-1] == pytest.approx(got[-1, 2], rel=1e-9, abs=1e-12)
    assert sy[-1] == pytest.approx(got[-1, 1], rel=1e-9) and sx[-1] == pytest.approx(got[-1, 3], rel=1e-9)
    np.testing.assert_array_equal(est.deflection([0.1, L])[0], uy)


def test_a_planar_estimator_refuses_a_roll_and_an_x_detection():
    est = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)
    wrench = [0.0, 0.01, 0.0, -0.002, 0.0, 0.0]
    est.add_ft(0.0, 0.05, wrench, 0.0)
    with pytest.raises(ParameterError, match="planes=2"):
        est.add_ft(0.001, 0.05, wrench, 0.3)
    with pytest.raises(ParameterError, match="planes=2"):
        est.add_us(0.0, L, 0.0, deflection_x_m=1e-4)
    est.add_us(0.0, L, 0.0, deflection_x_m=np.nan)  # NaN x: y only, fine
    with pytest.raises(ParameterError):
        est.deflection([L], planes="both")


def test_warm_up_leaves_a_two_plane_estimator_as_new():
    a = OnlineEstimator(NEEDLE, "kf-us", planes=2)
    b = OnlineEstimator(NEEDLE, "kf-us", planes=2, warm_up=False)
    d = synthetic3d(n=400, roll0=0.5)
    for k in range(400):
        ea = a.add_ft(d["t"][k], d["depth"][k], d["w"][k], d["roll"][k])
        eb = b.add_ft(d["t"][k], d["depth"][k], d["w"][k], d["roll"][k])
        assert ea == eb or (ea.skipped and eb.skipped)
    assert a.ft_summary() == b.ft_summary()


def flip_recovery(seeds=range(6), bins=(-0.5, 0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 1.5), png=None):
    """The figure of docs/fusion.md: mean 3D tip error (mm) against time since a
    flip starts (180° in 0.2 s, two flips per insertion), per filter; with
    ``png`` also the curves at 20 ms resolution, drawn into that file."""
    variants = {
        "kf-us (needle-frame tip, default)": dict(config=None),
        "  same, no roll noise": dict(config=FilterConfig(rw_tip_n_per_sqrt_rad=0.0)),
        "  world-frame tip + roll noise": dict(config=FilterConfig(tip_in_needle_frame=False)),
        "  world-frame tip, no roll noise": dict(
            config=FilterConfig(tip_in_needle_frame=False, rw_tip_n_per_sqrt_rad=0.0)),
        "planar kf-us per plane, de-rotated": "per-plane",
        "kf (both planes)": dict(config=VARIANT_CONFIGS["kf"], us=False),
    }
    rows = {k: [] for k in variants}
    fine_edges = np.arange(-0.3, 1.5001, 0.02)
    fine = {k: [] for k in variants}
    coverage = []
    for seed in seeds:
        d = synthetic3d(n=9000, seed=seed, roll0=0.3 + seed, flips_at_m=(0.045, 0.075), flip_s=0.2)
        t = d["t"]
        for name, v in variants.items():
            if v == "per-plane":
                e = _err3d(*_per_plane_planar(d), d)
            else:
                us = d["us"] if v.get("us", True) else {}
                r = run3d(t, d["depth"], d["w"], d["roll"], config=v["config"], **us)
                e = _err3d(r.tip_m, r.tip_x_m, d)
                if v["config"] is None:
                    ok = np.isfinite(r.tip_m)
                    coverage.append([np.mean((np.abs(r.tip_m - d["tip_y"]) < r.tip_sigma_m)[ok]),
                                     np.mean((np.abs(r.tip_x_m - d["tip_x"]) < r.tip_x_sigma_m)[ok])])
            for b_f in (0.045, 0.075):
                tf = np.interp(b_f, d["depth"], t)
                rows[name].append([np.nanmean(e[(t >= tf + a) & (t < tf + b)])
                                   for a, b in zip(bins[:-1], bins[1:])])
                fine[name].append([np.nanmean(e[(t >= tf + a) & (t < tf + b)])
                                   for a, b in zip(fine_edges[:-1], fine_edges[1:])])
    head = " | ".join(f"{a:+.2f}..{b:.2f}" for a, b in zip(bins[:-1], bins[1:]))
    print(f"| filter | {head} |")
    print("|---|" + "---|" * (len(bins) - 1))
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{v * 1e3:.2f}" for v in np.mean(r, axis=0)) + " |")
    cov = np.array(coverage)
    print(f"kf-us 1-sigma coverage per trial: y {cov[:, 0].min():.2f}-{cov[:, 0].max():.2f}, "
          f"x {cov[:, 1].min():.2f}-{cov[:, 1].max():.2f}")
    if png:
        import matplotlib.pyplot as plt

        mid = 0.5 * (fine_edges[:-1] + fine_edges[1:])
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for name, r in fine.items():
            ax.plot(mid, np.mean(r, axis=0) * 1e3, label=name.strip())
        ax.axvspan(0.0, 0.2, color="0.9", zorder=0)
        ax.set_xlabel("time since the flip started (s); the flip takes 0.2 s (shaded)")
        ax.set_ylabel("mean 3D tip error (mm)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(png, dpi=110)


if __name__ == "__main__":
    import sys

    flip_recovery(png=sys.argv[1] if len(sys.argv) > 1 else None)


def test_pooled_noise_is_the_isotropic_sigma_and_turns_with_nothing():
    # Rayleigh: the median length of (N(0, s^2), N(0, s^2)) is s sqrt(2 ln 2); first
    # differences of white noise of sigma have s = sigma sqrt(2)
    from needlefuse.fusion._filter import measure_ft_noise_pairs

    rng = np.random.default_rng(3)
    n = 200_000
    fx, fy = rng.normal(0, 0.007, n), rng.normal(0, 0.007, n)
    mx, my = rng.normal(0, 4e-4, n), rng.normal(0, 4e-4, n)
    cfg = VARIANT_CONFIGS["kf-us"]
    rf, rm = measure_ft_noise_pairs(fx, fy, mx, my, cfg)
    assert np.sqrt(rf) == pytest.approx(0.007, rel=0.01)
    assert np.sqrt(rm) == pytest.approx(4e-4, rel=0.01)
    c, s = np.cos(0.9), np.sin(0.9)
    turned = measure_ft_noise_pairs(c * fx - s * fy, s * fx + c * fy, c * mx - s * my, s * mx + c * my, cfg)
    np.testing.assert_allclose(turned, (rf, rm), rtol=1e-12)

