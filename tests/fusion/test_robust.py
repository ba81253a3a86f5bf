"""Hostile input, glitches and faults (issue 9): each test is a reproduction.

Sensor glitches (finite F/T spikes), finite extremes that overflow the state,
far-future and too-early detections, and wrongly typed online input.
"""

import math

import numba
import numpy as np
import pytest
from _synthetic import NEEDLE, L, synthetic
from _synthetic import run_arrays as _run

from needlefuse.data import simulate_log
from needlefuse.fusion import (
    VARIANT_CONFIGS,
    FilterConfig,
    OnlineEstimator,
    filter_insertion,
    run_filter,
)
from needlefuse.model import DataError, ForceTorqueStream, UltrasoundStream

PURE_PYTHON = bool(numba.config.DISABLE_JIT)
# the pure-Python pass (kernels as Python loops) runs a shorter stretch of the trial
TRIAL_END_S = 8.0 if PURE_PYTHON else math.inf

#: (row, Fy spike N): 3-5 finite spikes of 10-1000 N, each with a matching Mx spike
SPIKES = ((2500, 10.0), (3700, 1000.0), (5200, -300.0), (6400, 100.0))


def _feed_online(est, t, depth, w, ut=(), uz=(), uy=(), sg=(), ua=()):
    """Feed samples in order and each detection when available; the estimates."""
    order = np.lexsort((np.asarray(ut), np.asarray(ua))) if len(ut) else []
    j, out = 0, []
    for k in range(len(t)):
        while j < len(order) and ua[order[j]] <= t[k]:
            d = order[j]
            est.add_us(ut[d], uz[d], uy[d], sg[d])
            j += 1
        out.append(est.add_ft(t[k], depth[k], w[k]))
    return out


@pytest.fixture(scope="module")
def trial():
    log = simulate_log("gelatin-160", n_trials=1, seed=3)
    tr = log.trials["t1"]
    keep = tr.ft.time_s <= TRIAL_END_S
    ft = ForceTorqueStream(tr.ft.time_s[keep], tr.ft.depth_m[keep], np.array(tr.ft.wrench)[keep])
    uk = tr.us.time_s <= TRIAL_END_S - 0.5
    us = UltrasoundStream(*(None if a is None else np.asarray(a)[uk] for a in (
        tr.us.time_s, tr.us.z_m, tr.us.deflection_m, tr.us.sigma_m, tr.us.available_time_s)))
    rk = tr.reference.tip.time_s <= TRIAL_END_S
    return log.needle, ft, us, tr.reference.tip.time_s[rk], tr.reference.tip.deflection_m[rk]


def _spiked(ft):
    w = np.array(ft.wrench, dtype=float)
    for row, f in SPIKES:
        w[row, 1] += f
        w[row, 3] -= f  # N·m: the moment channel glitches with it
    return ForceTorqueStream(ft.time_s, ft.depth_m, w)


def _mae(res, ref_t, ref_y):
    return float(np.nanmean(np.abs(np.interp(ref_t, res.time_s, res.tip_m) - ref_y)))


# -- 1. F/T glitches ------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["kf", "kf-us"])
def test_a_few_finite_ft_spikes_do_not_poison_the_filter(trial, variant):
    """Issue 9: one 1000 N / -1000 N·m row took kf from 0.26 to 65 mm MAE and made
    kf-us reject most later good detections."""
    needle, ft, us, ref_t, ref_y = trial
    cfg = VARIANT_CONFIGS[variant]
    us = us if cfg.use_ultrasound else None
    clean = run_filter(needle, ft, us, config=cfg)
    spiked = run_filter(needle, _spiked(ft), us, config=cfg)
    assert _mae(spiked.estimate, ref_t, ref_y) <= 1.10 * _mae(clean.estimate, ref_t, ref_y)
    if us is not None:
        rej_clean = int((~clean.estimate.us_used).sum())
        rej_spiked = int((~spiked.estimate.us_used).sum())
        assert abs(rej_spiked - rej_clean) <= 1
    # exactly the spiked rows were rejected, and none of the clean log's
    assert clean.ft_summary()["rejected"] == 0
    # by the gate, or (beyond 50 N) by the plausibility bound
    out = spiked.ft_rejected | spiked.ft_implausible
    assert np.flatnonzero(out).tolist() == [row for row, _ in SPIKES]
    summary = spiked.ft_summary()
    assert summary["rejected"] + summary["implausible"] == len(SPIKES)
    assert sum(spiked.ft_summary().values()) == len(ft.time_s)


def test_online_ft_summary_and_estimates_equal_the_batch_path_with_spikes(trial):
    needle, ft, us, _, _ = trial
    n = 4000 if PURE_PYTHON else 7000
    sp = _spiked(ft)
    t, b, w = sp.time_s[:n], sp.depth_m[:n], np.array(sp.wrench)[:n]
    keep = us.time_s < t[-1] - 0.2
    ut, uz, uy, sg, ua = (np.asarray(a)[keep] for a in (
        us.time_s, us.z_m, us.deflection_m, us.sigma_m, us.available_time_s))
    run = run_filter(needle, ForceTorqueStream(t, b, w), UltrasoundStream(ut, uz, uy, sg, ua))
    est = OnlineEstimator(needle, "kf-us")
    out = _feed_online(est, t, b, w, ut, uz, uy, sg, ua)
    ok = ~np.array([e.skipped for e in out])  # the log's dropped rows: NaN in batch
    np.testing.assert_array_equal(ok, np.isfinite(run.estimate.tip_m))
    np.testing.assert_array_equal(np.array([e.tip_m for e in out])[ok], run.estimate.tip_m[ok])
    assert est.ft_summary() == run.ft_summary()
    summary = est.ft_summary()
    assert summary["rejected"] + summary["implausible"] == sum(row < n for row, _ in SPIKES) >= 2
    assert est.ultrasound_summary()["rejected"] == int((~run.estimate.us_used).sum())


def test_a_persistent_step_opens_the_gate_instead_of_locking_the_filter_out():
    """A real, lasting change beyond the gate (here +0.5 N on Fy from sample 1500)
    is rejected only for ft_gate_max_run_s, then used: the gate cannot lock out."""
    t, depth, w, _, _ = synthetic(n=2500, nan_rows=())
    w[1500:, 1] += 0.5
    cfg = VARIANT_CONFIGS["kf"]
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), config=cfg)
    rejected = np.flatnonzero(run.ft_rejected)
    assert rejected.size > 0 and rejected[0] == 1500
    assert (t[rejected[-1]] - t[1500]) <= cfg.ft_gate_max_run_s + 1.5e-3
    assert run.counts["used"] > 2400
    # with the gate open the filter follows the new force, as without a gate
    no_gate = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), config=cfg.with_(ft_gate_chi2=0.0))
    assert abs(run.estimate.tip_m[-1] - no_gate.estimate.tip_m[-1]) < 0.05 * abs(no_gate.estimate.tip_m[-1])


def test_clean_logs_reach_no_ft_gate_and_no_bound(trial):
    """The protections are invisible on clean data: the largest F/T NIS of a clean
    trial stays far below the gate (documented in docs/fusion.md)."""
    needle, ft, us, _, _ = trial
    run = run_filter(needle, ft, us)
    assert np.nanmax(run.ft_nis) < FilterConfig().ft_gate_chi2 / 3
    assert run.counts["rejected"] == run.counts["implausible"] == run.counts["reset"] == 0


# -- 2. finite extremes -----------------------------------------------------------------


def test_fy_of_plus_minus_1_7e308_is_implausible_and_leaves_the_state_finite():
    """Issue 9: two samples with Fy = +-1.7e308 left the state NaN for ever, skipped=False."""
    t, depth, w, us, _ = synthetic(n=1500, nan_rows=())
    w[800, 1], w[801, 1] = 1.7e308, -1.7e308
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w))
    assert np.isfinite(run.estimate.tip_m).all() and np.isfinite(run.estimate.state).all()
    assert run.counts["implausible"] == 2 and run.counts["reset"] == 0
    est = OnlineEstimator(NEEDLE, "kf-us")
    out = _feed_online(est, t, depth, w)
    assert all(math.isfinite(e.tip_m) and math.isfinite(e.tip_sigma_m) for e in out)
    assert np.isfinite(est.state).all() and est.ft_summary()["implausible"] == 2


@pytest.mark.parametrize("variant", ["kf", "kf-us"])
def test_a_state_that_overflows_restarts_from_the_prior_and_is_flagged(variant):
    """Without the gate and the bound, the same two samples overflow the state: it
    restarts from the prior, the sample is skipped and counted, then it recovers."""
    t, depth, w, _, _ = synthetic(n=1500, nan_rows=())
    w[800, 1], w[801, 1] = 1.7e308, -1.7e308
    cfg = VARIANT_CONFIGS[variant].with_(ft_gate_chi2=0.0, ft_max_fy_n=math.inf, ft_max_mx_nm=math.inf)
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), config=cfg)
    reset = np.flatnonzero(run.reset)
    assert reset.size >= 1 and run.counts["reset"] == reset.size
    assert np.isnan(run.estimate.tip_m[reset]).all()
    ok = ~run.reset
    assert np.isfinite(run.estimate.tip_m[ok]).all() and np.isfinite(run.estimate.tip_sigma_m[ok]).all()
    assert np.isfinite(run.estimate.state).all()
    # it recovers: the end of the insertion as without the glitch, to a few percent
    w_clean = w.copy()
    w_clean[800:802] = w[799]
    clean = filter_insertion(NEEDLE, ForceTorqueStream(t, depth, w_clean), config=cfg)
    assert abs(run.estimate.tip_m[-1] - clean.tip_m[-1]) < 0.05 * abs(clean.tip_m[-1])
    est = OnlineEstimator(NEEDLE, variant, config=cfg)
    out = _feed_online(est, t, depth, w)
    skipped = np.array([e.skipped for e in out])
    np.testing.assert_array_equal(skipped, run.reset)
    tips = np.array([e.tip_m for e in out])
    np.testing.assert_array_equal(tips[ok], run.estimate.tip_m[ok])
    sig = np.array([e.tip_sigma_m for e in out])
    np.testing.assert_array_equal(sig[ok], run.estimate.tip_sigma_m[ok])
    assert est.ft_summary() == run.ft_summary()


def test_a_time_gap_of_1e300_s_never_reports_a_non_finite_estimate():
    """Issue 9: a gap of 1e300 s left the state NaN for ever with skipped=False."""
    est = OnlineEstimator(NEEDLE, "kf-us")
    wrench = [0.0, 0.05, 0.0, -0.05 * (L + NEEDLE.clamp_offset_m), 0.0, 0.0]
    for k in range(300):
        est.add_ft(k * 1e-3, 0.05, wrench)
    out = [est.add_ft(1e300 * (i + 1), 0.05, wrench) for i in range(3)]
    assert all(e.skipped for e in out)
    assert all(math.isfinite(e.tip_m) and math.isfinite(e.tip_sigma_m) for e in out)
    assert np.isfinite(est.state).all() and np.isfinite(est.covariance).all()
    assert est.ft_summary()["reset"] == 3
    t = np.concatenate([np.arange(300) * 1e-3, 1e300 * np.arange(1, 4)])
    run = run_filter(NEEDLE, ForceTorqueStream(t, np.full(t.size, 0.05), np.tile(wrench, (t.size, 1))))
    assert run.reset[300:].all() and np.isnan(run.estimate.tip_m[300:]).all()
    assert np.isfinite(run.estimate.tip_m[:300]).all()


# -- 3. far-future detections -------------------------------------------------------------


def test_a_detection_stamped_beyond_the_horizon_is_refused_online():
    est = OnlineEstimator(NEEDLE, "kf-us")
    est.add_ft(0.0, 0.05, [0, 0.01, 0, -0.002, 0, 0])
    horizon = est.config.us_future_horizon_s
    with pytest.raises(DataError, match="us_future_horizon_s"):
        est.add_us(1.7e9, L, 0.0)  # an epoch time by mistake
    with pytest.raises(DataError, match="us_future_horizon_s"):
        est.add_us(horizon + 1e-3, L, 0.0)
    est.add_us(horizon, L, 0.0)  # at the horizon: pending
    assert est.ultrasound_summary()["pending"] == 1


def test_far_future_detection_in_a_log_is_ignored_by_the_batch_path():
    t, depth, w, us, _ = synthetic(n=1500)
    bad = {k: np.append(v, v[-1]) for k, v in us.items()}
    bad["us_time_s"][-1] = 1.7e9  # acquired "now + 54 years", available at 1 s
    bad["us_available_time_s"][-1] = 1.0
    res, ref = _run(t, depth, w, **bad), _run(t, depth, w, **us)
    np.testing.assert_array_equal(res.tip_m, ref.tip_m)
    assert not res.us_used[-1]


# (that add_ft's cost does not grow with pending detections is a speed figure:
# benchmarks/bench_online.py measures it, docs/performance.md records it)


# -- 4. detections before any F/T data ----------------------------------------------------


def _with_early_outlier(us):
    """A 40 mm outlier acquired (and available) before the first F/T sample at 0.05 s."""
    first = dict(us_time_s=0.01, us_z_m=L - 0.004, us_deflection_m=0.04, us_sigma_m=0.15e-3,
                 us_available_time_s=0.02)
    return {k: np.concatenate([[first[k]], us[k] + 0.05 * (k.endswith("time_s"))]) for k in us}


def test_an_outlier_before_the_first_ft_sample_is_gated_not_fused_against_the_prior():
    """Issue 9: fused against the bare prior, a 40 mm outlier made every good
    detection fail the gate.  Held until the first F/T update, it is gated."""
    t, depth, w, us, _ = synthetic(n=1500 if PURE_PYTHON else 3000)
    t = t + 0.05
    early = _with_early_outlier(us)
    res = _run(t, depth, w, **early)
    shifted = {k: v[1:] for k, v in early.items()}
    ref = _run(t, depth, w, **shifted)
    assert not res.us_used[0]
    np.testing.assert_array_equal(res.us_used[1:], ref.us_used)
    np.testing.assert_array_equal(res.tip_m, ref.tip_m)
    # online: the detection arrives before any add_ft; the same result
    est = OnlineEstimator(NEEDLE, "kf-us")
    est.add_us(early["us_time_s"][0], early["us_z_m"][0], early["us_deflection_m"][0], 0.15e-3)
    assert est.ultrasound_summary()["pending"] == 1
    out = _feed_online(est, t, depth, w, *(shifted[k] for k in (
        "us_time_s", "us_z_m", "us_deflection_m", "us_sigma_m", "us_available_time_s")))
    ok = np.isfinite(w).all(axis=1)  # dropped rows: NaN in batch, flagged online
    np.testing.assert_array_equal(np.array([e.tip_m for e in out])[ok], res.tip_m[ok])
    assert np.array_equal([e.skipped for e in out], ~ok)
    assert est.ultrasound_summary()["rejected"] == int((~res.us_used).sum())


def test_a_good_detection_before_the_first_deep_sample_is_used_after_the_first_update():
    """Held, not lost: a good early detection is applied right after the first update."""
    t, depth, w, us, _ = synthetic(n=1200, nan_rows=())
    depth = depth.copy()
    depth[:100] = 0.001  # shallow: no F/T update before sample 100
    one = {k: v[:1] for k, v in us.items()}
    one["us_time_s"][:] = 0.02
    one["us_available_time_s"][:] = 0.03
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w),
                     UltrasoundStream(*(one[k] for k in ("us_time_s", "us_z_m", "us_deflection_m",
                                                        "us_sigma_m", "us_available_time_s"))))
    assert run.estimate.us_used[0] and not run.us_held[0]
    assert run.counts["shallow"] == 100
    # nothing fused before the first update: the state is the prior until sample 100
    x0 = FilterConfig().prior()[0]
    np.testing.assert_array_equal(run.estimate.state[99], x0)


# -- 5. types and ranges online -----------------------------------------------------------


@pytest.mark.parametrize("wrench", ["123456", b"123456", [0, "1", 0, 0, 0, 0], [0, None, 0, 0, 0, 0],
                                    np.array(list("123456")), {"a": 1}, [True] * 6, 7.0,
                                    np.zeros((1, 6))])
def test_add_ft_refuses_what_is_not_six_real_numbers(wrench):
    est = OnlineEstimator(NEEDLE, "kf")
    with pytest.raises(DataError, match="wrench"):
        est.add_ft(0.0, 0.05, wrench)
    assert est.n_samples == 0


def test_add_ft_accepts_numbers_of_any_real_type():
    est = OnlineEstimator(NEEDLE, "kf")
    a = est.add_ft(0.0, 0.05, [0, 0.01, 0, -0.002, 0, 0])
    b = est.add_ft(np.float32(1e-3), np.float64(0.05), np.array([0, 1, 0, 0, 0, 0], dtype=np.int64))
    c = est.add_ft(2e-3, 0.05, (0.0, np.float32(0.01), 0, -0.002, 0, 0))
    assert not (a.skipped or b.skipped or c.skipped) and est.n_samples == 3
    with pytest.raises(DataError, match="time_s"):
        est.add_ft("0.1", 0.05, [0] * 6)
    with pytest.raises(DataError, match="z_m"):
        est.add_us(0.0, "0.1", 0.0)


def test_deflection_refuses_positions_off_the_needle_like_add_us():
    est = OnlineEstimator(NEEDLE, "kf-us")
    est.add_ft(0.0, 0.05, [0, 0.01, 0, -0.002, 0, 0])
    for bad in ([0.0, L + 1e-3], -1e-3, [np.nan], ["0.1"]):
        with pytest.raises(DataError, match="z_m"):
            est.deflection(bad)
    mean, sigma = est.deflection([0.0, L])
    assert mean.shape == sigma.shape == (2,)
