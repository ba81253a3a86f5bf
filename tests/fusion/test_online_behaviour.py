"""The online estimator across its buffer's trims, and at its input bounds (issue 24).

The online estimator keeps ``history_s`` of samples and forgets older ones
(once its buffer is full); its summaries are totals
since the start.  The other online/batch comparisons run 4000 samples without
the JIT, below the first trim, so a trim's bookkeeping went untested in the
pure-Python pass (the one mutation testing uses).  The truth here is the batch
path (:func:`run_filter`), which keeps every sample, and counts by
construction (how many detections were fed, how many were too late).
"""

import numba
import numpy as np
import pytest
from _synthetic import NEEDLE, L, feed_online, synthetic

from needlefuse.fusion import VARIANT_CONFIGS, OnlineEstimator, run_filter
from needlefuse.model import ForceTorqueStream, UltrasoundStream

#: the buffer's first size: the first trim comes when it is full (the size is the estimator's
#: choice, 2.5 x the kept window rounded up; read, not assumed, so the trims stay covered)
CAP = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)._cap
# past the first trim (the JIT run: past two)
N = CAP + 800 if numba.config.DISABLE_JIT else 2 * CAP + 800
#: F/T glitches, rejected by the gate before and after trims; two dropped rows
SPIKES = tuple(r for r in (1000, CAP // 2, CAP + 100, 2 * CAP - 500) if r < N)
NAN_ROWS = (7, N - 300)


def _world():
    t, depth, w, us, _ = synthetic(n=N, nan_rows=NAN_ROWS, outlier=30)
    for r in SPIKES:
        w[r, 1] += 10.0
        w[r, 3] -= 1.0
    ut, uz, uy, sg, ua = (np.asarray(us[k], dtype=float).copy() for k in (
        "us_time_s", "us_z_m", "us_deflection_m", "us_sigma_m", "us_available_time_s"))
    # two detections that arrive too late (more than history_s = 2 s after acquisition)
    for i in (10, 40):
        ua[i] = ut[i] + 2.5
    return t, depth, w, (ut, uz, uy, sg, ua)


@pytest.fixture(scope="module")
def runs():
    t, depth, w, us = _world()
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), UltrasoundStream(*us),
                     config=VARIANT_CONFIGS["kf-us"])
    est = OnlineEstimator(NEEDLE, "kf-us")
    keys = ("us_time_s", "us_z_m", "us_deflection_m", "us_sigma_m", "us_available_time_s")
    out = feed_online(est, t, depth, w, dict(zip(keys, us)))
    # samples were forgotten: once (a first trim), or twice (then more than a buffer's worth)
    assert est._base > (0 if numba.config.DISABLE_JIT else CAP), (est._base, CAP)
    return t, us, run, est, out


def test_online_equals_batch_across_buffer_trims(runs):
    t, us, run, est, out = runs
    assert est.n_samples == N
    tip = np.array([e.tip_m for e in out])
    ok = ~np.array([e.skipped for e in out])
    np.testing.assert_array_equal(ok, np.isfinite(run.estimate.tip_m))
    np.testing.assert_allclose(tip[ok], run.estimate.tip_m[ok], rtol=1e-9, atol=1e-12)
    sig = np.array([e.tip_sigma_m for e in out])
    np.testing.assert_allclose(sig[ok], run.estimate.tip_sigma_m[ok], rtol=1e-9, atol=1e-12)


def test_summaries_are_totals_since_the_start_across_trims(runs):
    t, us, run, est, out = runs
    ft = est.ft_summary()
    assert ft == run.ft_summary()
    assert sum(ft.values()) == N
    assert ft["nonfinite"] == len(NAN_ROWS) and ft["rejected"] == len(SPIKES)
    s = est.ultrasound_summary()
    n_fed = int((us[4] <= t[-1]).sum())  # those that arrived before the last sample
    assert s["used"] + s["rejected"] + s["dropped"] + s["pending"] == n_fed
    assert s["dropped"] == 2  # the two that came 2.5 s late
    assert s["pending"] == 0
    assert s["used"] == int(run.estimate.us_used.sum())
    assert s["rejected"] >= 1  # the 3 mm outlier


def test_a_sample_exactly_at_the_plausibility_bound_is_plausible_online_and_batch():
    """``ft_max_fy_n`` is an inclusive bound (|Fy| <= 50 N is plausible): a sample at
    exactly 50 N is judged by the gate, one a step beyond is implausible."""
    cfg = VARIANT_CONFIGS["kf"]
    t = 1e-3 * np.arange(40)
    depth = np.full(t.size, 0.05)
    w = np.zeros((t.size, 6))
    w[20, 1] = cfg.ft_max_fy_n
    w[30, 1] = np.nextafter(cfg.ft_max_fy_n, np.inf)
    est = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    for k in range(t.size):
        est.add_ft(t[k], depth[k], w[k])
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), config=cfg)
    for summary in (est.ft_summary(), run.ft_summary()):
        assert summary["implausible"] == 1 and summary["rejected"] == 1, summary
    assert run.ft_implausible[30] and not run.ft_implausible[20] and run.ft_rejected[20]


def test_a_detection_exactly_at_the_future_horizon_waits_and_one_beyond_is_refused():
    from needlefuse.model import DataError

    est = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)
    est.add_ft(0.25, 0.05, [0.0, 0.01, 0.0, -0.002, 0.0, 0.0])
    horizon = est.config.us_future_horizon_s
    est.add_us(0.25 + horizon, L - 0.004, 0.0)  # at the horizon: pending
    assert est.ultrasound_summary()["pending"] == 1
    with pytest.raises(DataError, match="us_future_horizon_s"):
        est.add_us(np.nextafter(0.25 + horizon, np.inf), L - 0.004, 0.0)


# -- survivors of the fresh sample (seed 2412, docs/testing.md) ------------------------------


@pytest.mark.parametrize(
    "force",
    [[1.0, 2.0, 3.0], [1.0], np.zeros(3), "ab", b"\x01\x02", 5.0, {0: 1.0, 1: 2.0}],
    ids=["three", "one", "array-of-3", "str-of-2", "bytes-of-2", "number", "dict-of-2"],
)
def test_a_template_force_that_is_not_two_numbers_is_refused_and_changes_nothing(force):
    """docs/fusion.md: ``template_force`` is ``[R_x, R_y]``.  Three numbers are not two with
    one ignored, and two characters or bytes are not two numbers (``None``: no reading)."""
    from needlefuse.model import DataError

    est = OnlineEstimator(NEEDLE, "kf-us", planes=2, template_gap_m=0.02, warm_up=False)
    first = est.add_ft(0.0, 0.05, [0.0, 0.05, 0.0, -0.012, 0.0, 0.0], template_force=[0.0, 0.1])
    with pytest.raises(DataError, match=r"template_force must be two real numbers \[R_x, R_y\]"):
        est.add_ft(1e-3, 0.05, [0.0, 0.05, 0.0, -0.012, 0.0, 0.0], template_force=force)
    assert est.n_samples == 1 and first.time_s == 0.0


def test_a_long_bad_value_is_shown_shortened_in_one_data_error():
    """A value in a message is cut at 80 characters (77 and "..."), an integer beyond the float
    range at 12 digits and its length: the error stays one readable line, and is a DataError
    (not a TypeError from building the message)."""
    from needlefuse.model import DataError

    est = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    text = "x" * 100
    with pytest.raises(DataError) as info:
        est.add_ft(0.0, text, [0.0] * 6)
    assert str(info.value) == f"depth_m must be a real number, got {repr(text)[:77]}..."
    with pytest.raises(DataError) as info:
        est.add_ft(0.0, 0.05, [0.0, 10**400, 0.0, 0.0, 0.0, 0.0])
    # 10**400: a 1 and 400 zeros
    assert str(info.value).endswith("out of the floating-point range, got 100000000000...(401 digits)")
    assert est.n_samples == 0


def _roll_run(first_wrench, first_roll):
    """Two planes, sample 0 as given, then rolls of 0.2 rad; a detection (both planes)
    acquired between samples 0 and 1, so that its roll is interpolated from sample 0's."""
    est = OnlineEstimator(NEEDLE, "kf-us", planes=2, warm_up=False)
    w = [0.004, 0.05, 0.0, -0.012, -0.001, 0.0]
    out = [est.add_ft(0.0, 0.05, first_wrench, first_roll)]
    for k in range(1, 40):
        out.append(est.add_ft(1e-3 * k, 0.05 + 1e-5 * k, w, 0.2))
        if k == 5:
            est.add_us(5e-4, 0.04, 1e-4, 2e-4, deflection_x_m=5e-5)
    return [(e.tip_m, e.tip_sigma_m, e.tip_x_m, e.tip_x_sigma_m) for e in out]


def test_before_the_first_finite_roll_the_roll_is_zero():
    """As the batch path (``_filter._carry_finite``: "0 before the first finite one: causal, as
    OnlineEstimator"), a non-finite roll carries the last finite one, 0 before the first.  A
    first sample with a NaN roll is then the same as a dropped first sample (NaN wrench) at
    roll 0, down to the bit, and not the same as one at 0.2 rad."""
    nan_w = [float("nan")] * 6
    nan_roll = _roll_run([0.004, 0.05, 0.0, -0.012, -0.001, 0.0], float("nan"))
    assert nan_roll == _roll_run(nan_w, 0.0)
    assert nan_roll != _roll_run(nan_w, 0.2)  # the interpolated roll reaches the estimates


def test_a_template_gap_of_zero_is_valid_and_a_negative_one_is_not():
    """``template_gap_m``: "finite, >= 0" (docs/log-format.md; the reader takes 0,
    tests/data/test_format11.py): the online estimator takes 0 too (a template on the tissue)."""
    from needlefuse.model import DataError

    est = OnlineEstimator(NEEDLE, "kf-us", planes=2, template_gap_m=0.0, warm_up=False)
    assert est.template_gap_m == 0.0
    e = est.add_ft(0.0, 0.05, [0.0, 0.05, 0.0, -0.012, 0.0, 0.0], template_force=[0.0, 0.1])
    assert e.time_s == 0.0 and np.isfinite(e.tip_m)
    with pytest.raises(DataError, match="template_gap_m must be finite and >= 0"):
        OnlineEstimator(NEEDLE, "kf-us", planes=2, template_gap_m=-1e-9, warm_up=False)


def test_with_the_gate_off_no_detection_counts_as_rejected():
    """``gate_chi2 = 0`` turns the innovation gate off (FilterConfig): every attached detection
    is used, however far off, so the summary counts none as rejected, as the batch path."""
    import dataclasses

    cfg = dataclasses.replace(VARIANT_CONFIGS["kf-us"], gate_chi2=0.0)
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg, warm_up=False)
    w = [0.0, 0.05, 0.0, -0.012, 0.0, 0.0]
    for k in range(60):
        est.add_ft(1e-3 * k, 0.05 + 1e-5 * k, w)
        if k in (20, 40):  # late detections, one close and one 3 mm off (the gate would take it)
            est.add_us(1e-3 * (k - 5), 0.04, 1e-4 if k == 20 else 3e-3, 2e-4)
    assert est.ultrasound_summary() == {"used": 2, "rejected": 0, "dropped": 0, "pending": 0}
    gated = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)  # the default gate: the 3 mm one is out
    for k in range(60):
        gated.add_ft(1e-3 * k, 0.05 + 1e-5 * k, w)
        if k in (20, 40):
            gated.add_us(1e-3 * (k - 5), 0.04, 1e-4 if k == 20 else 3e-3, 2e-4)
    assert gated.ultrasound_summary()["rejected"] == 1


def test_detections_held_past_the_history_count_as_dropped_before_and_after_trims():
    """Detections that arrive before the first accepted F/T update are held; at that update
    those acquired more than ``history_s`` before it are dropped (they stay rows, state
    dropped, until their step is trimmed).  Counted by hand: the first 0.9 s of wrenches
    are NaN (no update), five detections are acquired in it, three more than
    ``history_s = 0.5`` s before the first update at 0.9 s.  The count holds while the rows
    are in the buffer and after the trims forget them, and equals the batch path's."""
    cfg = VARIANT_CONFIGS["kf-us"].with_(history_s=0.5)
    cap = OnlineEstimator(NEEDLE, "kf-us", config=cfg, warm_up=False)._cap
    n = cap + 900
    t, depth, w, us, _ = synthetic(n=n, nan_rows=())
    w[:900] = np.nan
    ut = np.concatenate([[0.05, 0.2, 0.35, 0.5, 0.7], us["us_time_s"][us["us_time_s"] > 1.0]])
    ua = np.concatenate([[0.06, 0.21, 0.36, 0.51, 0.71], us["us_available_time_s"][us["us_time_s"] > 1.0]])
    m = ut.size
    uz, sg = np.full(m, us["us_z_m"][0]), np.full(m, 0.15e-3)
    uy = np.concatenate([np.zeros(5), us["us_deflection_m"][us["us_time_s"] > 1.0]])
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    order = np.argsort(ua, kind="stable")
    j, seen = 0, []
    for k in range(n):
        while j < m and ua[order[j]] <= t[k]:
            i = order[j]
            est.add_us(ut[i], uz[i], uy[i], sg[i])
            j += 1
        est.add_ft(t[k], depth[k], w[k])
        if k in (899, 901, cap // 2):
            seen.append(est.ultrasound_summary())
    assert est._base > 900  # the held rows' steps were trimmed
    # before the first update all five wait; after it three are dropped (0.05, 0.2, 0.35 s:
    # more than 0.5 s before the update at 0.9 s), two attached
    assert seen[0]["pending"] == 5 and seen[0]["dropped"] == 0
    assert seen[1]["dropped"] == 3 and seen[1]["pending"] == 0
    assert seen[2]["dropped"] == 3
    end = est.ultrasound_summary()
    assert end["dropped"] == 3
    assert end["used"] + end["rejected"] + end["dropped"] + end["pending"] == j
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), UltrasoundStream(ut, uz, uy, sg, ua), config=cfg)
    assert int(run.estimate.us_used.sum()) == end["used"]


def test_the_one_pass_trim_counts_every_sample_and_keeps_the_estimates():
    """The one-pass trim (``_step.trim``) is the fallback of the swap when no move ahead is
    under way at a full buffer (the move starts as soon as anything is droppable, so in a
    plain run the swap always has one).  Here the move is abandoned just before the buffer
    fills (its cursors and counts reset, as if it had never started): the full buffer is
    trimmed in one pass.  The F/T counts stay totals of every sample (by hand: 3 NaN, 39
    shallow; and the batch path's), the estimates the batch path's."""
    from needlefuse.fusion import _step as S
    from needlefuse.fusion._filter import execute, ft_counts, prepare

    cfg = VARIANT_CONFIGS["kf-us"].with_(history_s=0.5)
    cap = OnlineEstimator(NEEDLE, "kf-us", config=cfg, warm_up=False)._cap
    n = cap + 1500
    t, depth, w, us, _ = synthetic(n=n, nan_rows=(3, cap // 2, n - 10))
    depth = depth.copy()
    depth[:40] = 0.5 * cfg.min_depth_m  # 40 shallow samples: no update, counted as shallow
    keys = ("us_time_s", "us_z_m", "us_deflection_m", "us_sigma_m", "us_available_time_s")
    ut, uz, uy, sg, ua = (np.asarray(us[k], dtype=float) for k in keys)
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    calls = []
    trim = est._trim

    def counted(*args):
        calls.append(1)
        return trim(*args)

    est._trim = counted
    order = np.argsort(ua, kind="stable")
    j, out = 0, []
    for k in range(n):
        while j < ut.size and ua[order[j]] <= t[k]:
            i = order[j]
            est.add_us(ut[i], uz[i], uy[i], sg[i])
            j += 1
        if k == cap:  # the buffer is full; the move ahead abandoned before this call's trim
            assert est._len == cap and est._oi[S.OI_CP_SRC] > 0
            est._oi[[S.OI_CP_SRC, S.OI_CP_CUR, S.OI_CNT_CUR]] = 0
            est._oi[S.OI_CNT : S.OI_CNT + S.N_FT] = 0
        out.append(est.add_ft(t[k], depth[k], w[k]))
    assert calls == [1] and est._base > 0
    got = est.ft_summary()
    # by hand: rows 0-39 shallow, row 3 among them NaN (non-finite counts first)
    assert sum(got.values()) == n and got["nonfinite"] == 3 and got["shallow"] == 39
    sel = order[:j]
    prep = prepare(NEEDLE, ForceTorqueStream(t, depth, w),
                   UltrasoundStream(ut[sel], uz[sel], uy[sel], sg[sel], ua[sel]), config=cfg)
    assert got == ft_counts(prep.samples.flags)
    trace = execute(prep)
    tip = np.array([e.tip_m for e in out])
    ok = ~np.array([e.skipped for e in out])
    assert ok.sum() > n - 100
    np.testing.assert_array_equal(tip[ok], trace.tip[ok, 0])
