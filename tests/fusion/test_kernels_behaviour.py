"""The force/torque gate's window and detections at the newest sample (issue 24, gaps 1-3).

Through the public entry points (:func:`run_filter`, :class:`OnlineEstimator`),
so that the tests keep their meaning when the kernels are refactored; one
small test calls the gate's window function itself (marked below).

The gate's rule (docs/fusion.md, ``_gate_open``): a sample beyond the gate is
rejected, unless every valid sample of the last ``ft_gate_max_run_s`` was
rejected too (then the change is persistent and the gate opens).  So an
isolated spike is always rejected, and so is a second one with clean samples
between, however far apart; a rejected sample is as if it were never there
(the next update predicts over both intervals, which is the same random walk).
"""

import math

import numba
import numpy as np
import pytest
from _synthetic import NEEDLE, sensor_wrench, synthetic, world_loads

from needlefuse.fusion import VARIANT_CONFIGS, OnlineEstimator, filter_insertion, load_model_of, run_filter
from needlefuse.fusion import _kernels as K
from needlefuse.model import ForceTorqueStream, UltrasoundStream

PURE_PYTHON = bool(numba.config.DISABLE_JIT)
N = 400 if PURE_PYTHON else 700
SPIKE_N = 10.0  # beyond the gate by far, within the 50 N plausibility bound
#: max_run_s between two sample spacings of 1 ms, so "just over" is unambiguous in floats
MAX_RUN_S = 0.0505
# noise_window=0: the configured noise throughout (a dropped row would shift the measured window)
CFG = VARIANT_CONFIGS["kf"].with_(ft_gate_max_run_s=MAX_RUN_S, noise_window=0)


def _clean(n=N):
    t, depth, w, _, _ = synthetic(n=n, nan_rows=())
    return t, depth, w


def _spiked(w, rows):
    w = w.copy()
    for r in rows:
        w[r, 1] += SPIKE_N
        w[r, 3] -= SPIKE_N * 0.1  # the moment channel glitches with it
    return w


def _dropped(w, rows):
    w = w.copy()
    w[list(rows)] = np.nan
    return w


def _assert_as_if_dropped(t, depth, w, rows, cfg=CFG, rtol=1e-9):
    """The spiked rows are rejected (and only they), and the estimate elsewhere is
    that of the log with those rows dropped."""
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, _spiked(w, rows)), config=cfg)
    assert np.flatnonzero(run.ft_rejected).tolist() == list(rows)
    assert not run.ft_implausible.any()
    ref = run_filter(NEEDLE, ForceTorqueStream(t, depth, _dropped(w, rows)), config=cfg)
    keep = np.ones(t.size, bool)
    keep[list(rows)] = False
    np.testing.assert_allclose(run.estimate.tip_m[keep], ref.estimate.tip_m[keep], rtol=rtol, atol=1e-12)
    return run


def test_two_spikes_just_over_max_run_apart_are_both_rejected():
    """Gap 1: the second spike's window (MAX_RUN_S back) holds only accepted
    samples; the first spike lies just beyond its edge.  The gate must stay shut
    (an accepted sample inside the window closes it), not open because the
    sample at the edge was rejected."""
    t, depth, w = _clean()
    k1 = 200
    k2 = k1 + 51  # 51 ms apart: k1 just outside the window of k2, k1 + 1 inside
    assert t[k2] - t[k1] > MAX_RUN_S >= t[k2] - t[k1 + 1]
    _assert_as_if_dropped(t, depth, w, (k1, k2))


@pytest.mark.parametrize("gap", [2, 10, 50, 52, 120])
def test_two_isolated_spikes_are_rejected_whatever_their_spacing(gap):
    t, depth, w = _clean()
    _assert_as_if_dropped(t, depth, w, (150, 150 + gap))


def test_spikes_at_samples_0_and_1_are_rejected_the_window_reaches_sample_0():
    """Gap 3: sample 1's window holds sample 0 (rejected, 1 ms back): a run of two
    rejected samples is far shorter than max_run_s, so the gate stays shut."""
    t, depth, w = _clean()
    # (not exactly as if dropped here: dropped rows before the first valid sample
    # also drop their 1-2 ms of random walk, a relative 1e-6 of the estimate)
    _assert_as_if_dropped(t, depth, w, (0, 1), rtol=1e-4)
    # and a single spike at sample 0 (judged against the prior) is rejected too
    _assert_as_if_dropped(t, depth, w, (0,), rtol=1e-4)


def test_a_persistent_run_opens_the_gate_after_max_run_s():
    """The other side of the rule: a step change that lasts is rejected for
    max_run_s, then used (the first used sample is the first whose window holds
    only rejected samples, back beyond its edge)."""
    t, depth, w = _clean()
    k0 = 150
    w = w.copy()
    w[k0:, 1] += SPIKE_N
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), config=CFG)
    rejected = np.flatnonzero(run.ft_rejected)
    # rejected: k0 .. the last sample whose window still reaches no sample before k0
    last = k0 + int(np.flatnonzero(t[k0:] - t[k0] > MAX_RUN_S)[0]) - 1
    assert rejected.tolist() == list(range(k0, last + 1))


def test_gate_window_function_directly():
    """The window function itself (private, ``fusion/_kernels._gate_open``; kept to
    the rule above).  Six samples 1 ms apart, a window of 2.5 ms: sample 5's
    window holds samples 4 and 3; sample 2 (3 ms back) is its edge."""
    gate_open = getattr(K._gate_open, "py_func", K._gate_open)
    n = 6
    sf = np.zeros((n, K.N_S_FIELDS))
    sf[:, K.S_TIME_S] = 1e-3 * np.arange(n)
    flags = np.zeros((n, K.N_F_FIELDS), dtype=np.bool_)
    flags[:, K.F_VALID] = True

    def opened(rejected, beyond=True, invalid=()):
        fl = flags.copy()
        fl[list(rejected), K.F_REJECTED] = True
        fl[list(invalid), K.F_VALID] = False
        return bool(gate_open(sf, fl, n - 1, 2.5e-3, beyond))

    assert not opened([])  # nothing rejected before: a spike
    assert opened([2, 3, 4])  # rejected up to and beyond the window's edge (t = 2.5 ms back)
    assert not opened([2, 4])  # an accepted sample (3) inside the window
    assert not opened([3, 4])  # the run does not reach beyond the window
    assert not opened([1, 2, 4])  # accepted 3 inside: the rejected edge does not matter
    assert opened([2, 3], invalid=[4])  # dropped samples do not break a run
    assert not opened([2, 3, 4], beyond=False)  # below the gate: nothing to open
    fl = flags.copy()
    fl[4, K.F_GATE_OPEN] = True
    assert bool(gate_open(sf, fl, n - 1, 2.5e-3, True))  # open stays open
    # sample 1 after a rejected sample 0: the window reaches back to the start of
    # the log and no further, so the run (1 ms) is shorter than the window: shut
    assert not bool(gate_open(sf, _rej(flags, [0]), 1, 2.5e-3, True))
    # a window of 0.5 ms leaves sample 0 at its edge: rejected, so the run is long enough
    assert bool(gate_open(sf, _rej(flags, [0]), 1, 0.5e-3, True))


def _rej(flags, rows):
    fl = flags.copy()
    fl[rows, K.F_REJECTED] = True
    return fl


# -- gap 2: a detection acquired after the newest force/torque sample --------------------------


def _detection_world():
    t, depth, w, us, _ = synthetic(n=N, nan_rows=())
    k = N // 2
    t_acq = 0.5 * (t[k] + t[k + 1]) + 0.2e-3  # between samples k and k + 1, not midway
    i = max(int(np.searchsorted(us["us_time_s"], t_acq)) - 1, 0)  # the one before
    y = float(us["us_deflection_m"][i])  # a plausible value near there
    return t, depth, w, k, t_acq, float(us["us_z_m"][0]), y


def test_online_detection_after_the_newest_sample_equals_the_same_detection_late():
    """Acquired after sample k (the newest), it waits for sample k + 1, then is
    applied at its acquisition time with the depth interpolated between samples
    k and k + 1; the same detection arriving after sample k + 1 (late, a replay)
    is the same filter, and so is the batch path."""
    t, depth, w, k, t_acq, z, y = _detection_world()
    pending, late = OnlineEstimator(NEEDLE, "kf-us"), OnlineEstimator(NEEDLE, "kf-us")
    out_p, out_l = [], []
    for i in range(N):
        if i == k + 1:
            pending.add_us(t_acq, z, y, 0.15e-3)
            assert pending.ultrasound_summary()["pending"] == 1
        out_p.append(pending.add_ft(t[i], depth[i], w[i]).tip_m)
        out_l.append(late.add_ft(t[i], depth[i], w[i]).tip_m)
        if i == k + 1:
            late.add_us(t_acq, z, y, 0.15e-3)
    for est in (pending, late):
        s = est.ultrasound_summary()
        assert s["pending"] == 0 and s["used"] == 1, s
    np.testing.assert_allclose(out_p[k + 2:], out_l[k + 2:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pending.state, late.state, rtol=1e-9, atol=1e-12)
    # the batch path, the detection available with sample k + 2
    us = UltrasoundStream(np.array([t_acq]), np.array([z]), np.array([y]), np.array([0.15e-3]),
                          np.array([t[k + 2] - 1e-6]))
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), us, config=VARIANT_CONFIGS["kf-us"])
    assert run.estimate.us_used.tolist() == [True]
    np.testing.assert_allclose(run.estimate.tip_m[k + 2:], out_p[k + 2:], rtol=1e-9, atol=1e-12)
    # and the detection did something (not a no-op that passes every comparison)
    ref = OnlineEstimator(NEEDLE, "kf-us")
    for i in range(N):
        e = ref.add_ft(t[i], depth[i], w[i])
    assert abs(e.tip_m - out_p[-1]) > 1e-9


def test_batch_detection_after_the_last_sample_is_ignored_not_read_from_an_unwritten_row():
    """In a log, a detection acquired after the last F/T sample has no sample to
    be applied after: it is not used and changes nothing."""
    t, depth, w, _, t_acq, z, y = _detection_world()
    cfg = VARIANT_CONFIGS["kf-us"]
    for acq in (t[-1] + 0.3e-3, t[-1] + 0.5):
        us = UltrasoundStream(np.array([acq]), np.array([z]), np.array([y]), np.array([0.15e-3]),
                              np.array([acq + 0.05]))
        run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), us, config=cfg)
        ref = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), None, config=cfg)
        assert run.estimate.us_used.tolist() == [False]
        assert np.all(np.isfinite(run.estimate.tip_m))
        np.testing.assert_array_equal(run.estimate.tip_m, ref.estimate.tip_m)


def test_online_detection_exactly_at_the_newest_sample_is_applied_there():
    """Zero latency online: a detection stamped with the newest sample's time is
    applied at once (not pending), with that sample's depth."""
    t, depth, w, k, _, z, y = _detection_world()
    now, late = OnlineEstimator(NEEDLE, "kf-us"), OnlineEstimator(NEEDLE, "kf-us")
    for i in range(N):
        e_now = now.add_ft(t[i], depth[i], w[i])
        e_late = late.add_ft(t[i], depth[i], w[i])
        if i == k:
            now.add_us(t[k], z, y, 0.15e-3)
            assert now.ultrasound_summary()["pending"] == 0
        if i == k + 5:
            late.add_us(t[k], z, y, 0.15e-3)  # the same detection, 5 samples late
    assert now.ultrasound_summary()["used"] == late.ultrasound_summary()["used"] == 1
    assert e_now.tip_m == pytest.approx(e_late.tip_m, rel=1e-9, abs=1e-12)
    assert math.isfinite(e_now.tip_m)


def test_attach_takes_the_newest_known_sample_never_a_row_beyond_it(monkeypatch):
    """The attach step itself (private, ``fusion/_kernels._attach``; its callers
    today never pass a detection after the newest known sample, so only a direct
    call shows the guard): with samples 0 and 1 known and row 2 not yet written,
    a detection acquired after sample 1 takes sample 1's depth and roll; one
    between samples 0 and 1 interpolates them linearly (by hand)."""
    attach = getattr(K._attach, "py_func", K._attach)
    # the Python function calls _slot_in, compiled without a Python entry point: its Python twin
    monkeypatch.setattr(K, "_slot_in", getattr(K._slot_in, "py_func", K._slot_in))
    sf = np.zeros((3, K.N_S_FIELDS))
    sf[:, K.S_TIME_S] = [0.0, 1e-3, 2e-3]
    sf[:, K.S_DEPTH_M] = [0.050, 0.052, 9.99]  # row 2: not written yet (garbage)
    sf[:, K.S_ROLL_RAD] = [0.10, 0.30, 99.0]
    s = K.Samples(sf, np.zeros((3, K.N_F_FIELDS), dtype=np.bool_))

    def dets(t_acq):
        df = np.zeros((1, K.N_D_FIELDS))
        df[0, K.D_TIME_S] = t_acq
        count = np.zeros(K.N_COUNTS, dtype=np.int64)
        count[K.CNT_FIRST_UPDATE] = 0  # F/T updates have started: attached, not held
        return K.Dets(df, np.zeros((1, K.N_I_FIELDS), dtype=np.int64), np.zeros((4, 2), dtype=np.int64),
                      count)

    after = dets(1.5e-3)
    assert attach(s, after, 0, 1, 2) == 1
    assert after.f[0, K.D_DEPTH_M] == 0.052 and after.f[0, K.D_ROLL_RAD] == 0.30
    between = dets(0.25e-3)
    assert attach(s, between, 0, 0, 2) == 0
    assert between.f[0, K.D_DEPTH_M] == pytest.approx(0.050 + 0.25 * 0.002, rel=1e-12)
    assert between.f[0, K.D_ROLL_RAD] == pytest.approx(0.10 + 0.25 * 0.20, rel=1e-12)


# -- survivors of the seeded sample (docs/testing.md) ---------------------------------------


def _filterpy_reference():
    """tests/fusion/test_filter.py's filterpy implementation of the same filter (a second
    implementation, written against filterpy and the model layer, not the kernels)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).with_name("test_filter.py")
    spec = importlib.util.spec_from_file_location("nf_test_filter_reference", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, mod)
    spec.loader.exec_module(mod)
    return mod.filterpy_reference


def test_smoothed_posterior_of_step_0_includes_a_detection_before_sample_1():
    """A detection acquired between samples 0 and 1 belongs to step 0: the
    smoother's stored posterior of step 0 must include it (the replay from step 0
    rewrites it).  Against the filterpy RTS smoother on the same filter."""
    from filterpy.kalman import rts_smoother

    cfg = VARIANT_CONFIGS["kf-us"].with_(noise_window=0, gate_chi2=0.0, sigma_from_innovations=False)
    t, depth, w, us, _ = synthetic(n=300, nan_rows=())
    us = {k: np.concatenate([[v[0]], v]) for k, v in us.items()}
    us["us_time_s"][0] = 0.4e-3  # between samples 0 and 1
    us["us_available_time_s"][0] = 0.1
    res = filter_insertion(NEEDLE, ForceTorqueStream(t, depth, w),
                           UltrasoundStream(us["us_time_s"], us["us_z_m"], us["us_deflection_m"],
                                            us["us_sigma_m"], us["us_available_time_s"]),
                           config=cfg, smooth=True)
    _, _, ref_x, ref_p = _filterpy_reference()(t, depth, w, us, cfg)
    n = ref_x.shape[1]
    q = cfg.process_noise()
    dspan = np.concatenate([[0.0], np.abs(np.diff(depth))])
    tspan = np.concatenate([[0.0], np.diff(t)])
    qs = [np.diag(q[0] * a + q[1] * b) for a, b in zip(dspan, tspan)]
    sx, sp, _, _ = rts_smoother(ref_x[:, :, None], ref_p, Fs=[np.eye(n)] * t.size, Qs=qs[1:] + [qs[0]])
    model = load_model_of(cfg)
    g = model.tip_map(NEEDLE, depth)
    nl = model.n_params
    ref_tip = np.einsum("nk,nk->n", g, sx[:, :nl, 0])
    np.testing.assert_allclose(res.tip_m, ref_tip, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize(("channel", "size"), [(0, 10.0), (1, 10.0), (3, 1.0), (4, 1.0)],
                         ids=["Fx", "Fy", "Mx", "My"])
def test_two_planes_a_glitch_on_any_one_sensor_channel_is_rejected(channel, size):
    """Two planes (a rolled needle): the gate judges each of the four sensor
    channels (Fx, Fy, Mx, My) by its own innovation; a spike on one alone is
    rejected, and only that sample."""
    n = 300
    rng = np.random.default_rng(4)
    t = 1e-3 * np.arange(n)
    depth = 0.03 + 0.005 * t
    roll = np.full(n, 0.3)
    py, px = world_loads(t, depth, roll)
    w = sensor_wrench(depth, roll, py, px)
    w[:, [0, 1]] += rng.normal(0, 0.01, (n, 2))
    w[:, [3, 4]] += rng.normal(0, 5e-4, (n, 2))
    w[200, channel] += size
    cfg = VARIANT_CONFIGS["kf"].with_(noise_window=0)
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w, roll_rad=roll), config=cfg)
    assert np.flatnonzero(run.ft_rejected).tolist() == [200]
