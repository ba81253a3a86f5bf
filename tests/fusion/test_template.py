"""The grid template in the filter (format 1.1, issue 11): its reaction per plane
is a state, measured by the sensed template force or, without one, by the hole
constraint u(z_g) = 0.

Checked against independent truth: the template's rows from statics (the moment
of a point force about the sensor centre, turned into the rolled sensor frame)
and the textbook point-load deflection; the whole filter against filterpy's
KalmanFilter with those rows written out here; online == batch bit for bit; a
template that never reaches the free needle changes nothing; and the filter on
the hand-written template logs (tests/_template_logs.py, independent mechanics)
against their exact tips.
"""

import dataclasses

import numba
import numpy as np
import pytest
from _synthetic import detection_rows_ref, sensor_rows_ref
from _template_logs import template_trial
from filterpy.kalman import KalmanFilter

from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig, OnlineEstimator, run_filter
from needlefuse.fusion import _kernels as K
from needlefuse.fusion._filter import columns_of
from needlefuse.model import (
    ForceTorqueStream,
    Needle,
    ParameterError,
    UltrasoundStream,
    UnidentifiableError,
)

L, C, EI = 0.19, 0.05275, 0.0207
NEEDLE = Needle(length_m=L, clamp_offset_m=C, flexural_rigidity_nm2=EI)
CFG_PLAIN = FilterConfig(noise_window=0, gate_chi2=0.0, ft_gate_chi2=0.0)
PURE_PYTHON = bool(numba.config.DISABLE_JIT)


def _streams(tr, *, sensed=True, n=None):
    """ForceTorqueStream / UltrasoundStream of a hand-written TemplateTrial (first n samples)."""
    n = tr.time_s.size if n is None else n
    ft = ForceTorqueStream(tr.time_s[:n], tr.depth_m[:n], tr.wrench[:n], roll_rad=tr.roll_rad[:n],
                           template_force=tr.template_force[:n] if sensed else None)
    keep = tr.us["time_s"] <= tr.time_s[n - 1]
    us = UltrasoundStream(tr.us["time_s"][keep], tr.us["z_m"][keep], tr.us["deflection_m"][keep],
                          tr.us["sigma_m"][keep])
    return ft, us


def _point_load_eiu(z, s):
    """Textbook: EI u(z) of a unit force at s on a cantilever (Gere & Timoshenko)."""
    return z * z * (3 * s - z) / 6 if z <= s else s * s * (3 * z - s) / 6


def _template_sensor_rows(zg, roll):
    """Sensor channels [Fy, Mx, Fx, My] of a unit world R_y (column 0) and R_x
    (column 1) at z_g: the force and its moment r x F about the sensor centre
    (r = (0, 0, z_g + c)), turned into the sensor frame by R(theta)^T."""
    out = np.zeros((4, 2))
    if zg <= 0:
        return out
    r = np.array([0.0, 0.0, zg + C])
    ct, st = np.cos(roll), np.sin(roll)
    rt = np.array([[ct, st], [-st, ct]])  # R(theta)^T
    for col, f in enumerate((np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))):
        m = np.cross(r, f)
        fs = rt @ f[:2]
        ms = rt @ m[:2]
        out[:, col] = [fs[1], ms[0], fs[0], ms[1]]
    return out


@pytest.mark.parametrize("roll", [0.0, 0.4, np.pi / 2, -2.2])
def test_template_rows_from_statics_and_the_textbook_point_load(roll):
    cfg = VARIANT_CONFIGS["kf-us"]
    cols = columns_of(cfg, 2, True)
    plain = columns_of(cfg, 2)
    n = cols.shape[1]
    assert n == plain.shape[1] + 2
    for depth, gap in ((0.03, 0.02), (0.12, 0.02), (0.15, 0.06)):
        zg = max(L - depth - gap, 0.0)
        sc = np.zeros((12, n))
        K.ft_rows2(depth, roll, L, C, cols, sc, zg)
        rows = np.stack([sc[0], sc[1], sc[4], sc[5]])
        want = _template_sensor_rows(zg, roll) / zg if zg > 0 else np.zeros((4, 2))
        np.testing.assert_allclose(rows[:, n - 2 :], want, rtol=1e-12, atol=1e-15)
        # the tissue columns are the rows without a template, exactly
        sc0 = np.zeros((12, n - 2))
        K.ft_rows2(depth, roll, L, C, plain, sc0)
        np.testing.assert_array_equal(rows[:, : n - 2], np.stack([sc0[0], sc0[1], sc0[4], sc0[5]]))
        for z in (0.02, zg, 0.9 * L, L):
            for want, col in ((K.PLANE_Y, n - 2), (K.PLANE_X, n - 1)):
                g = np.zeros(n)
                K.shape_row2(z, depth, roll, L, EI, cols, want, g, zg)
                other = (n - 1) if col == n - 2 else (n - 2)
                # the state is m = R z_g: R = m / z_g bends the needle
                want_g = _point_load_eiu(z, zg) / (EI * zg) if zg > 0 else 0.0
                assert g[col] == pytest.approx(want_g, rel=1e-12, abs=1e-18)
                assert g[other] == 0.0


def _filterpy_template(tr, cfg, *, sensed, n):
    """The two-plane filter with the template written out for filterpy: 12 states
    (kf-us's 10, then m_y, m_x with R = m / z_g), F/T rows of test_3d plus the statics above,
    then per sample the template's measurements, detections on time."""
    t, b, roll, w = tr.time_s[:n], tr.depth_m[:n], tr.roll_rad[:n], tr.wrench[:n]
    tf = tr.template_force[:n]
    x0, p0 = cfg.prior(2, True)
    q = cfg.process_noise(2, True)
    m = x0.size
    kf = KalmanFilter(dim_x=m, dim_z=4)
    kf.x = x0.reshape(m, 1).copy()
    kf.P = p0.copy()
    kf.F = np.eye(m)
    r_ft = np.diag([cfg.ft_sigma_fy_n**2, cfg.ft_sigma_mx_nm**2] * 2)
    ut, uz, uy = tr.us["time_s"], tr.us["z_m"], tr.us["deflection_m"]
    keep = ut <= t[-1]
    ut, uz, uy = ut[keep], uz[keep], uy[keep]
    ur = tr.us["sigma_m"][keep] ** 2 + cfg.us_model_sigma_m**2
    slot = np.searchsorted(t, ut, side="right") - 1
    gap = tr.gap_m

    def zg_of(depth):
        return max((L - depth) - gap, 0.0)

    def det_row(depth, th, z):
        h = np.zeros((2, m))
        h[:, :10] = detection_rows_ref(depth, th, z)
        zg = zg_of(depth)
        if zg > 0:
            h[0, 10] = h[1, 11] = _point_load_eiu(z, zg) / (EI * zg)
        return h

    last = None
    xs = []
    for k in range(t.size):
        if np.isfinite(w[k]).all():
            dspan = 0.0 if last is None else abs(b[k] - b[last])
            tspan = 0.0 if last is None else t[k] - t[last]
            rspan = 0.0 if last is None else abs(roll[k] - roll[last])
            kf.Q = np.diag(q[0] * dspan + q[1] * tspan + q[2] * rspan)
            kf.predict()
            if b[k] >= cfg.min_depth_m:
                h = np.zeros((4, m))
                h[:, :10] = sensor_rows_ref(b[k], roll[k])
                zg = zg_of(b[k])
                h[:, 10:] = _template_sensor_rows(zg, roll[k]) / zg if zg > 0 else 0.0
                kf.update(np.array([[w[k, 1]], [w[k, 3]], [w[k, 0]], [w[k, 4]]]), R=r_ft, H=h)
                if zg > 0 and sensed:
                    for col, val in ((10, tf[k, 1]), (11, tf[k, 0])):
                        if np.isfinite(val):
                            hr = np.zeros((1, m))
                            hr[0, col] = 1.0 / zg
                            kf.update(np.array([[val]]), R=np.array([[cfg.template_force_sigma_n**2]]), H=hr)
                elif zg > 0 and last is not None:
                    # one hole reading's information per template_hole_interval_s
                    var = cfg.template_hole_sigma_m**2 * cfg.template_hole_interval_s / tspan
                    kf.update(np.zeros((2, 1)), R=np.eye(2) * var, H=det_row(b[k], roll[k], zg))
            last = k
        for j in np.flatnonzero(slot == k):
            kf.update(np.array([[uy[j]]]), R=np.array([[ur[j]]]), H=det_row(b[k], roll[k], uz[j])[:1])
        xs.append(kf.x[:, 0].copy())
    return np.array(xs), kf.P.copy()


@pytest.mark.parametrize("sensed", [True, False])
def test_equal_to_filterpy_with_the_template_rows(sensed):
    # g2 rolls by 0.7 rad and flips by pi at 70 mm; the template acts throughout
    tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)
    n = 450
    ft, us = _streams(tr, sensed=sensed, n=n)
    res = run_filter(NEEDLE, ft, us, config=CFG_PLAIN, template_gap_m=tr.gap_m).estimate
    ref_x, ref_p = _filterpy_template(tr, CFG_PLAIN, sensed=sensed, n=n)
    assert res.state.shape == ref_x.shape == (n, 12)
    assert res.state_names[-2:] == ("template_nm_y", "template_nm_x")
    scale = np.abs(ref_x).max(axis=0) + 1e-12
    assert np.max(np.abs(res.state - ref_x) / scale) < 1e-8
    dd = np.sqrt(np.outer(np.diag(ref_p), np.diag(ref_p)))
    np.testing.assert_allclose(res.final_cov / dd, ref_p / dd, rtol=1e-7, atol=1e-9)
    # the estimate carries the reaction [R_x, R_y] = m / z_g (W) and the tip includes its bending
    ok = np.isfinite(res.tip_m)
    zg = L - tr.depth_m[:n] - tr.gap_m
    r_est = res.state[ok][:, [11, 10]] / zg[ok, None]
    np.testing.assert_allclose(res.template.force_n[ok], r_est, rtol=1e-14)
    tissue = res.tip_m - res.state[:, 10] / zg * zg**2 * (3 * L - zg) / (6 * EI)
    g = res.load_model.tip_map(NEEDLE, tr.depth_m[:n])
    np.testing.assert_allclose(tissue[ok], np.einsum("nk,nk->n", g, res.params)[ok], rtol=1e-9, atol=1e-12)


def _online(tr, variant, *, sensed, n, us, available_s=None):
    """An online estimator fed the first n samples live, each detection (index order) once
    ``available_s`` (default: its acquisition time) has come; (estimator, estimates)."""
    at = us.time_s if available_s is None else available_s
    est = OnlineEstimator(NEEDLE, variant, planes=2, template_gap_m=tr.gap_m)
    j = 0
    got = []
    for k in range(n):
        while variant != "kf" and j < us.time_s.size and at[j] <= tr.time_s[k]:
            est.add_us(us.time_s[j], us.z_m[j], us.deflection_m[j], us.sigma_m[j])
            j += 1
        e = est.add_ft(tr.time_s[k], tr.depth_m[k], tr.wrench[k], tr.roll_rad[k],
                       template_force=tr.template_force[k] if sensed else None)
        got.append((e.tip_m, e.tip_sigma_m, e.tip_x_m, e.tip_x_sigma_m, e.skipped))
    return est, np.array(got)


@pytest.mark.parametrize(("variant", "sensed"), [("kf-us", True), ("kf-us", False), ("kf", True)])
def test_online_estimator_replays_the_batch_path_with_a_template(variant, sensed):
    tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)
    n = 500
    ft, us = _streams(tr, sensed=sensed, n=n)
    # detections arrive 70 ms late: replays over the template rows
    us = dataclasses.replace(us, available_time_s=us.time_s + 0.07)
    run = run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS[variant], template_gap_m=tr.gap_m)
    res = run.estimate
    est, got = _online(tr, variant, sensed=sensed, n=n, us=us, available_s=us.available_time_s)
    skipped = got[:, 4].astype(bool)
    np.testing.assert_array_equal(skipped, ~np.isfinite(tr.wrench[:n]).all(axis=1))
    for col, ref in enumerate((res.tip_m, res.tip_sigma_m, res.tip_x_m, res.tip_x_sigma_m)):
        np.testing.assert_array_equal(got[~skipped, col], ref[~skipped])
    np.testing.assert_array_equal(est.state, res.state[-1])
    assert est.state_names == res.state_names
    assert est.ft_summary() == run.ft_summary()
    # the online shape includes the template's bending: at L it is the tip
    uy, sy, ux, sx = est.deflection([0.1, L], planes="both")
    assert uy[-1] == pytest.approx(got[-1, 0], rel=1e-9, abs=1e-12)
    assert sx[-1] == pytest.approx(got[-1, 3], rel=1e-9)


def test_a_template_that_never_reaches_the_free_needle_changes_nothing():
    # gap 0.2 m > L: z_g <= 0 throughout; batch is bit-identical to no template,
    # and so is an online estimator that carries the (never acting) template states
    tr = template_trial("g1", "gelatin", seed=5, gap=0.2, dropped_template=())
    n = 300
    ft, us = _streams(tr, n=n)
    for variant in ("kf-us", "kf"):
        cfg = VARIANT_CONFIGS[variant]
        a = run_filter(NEEDLE, ft, us, config=cfg, template_gap_m=0.2, planes=2).estimate
        bare = dataclasses.replace(ft, template_force=None)
        b = run_filter(NEEDLE, bare, us, config=cfg, planes=2).estimate
        np.testing.assert_array_equal(a.tip_m, b.tip_m)
        np.testing.assert_array_equal(a.tip_sigma_m, b.tip_sigma_m)
        np.testing.assert_array_equal(a.state, b.state)
        assert a.template is None and a.state_names == b.state_names
        _, got = _online(tr, variant, sensed=True, n=n, us=us)
        ok = ~got[:, 4].astype(bool)
        np.testing.assert_array_equal(got[ok, 0], b.tip_m[ok])
        np.testing.assert_array_equal(got[ok, 1], b.tip_sigma_m[ok])


def test_an_unsensed_template_needs_ultrasound():
    tr = template_trial("g1", "gelatin", seed=1)
    ft, us = _streams(tr, sensed=False, n=300)
    with pytest.raises(UnidentifiableError, match="template"):
        run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf"], template_gap_m=tr.gap_m)
    with pytest.raises(UnidentifiableError, match="ultrasound"):
        run_filter(NEEDLE, ft, None, config=VARIANT_CONFIGS["kf-us"], template_gap_m=tr.gap_m)
    with pytest.raises(ParameterError, match="planes"):
        run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], template_gap_m=tr.gap_m, planes=1)
    with pytest.raises(ParameterError, match="planes=2"):
        OnlineEstimator(NEEDLE, "kf-us", template_gap_m=0.02, warm_up=False)
    est = OnlineEstimator(NEEDLE, "kf-us", planes=2, warm_up=False)
    with pytest.raises(ParameterError, match="template_gap_m"):
        est.add_ft(0.0, 0.05, np.zeros(6), template_force=[0.0, 0.1])


def test_a_tight_sensed_force_is_the_known_load_of_the_closed_forms():
    """With a near-exact template reading the filter equals the filter on the
    tissue-only wrench (the template's share taken out by statics, turned into
    the rolled sensor frame by hand) plus the template's own tip bending: the
    reaction state only carries the reading into the rows."""
    tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07, dropped_template=())
    n = 500
    ft, _ = _streams(tr, n=n)
    cfg = VARIANT_CONFIGS["kf"].with_(template_force_sigma_n=1e-7, noise_window=0)
    got = run_filter(NEEDLE, ft, None, config=cfg, template_gap_m=tr.gap_m).estimate
    zg = np.maximum(L - tr.depth_m[:n] - tr.gap_m, 0.0)
    ws = tr.wrench[:n].copy()
    for k in range(n):
        share = _template_sensor_rows(zg[k], tr.roll_rad[k]) @ tr.template_force[k, [1, 0]]
        ws[k, [1, 3, 0, 4]] -= share
    plain = run_filter(NEEDLE, ForceTorqueStream(tr.time_s[:n], tr.depth_m[:n], ws, roll_rad=tr.roll_rad[:n]),
                       None, config=cfg, planes=2).estimate
    r_tip = tr.template_force[:n] * (zg**2 * (3 * L - zg) / (6 * EI))[:, None]
    ok = np.isfinite(got.tip_m)
    # the template bends the tip by millimetres; the two agree to a micrometre
    assert np.nanmax(np.abs(r_tip[:, 1])) > 0.3e-3
    np.testing.assert_allclose(got.tip_m[ok], (plain.tip_m + r_tip[:, 1])[ok], rtol=0, atol=1e-6)
    np.testing.assert_allclose(got.tip_x_m[ok], (plain.tip_x_m + r_tip[:, 0])[ok], rtol=0, atol=1e-6)


def _tip_errors(tr, est):
    """(error, sigma) of the y tip at the reference times (interpolated over valid samples)."""
    ok = np.isfinite(est.tip_m)
    keep = (tr.ref_time_s >= tr.time_s[0]) & (tr.ref_time_s <= tr.time_s[-1])
    rt = tr.ref_time_s[keep]
    e = np.interp(rt, tr.time_s[ok], est.tip_m[ok]) - tr.ref_y_m[keep]
    s = np.interp(rt, tr.time_s[ok], est.tip_sigma_m[ok])
    return e, s


def test_kf_us_without_a_sensed_force_on_hand_written_template_logs():
    """Gap 20 mm, the tips from independent mechanics: ultrasound beyond the
    template resolves what F/T cannot.  Read as a free cantilever (no template
    state) the same filter is worse, though not by much: its detections near
    the tip pin the tip, and the tip load absorbs most of the template's
    bending (0.16 vs 0.14 mm here; the F/T-only model3 is 0.69 mm off that way,
    issue 11)."""
    trials = [template_trial("g1", "gelatin", seed=1),
              template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)]
    errs, sigs, free = [], [], []
    for tr in trials:
        ft, us = _streams(tr, sensed=False)
        est = run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], template_gap_m=tr.gap_m).estimate
        e, s = _tip_errors(tr, est)
        errs.append(e)
        sigs.append(s)
        ignore = run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], planes=2).estimate
        free.append(_tip_errors(tr, ignore)[0])
    e, s = np.concatenate(errs), np.concatenate(sigs)
    mae = np.mean(np.abs(e))
    cover = np.mean(np.abs(e) <= s)
    assert mae < 0.16e-3
    assert 0.45 <= cover <= 0.99
    assert np.mean(np.abs(np.concatenate(free))) > 1.1 * mae


def test_the_template_reaching_the_clamp_and_stopping():
    """Gap 60 mm to 150 mm: z_g reaches 0 at b = 130 mm, where the exact hole
    constraint needs R ~ 1/z_g (the log reads -61 N at z_g = 0.2 mm).  The state
    m = R z_g stays finite there, so without a sensed force kf-us follows it and
    goes on after the template stops acting; read as a free cantilever it is
    millimetres off."""
    tr = template_trial("g3", "gelatin", seed=3, gap=0.06, final_depth=0.15, dropped_template=(50, 550))
    zg = L - tr.depth_m - tr.gap_m
    assert np.nanmin(tr.template_force[zg > 0, 1]) < -50 and (zg <= 0).sum() > 50
    ft, us = _streams(tr, sensed=False)
    est = run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], template_gap_m=tr.gap_m).estimate
    e, _ = _tip_errors(tr, est)
    after = tr.ref_time_s[(tr.ref_time_s >= tr.time_s[0]) & (tr.ref_time_s <= tr.time_s[-1])] > np.interp(
        0.0, -zg, tr.time_s)
    assert np.mean(np.abs(e)) < 0.25e-3 and np.mean(np.abs(e[after])) < 0.25e-3
    # where the template no longer acts the reported reaction is NaN
    assert np.isnan(est.template.force_n[zg <= 0]).all()
    free = run_filter(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], planes=2).estimate
    assert np.mean(np.abs(_tip_errors(tr, free)[0])) > 10 * np.mean(np.abs(e))


@pytest.fixture(scope="module")
def sim_template_logs(tmp_path_factory):
    """The simulator's template preset (gelatin 160, gap 20 mm, 140 mm), sensed and not:
    an independent implementation (FE beam with the hole as a stiff spring with
    25 um play, tissue springs, sensor noise and drift of the template cell)."""
    from needlefuse.data import simulate_template_benchmark, write_log

    d = tmp_path_factory.mktemp("simtpl")
    out = {}
    for sensed in (True, False):
        log = simulate_template_benchmark(0, n_trials=6, sensed=sensed)["gelatin-160"]
        out[sensed] = d / f"sensed{int(sensed)}.h5"
        write_log(log, out[sensed])
    return out


@pytest.mark.slow
@pytest.mark.skipif(PURE_PYTHON, reason="12 simulated 140 mm insertions: minutes without the JIT "
                    "(the kernels equal their pure-Python reference in the other tests)")
def test_on_simulated_template_logs(sim_template_logs):
    """Issue 11's Done-when on the simulator's preset: with the sensed force kf
    is no worse than model3; without it model3 and kf are unidentifiable and
    kf-us reaches mae_mm <= 0.12 with coverage_1sigma within 0.45-0.92."""
    from needlefuse.cli.evaluation import evaluate_logs

    rows = {(s, r["model"]): r for s, p in sim_template_logs.items()
            for r in evaluate_logs([str(p)], ["model3", "kf", "kf-us"]).results}
    assert rows[(True, "kf")]["mae_mm"] <= rows[(True, "model3")]["mae_mm"]
    for m in ("model3", "kf"):
        assert rows[(False, m)]["status"] == "unidentifiable"
    kfus = rows[(False, "kf-us")]
    assert kfus["status"] == "ok"
    assert kfus["mae_mm"] <= 0.12
    assert 0.45 <= kfus["coverage_1sigma"] <= 0.92
