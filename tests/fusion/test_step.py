"""fusion/_step.py: the batch path and the online estimator pack samples with one function.

The sample rows and flags an online estimator holds after a replay (late
detections, the noise window, a dropped row, a glitch, shallow samples, a
dropped roll) must be bit for bit the batch path's after its run, column by
column: both pack with ``_step.pack`` and measure the noise with
``_step.measure_noise``; a rule written twice would show here as a differing
column.  And ``pack`` itself is checked against values written out by hand.
"""

import math

import numpy as np
import pytest
from numba import njit

from needlefuse.fusion import VARIANT_CONFIGS, OnlineEstimator
from needlefuse.fusion import _kernels as K
from needlefuse.fusion import _step as S
from needlefuse.fusion._filter import execute, ft_counts, prepare
from needlefuse.model import ForceTorqueStream, UltrasoundStream
from tests._synthetic import NEEDLE, synthetic, synthetic3d
from tests._template_logs import template_trial


def _case(kind, n=1500):
    if kind == "template":
        tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)
        t, b, w, roll, tf = tr.time_s[:n], tr.depth_m[:n], tr.wrench[:n], tr.roll_rad[:n].copy(), \
            tr.template_force[:n]
        us = tr.us
        keep = us["time_s"] < t[-1]
        dets = dict(us_time_s=us["time_s"][keep], us_z_m=us["z_m"][keep],
                    us_deflection_m=us["deflection_m"][keep], us_sigma_m=us["sigma_m"][keep],
                    us_available_time_s=us["time_s"][keep] + 0.07,
                    us_deflection_x_m=np.full(int(keep.sum()), np.nan))
    elif kind == 2:
        d = synthetic3d(n=n, seed=3, roll0=0.3)
        t, b, w, roll, dets, tf = d["t"], d["depth"], d["w"].copy(), d["roll"].copy(), d["us"], None
    else:
        t, b, w, dets, _ = synthetic(n=n, seed=1)
        w, roll, tf = w.copy(), None, None
    w[300] = [0.0, 5.0, 0.0, -5.0, 0.0, 0.0]  # a glitch: gated
    w[400, 1] = 1e3  # beyond the plausibility bound
    b = b.copy()
    b[:20] = 0.5 * VARIANT_CONFIGS["kf-us"].min_depth_m  # shallow
    if roll is not None:
        roll[500] = math.nan  # a dropped roll: carried
    return t, b, w, roll, tf, dets


@pytest.mark.parametrize("kind", [1, 2, "template"])
def test_online_and_batch_hold_the_same_sample_rows_bit_for_bit(kind):
    t, b, w, roll, tf, dets = _case(kind)
    planes = 1 if kind == 1 else 2
    gap = 0.02 if kind == "template" else None
    ft = ForceTorqueStream(t, b, w, roll_rad=roll, template_force=tf)
    us = UltrasoundStream(dets["us_time_s"], dets["us_z_m"], dets["us_deflection_m"], dets["us_sigma_m"],
                          dets["us_available_time_s"],
                          deflection_x_m=None if planes == 1 else dets["us_deflection_x_m"])
    prep = prepare(NEEDLE, ft, us, config=VARIANT_CONFIGS["kf-us"], planes=planes, template_gap_m=gap)
    execute(prep)
    est = OnlineEstimator(NEEDLE, "kf-us", planes=planes, template_gap_m=gap)
    order = np.lexsort((us.time_s, us.available_s))
    j = 0
    for k in range(t.size):
        while j < order.size and us.available_s[order[j]] <= t[k]:
            i = order[j]
            est.add_us(us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i],
                       None if planes == 1 else us.deflection_x_m[i])
            j += 1
        est.add_ft(t[k], b[k], w[k], 0.0 if roll is None else roll[k],
                   template_force=None if tf is None else tf[k])
    assert est._len == t.size  # nothing trimmed: every row is there to compare
    batch_f, online_f = prep.samples.f, est._s.f[: t.size]
    for col in range(K.N_S_FIELDS):
        np.testing.assert_array_equal(online_f[:, col], batch_f[:, col], err_msg=f"sample column {col}")
    np.testing.assert_array_equal(est._s.flags[: t.size], prep.samples.flags)
    # the rows are not trivially equal: the measured noise replaced the default, the
    # glitch was rejected, the implausible row flagged, the shallow rows not updated
    cfg = VARIANT_CONFIGS["kf-us"]
    assert batch_f[-1, K.S_R_FY] != cfg.ft_sigma_fy_n**2
    assert prep.samples.flags[300, K.F_REJECTED] and prep.samples.flags[400, K.F_IMPLAUSIBLE]
    assert not prep.samples.flags[:20, K.F_UPDATE].any()


def _pack(cfg, t, b, w, roll, tpl):
    """``pack`` over a few samples (through ``pack_samples``, its batch loop)."""
    pk, _ = S.new_packer(cfg, template=True)
    pk[S.PK_WINDOW], nb = 2, np.zeros((2, 4))  # a window of 2 (the config's minimum is 16)
    sf = np.zeros((len(t), K.N_S_FIELDS))
    flags = np.zeros((len(t), K.N_F_FIELDS), dtype=np.bool_)
    f = np.array
    k = S.pack_samples(sf, flags, pk, nb, f(t, float), f(b, float), f(w, float), f(roll, float),
                       f(tpl, float).reshape(-1, 2), 0, True)
    return sf, flags, nb, k


def test_pack_by_hand():
    cfg = VARIANT_CONFIGS["kf-us"]
    # sample 0: valid, deep; 1: a NaN wrench (skipped) with a NaN roll; 2: valid, Fy beyond the bound
    w = [[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [np.nan, 0.2, 0.3, 0.4, 0.5, 0.6], [0.1, 60.0, 0.3, 0.4, 0.5, 0.6]]
    tpl = [[np.nan, np.nan], [np.nan, np.nan], [1.0, 2.0]]
    sf, flags, nb, k = _pack(cfg, [0.0, 1e-3, 3e-3], [0.05, 0.051, 0.054], w, [0.3, np.nan, 0.5], tpl)
    assert k == 3  # the second valid sample fills a window of 2: the caller measures then
    d_fy, d_mx = cfg.ft_sigma_fy_n**2, cfg.ft_sigma_mx_nm**2
    r0, r2 = sf[0], sf[2]
    # the spans are since the previous *valid* sample (0, not the skipped 1)
    assert (r2[K.S_DSPAN_M], r2[K.S_TSPAN_S], r2[K.S_RSPAN_RAD]) == (abs(0.054 - 0.05), 3e-3, abs(0.5 - 0.3))
    assert (r0[K.S_DSPAN_M], r0[K.S_TSPAN_S]) == (0.0, 0.0)
    assert (r2[K.S_R_FY], r2[K.S_R_MX], r2[K.S_R_FX], r2[K.S_R_MY]) == (d_fy, d_mx, d_fy, d_mx)
    assert sf[1, K.S_ROLL_RAD] == 0.3  # the dropped roll carries the last finite one
    assert r2[K.S_COS] == math.cos(0.5) and r2[K.S_SIN] == math.sin(0.5)
    assert (r2[K.S_FY_N], r2[K.S_MX_NM], r2[K.S_FX_N], r2[K.S_MY_NM]) == (60.0, 0.4, 0.1, 0.5)
    # a sensed template: its variance and reading (NaN: a dropped reading), no hole row
    assert (r2[K.S_TPL_X_N], r2[K.S_TPL_Y_N], r2[K.S_R_TPL]) == (1.0, 2.0, cfg.template_force_sigma_n**2)
    assert math.isnan(r0[K.S_TPL_Y_N]) and r2[K.S_R_HOLE] == 0.0
    # flags (valid, update, implausible): used; skipped; Fy = 60 N beyond the 50 N bound
    np.testing.assert_array_equal(flags[:, :3], [[True, True, False], [False, False, False],
                                                 [True, False, True]])
    np.testing.assert_array_equal(nb, [[0.2, 0.4, 0.1, 0.5], [60.0, 0.4, 0.1, 0.5]])  # Fy, Mx, Fx, My
    # not sensed: the hole constraint, sigma_h^2 * interval / dt since the previous valid sample
    w2 = [[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]] * 2
    sf, flags, nb, k = _pack(cfg, [0.0, 2e-3], [0.05, 0.05], w2, [0.0, 0.0], np.zeros((0, 2)))
    assert sf[0, K.S_R_HOLE] == 0.0
    assert sf[1, K.S_R_HOLE] == cfg.template_hole_sigma_m**2 * cfg.template_hole_interval_s / 2e-3
    # shallow: valid but not updating, and not implausible
    sf, flags, nb, k = _pack(cfg, [0.0], [0.5 * cfg.min_depth_m], w[:1], [0.0], np.zeros((0, 2)))
    np.testing.assert_array_equal(flags[0, :3], [True, False, False])


@pytest.mark.parametrize("rebuild", [False, True])
def test_trims_move_the_kept_rows_ahead_and_keep_them_bit_for_bit(rebuild):
    """Trimming moves the kept rows to the spare buffers a few per ``add_ft`` ahead of the
    trim (``_step.precopy``) and swaps them in when the buffer is full (``swap_trim``);
    late detections replay rows already moved (they must be moved again).  After several
    trims the rows held are the batch path's rows of the same samples, column by column,
    and each swap had only the last few rows left to move (those of a replay just before).
    ``rebuild``: the arena is rebuilt twice while the spare buffers are live and a move
    is under way (more detection rows, then a buffer twice as long): the same estimates."""
    t, b, w, dets, _ = synthetic(n=12000, seed=1, latency=0.08)
    ua = dets["us_available_time_s"].copy()
    ua[3::11] += 0.3  # late, out of order: replays of rows moved already
    cfg = VARIANT_CONFIGS["kf-us"].with_(history_s=0.5)
    ft = ForceTorqueStream(t, b, w)
    us = UltrasoundStream(dets["us_time_s"], dets["us_z_m"], dets["us_deflection_m"], dets["us_sigma_m"], ua)
    prep = prepare(NEEDLE, ft, us, config=cfg)
    trace = execute(prep, every_step=True)
    work = trace.work  # every step's stored state, not a ring
    est = OnlineEstimator(NEEDLE, "kf-us", config=cfg)
    left, fallback = [], []
    swap, trim = est._swap_trim, est._trim

    slots_ok = []

    def counted_swap(fa, ia, ba, lay, n_len, *rest):
        left.append(n_len - int(est._oi[S.OI_CP_CUR]))
        kept = swap(fa, ia, ba, lay, n_len, *rest)
        # the slot table (cleared and set at the rows' slots only) is the full rebuild's
        d = est._dets
        full = np.zeros_like(d.slots)
        S.reslot(d.i[:kept], full)
        ne = full[:, 1] > full[:, 0]
        slots_ok.append(bool(np.array_equal(d.slots[ne], full[ne]) and not
                             (d.slots[~ne, 1] > d.slots[~ne, 0]).any()) and ne.any())
        return kept

    def counted_trim(*args):
        fallback.append(1)
        return trim(*args)

    est._swap_trim, est._trim = counted_swap, counted_trim
    order = np.lexsort((us.time_s, us.available_s))
    j, replays_while_moving, rebuilt, out = 0, 0, [], []
    for k in range(t.size):
        if rebuild and est._half == 1 and est._oi[S.OI_CP_SRC] > 0 and len(rebuilt) < 2:
            if not rebuilt:
                est._dets.grow()
            elif est._oi[S.OI_CP_CUR] > est._oi[S.OI_CP_SRC] + 100 and est._cap == 4096:
                est._arena(2 * est._cap, est._dets.f.shape[0])
            rebuilt.append(k) if len(rebuilt) == 0 or est._cap == 8192 else None
        while j < order.size and us.available_s[order[j]] <= t[k]:
            i = order[j]
            before = int(est._oi[S.OI_CP_CUR])
            est.add_us(us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i])
            replays_while_moving += int(est._oi[S.OI_CP_CUR]) < before
            j += 1
        out.append(est.add_ft(t[k], b[k], w[k]))
    for i in order[j:]:  # arriving after the last sample: the batch path applies them too
        est.add_us(us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i])
    assert len(left) >= (2 if rebuild else 3) and not fallback
    assert all(slots_ok), slots_ok
    assert len(rebuilt) == (2 if rebuild else 0)
    assert replays_while_moving > 10  # the move was set back by replays, and caught up
    # left to move at a swap: none, or the rows a replay just before it rewrote (at most
    # history_s of them, fewer than the replay itself redid), never the kept window
    lo, n = est._base, est._len
    assert lo > 0 and lo + n == t.size and n > 1000
    assert min(left) <= S.PRECOPY_ROWS and max(left) <= 0.5 / 1e-3
    for col in range(K.N_S_FIELDS):
        np.testing.assert_array_equal(est._s.f[:n, col], prep.samples.f[lo:, col], err_msg=f"column {col}")
    np.testing.assert_array_equal(est._s.flags[:n], prep.samples.flags[lo:])
    np.testing.assert_array_equal(est._w.pre_x[:n], work.pre_x[lo:])
    np.testing.assert_array_equal(est._w.pre_p[:n], work.pre_p[lo:])
    np.testing.assert_array_equal(est.state, work.x)
    tip = np.array([e.tip_m for e in out])
    ok = ~np.array([e.skipped for e in out])
    assert ok.sum() > 11000
    np.testing.assert_array_equal(tip[ok], trace.tip[ok, 0])
    # the F/T outcomes are totals since the start: the trimmed samples' counted at the trims
    assert est.ft_summary() == ft_counts(prep.samples.flags)


@pytest.mark.parametrize("seed", range(3))
def test_slot_ranges_follow_an_inserted_or_removed_row_as_the_full_scan(seed):
    """``ranges_insert`` / ``ranges_remove`` shift only the slots of the rows after the
    change; the result is every slot's range as the rule applied to all slots gives it
    (and as rebuilt from the rows), for every insertion point.  Rows out of slot order
    take the full scan."""
    rng = np.random.default_rng(seed)
    m, n_slots = 30, 40
    rows = np.sort(rng.integers(1, n_slots, m))
    rows[rng.random(m) < 0.2] = K.SLOT_UNKNOWN if seed else rows[0]  # pending rows / a disorder
    if seed:
        rows = np.concatenate([rows[rows != K.SLOT_UNKNOWN], rows[rows == K.SLOT_UNKNOWN]])
    for j in range(m + 1):
        di = np.zeros((m + 1, K.N_I_FIELDS), dtype=np.int64)
        di[:m, K.I_SLOT] = rows
        slots = np.zeros((n_slots, 2), dtype=np.int64)
        S.reslot(di[:m], slots)
        full = slots.copy()
        for s_ in range(n_slots):  # the rule on every slot, by hand
            full[s_, 0] += full[s_, 0] >= j
            full[s_, 1] += full[s_, 1] > j
        di[j + 1 :], di[j] = di[j:m].copy(), 0
        di[j, K.I_SLOT] = K.SLOT_UNKNOWN  # the new row: not attached yet
        S.ranges_insert(slots, di, j, m + 1)
        nonempty = full[:, 1] > full[:, 0]
        np.testing.assert_array_equal(slots[nonempty], full[nonempty])
        assert not (slots[~nonempty, 1] > slots[~nonempty, 0]).any()
        rebuilt = np.zeros_like(slots)
        S.reslot(di[: m + 1], rebuilt)
        np.testing.assert_array_equal(slots[nonempty], rebuilt[nonempty])
        # and removed again: the ranges of the rows as they were
        di[j:m] = di[j + 1 : m + 1].copy()
        S.ranges_remove(slots, di, j, m)
        before = np.zeros_like(slots)
        S.reslot(di[:m], before)
        ne = before[:, 1] > before[:, 0]
        np.testing.assert_array_equal(slots[ne], before[ne])
        assert not (slots[~ne, 1] > slots[~ne, 0]).any()


@njit
def _probe_views(fa, ia, ba, lay):
    c, s, d, w, o, pk, nb, ss, oi, ev = S._groups(fa, ia, ba, lay)
    w.pre_p[2, 1, 3] = -7.5  # written through the compiled view
    # the views themselves (boxed with their strides: numba's own indexing of a C-ordered
    # array does not read them, numpy's does) and one copy
    return (s.f, s.flags, d.slots, w.pre_p, w.scratch, o.p, nb, c.cols, w.p), w.pre_p.copy()


@njit
def _probe_short(fa, lay):
    return S._vs(fa, lay, S.V_SF, lay[S.L_CAP], K.N_S_FIELDS)[0, 0]


def test_the_compiled_arena_views_are_numpys_reshapes_of_the_same_memory():
    # the step's views of the arena (_groups, through _step._c_view) against numpy's own
    # reshape of each slice: same shape, same values, same memory (a write shows in numpy's)
    fa, ia, ba, lay, views = S.arena(5, 40, 7, 6, (6, 5), 30)
    rng = np.random.default_rng(4)
    fa[:] = rng.standard_normal(fa.size)
    ia[:] = rng.integers(-50, 50, ia.size)
    ba[:] = rng.random(ba.size) < 0.5
    lay[S.L_M] = 7
    got, pre_p = _probe_views(fa, ia, ba, lay)
    names = ("sf", "flags", "slots", "pre_p", "scratch", "op", "nb", "cols", "p")
    for name, arr in zip(names, got):
        want = views[name]
        assert arr.shape == want.shape and arr.strides == want.strides, name
        assert arr.__array_interface__["data"][0] == want.__array_interface__["data"][0], name
        assert np.array_equal(arr, want), name
    assert views["pre_p"][2, 1, 3] == -7.5
    assert np.array_equal(pre_p, views["pre_p"])
    # a layout whose view runs past the end of its arena is refused, not read
    lay2 = lay.copy()
    lay2[S.N_L_SIZES + S.V_SF] = fa.size - 10
    with pytest.raises(IndexError):
        _probe_short(fa, lay2)


def test_a_detection_rejected_by_the_gate_changes_neither_the_state_nor_the_variance_scale():
    """A gross outlier (30 mm off) is rejected by the innovation gate: the run with it is
    the run without that detection, estimates and variance scale bit for bit (the scale
    counts only fused detections, ``_step.eligible``), online as in batch."""
    from needlefuse.fusion import run_filter

    t, depth, w, us, _ = synthetic(n=4000, nan_rows=())
    keys = ("us_time_s", "us_z_m", "us_deflection_m", "us_sigma_m", "us_available_time_s")
    ut, uz, uy, sg, ua = (np.asarray(us[k], dtype=float).copy() for k in keys)
    # acquired at 0.41 s: folded into the scale from 0.41 + history_s + 0.25 s = 2.66 s on
    bad = 8
    uy[bad] += 30e-3

    def run(keep):
        stream = UltrasoundStream(ut[keep], uz[keep], uy[keep], sg[keep], ua[keep])
        return run_filter(NEEDLE, ForceTorqueStream(t, depth, w), stream, config=VARIANT_CONFIGS["kf-us"])

    every = np.ones(ut.size, dtype=bool)
    without = every.copy()
    without[bad] = False
    a, b = run(every), run(without)
    assert not a.estimate.us_used[bad] and a.estimate.us_used.sum() == b.estimate.us_used.sum()
    assert a.sigma_scale[-1] != 1.0 and ut[bad] + VARIANT_CONFIGS["kf-us"].history_s + 0.25 < t[-1]
    np.testing.assert_array_equal(a.sigma_scale, b.sigma_scale)
    np.testing.assert_array_equal(a.estimate.tip_m, b.estimate.tip_m)
    np.testing.assert_array_equal(a.estimate.tip_sigma_m, b.estimate.tip_sigma_m)
    est = OnlineEstimator(NEEDLE, "kf-us")
    order = np.argsort(ua, kind="stable")
    j = 0
    for k in range(t.size):
        while j < order.size and ua[order[j]] <= t[k]:
            i = order[j]
            est.add_us(ut[i], uz[i], uy[i], sg[i])
            j += 1
        e = est.add_ft(t[k], depth[k], w[k])
    assert est.sigma_scale == b.sigma_scale[-1]
    assert e.tip_sigma_m == b.estimate.tip_sigma_m[-1]
