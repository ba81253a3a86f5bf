"""The per-sample rules shared by the batch filter and the online estimator, compiled.

* :func:`pack` -- one force/torque sample into the kernels' sample row and flags
  (validity, the spans since the previous valid sample, the F/T noise of the
  window, the carried roll, the template's columns, depth and plausibility);
  :func:`pack_samples` runs it over a whole trial (batch), :func:`online_step`
  over one sample (:meth:`OnlineEstimator.add_ft`): the same function, so the
  two paths cannot differ in a rule.  The noise measurement at the
  ``noise_window``-th valid sample is :func:`measure_noise` (numpy's medians),
  called by both when :func:`pack` says the window is full.
* :func:`scale_add` / :func:`scale_value` -- the variance scale of
  :mod:`._sigmascale` (its :class:`SigmaScale` is a view of these), with
  :func:`eligible` and :func:`fold` (online: the detections no late detection
  can replay any more, inside the step).
* :func:`online_step` -- one ``add_ft`` as one compiled call: packing, the
  event kernel :func:`~needlefuse.fusion._kernels._on_sample` (pending
  detections, step, detections, readout), ``kf``'s error model, the variance
  scale and the reported sigma.

The packer's state and constants are one float array (columns ``PK_*``,
built by :func:`new_packer`); the variance scale's one float array
(``SS_*``); the online bookkeeping one int array (``OI_*``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from . import _kernels as K
from ._config import FilterConfig
from ._errormodel import error_steps as _error_steps

# -- the packer's state (PK_*) -------------------------------------------------------
#: the previous valid sample (time, depth, roll), whether there is one, valid samples so far
PK_LAST_T, PK_LAST_B, PK_LAST_ROLL, PK_HAS_LAST, PK_N_VALID = range(5)
#: the roll carried over a dropped reading (rad)
PK_CARRY_ROLL = 5
#: the noise variances in use (measured, or the defaults) and the defaults
PK_R_FY, PK_R_MX, PK_R_FX, PK_R_MY, PK_DEF_FY, PK_DEF_MX = range(6, 12)
#: constants: noise window, min depth, plausibility bounds, template (sensed variance,
#: hole numerator sigma_h^2 * interval, 1 when the layout has template columns)
PK_WINDOW, PK_MIN_DEPTH, PK_MAX_FY, PK_MAX_MX, PK_R_TPL, PK_HOLE_NUM, PK_TEMPLATE = range(12, 19)
N_PK = 19

# -- the variance scale's state (SS_*) ------------------------------------------------
SS_NU0, SS_A1, SS_A2, SS_A3, SS_B1, SS_B2, SS_NCHAIN, SS_LAM, SS_SETTLE = range(9)
#: the last two counted detections from here, each (time, y, R, roll, row...)
SS_CHAIN = 9
_CH_T, _CH_Y, _CH_R, _CH_ROLL, _CH_ROW = range(5)

# -- the online bookkeeping (OI_*) ------------------------------------------------------
#: global index of buffer slot 0; detection rows before OI_FOLD are folded into the
#: scale; global index of the first accepted F/T update (-1 before); 1: scale on
OI_BASE, OI_FOLD, OI_FIRST, OI_SCALE = range(4)
#: the move ahead of a trim (:func:`precopy`): the first buffer row kept (0: no move
#: under way) and the first row not yet copied, each sample row ``r >= OI_CP_SRC`` going
#: to row ``r - OI_CP_SRC`` of the spare buffers (the ``*_b`` views)
OI_CP_SRC, OI_CP_CUR = 4, 5
#: the buffer row from which on the move is started (an eighth of the buffer before full)
OI_CP_AT = 6
#: the rows to drop (before OI_CP_SRC: final, no replay reaches them) counted ahead of the
#: trim too: the first row not yet counted, then their F/T outcomes so far (``FT_*``)
OI_CNT_CUR, OI_CNT = 7, 8
#: the F/T outcomes counted (``FT_*``, below)
N_FT = 6
N_OI = OI_CNT + N_FT
#: rows a call moves at most ahead of a trim (up to 6 a call are needed: the move starts an
#: eighth of the buffer before it is full, with at most three quarters to move)
PRECOPY_ROWS = 8
#: Samples kept before the oldest step a late detection can reach (s).  The F/T gate
#: looks back up to ``ft_gate_max_run_s`` (<= MAX_GATE_RUN_S, 0.25 s) from a replayed
#: step: this margin keeps that look-back inside the buffer.
TRIM_MARGIN_S = 0.5

#: The variance scale's constants (fusion/_sigmascale.py documents them).
TRIPLET_SPAN_S = 0.4
TRIPLET_MAX_ROLL_RAD = 0.05
LAMBDA_FLOOR = 0.01
SETTLE_S = 0.25


def new_packer(config: FilterConfig, template: bool) -> tuple[NDArray, NDArray]:
    """The packer's state at the start (``PK_*``) and its noise window buffer
    (``(window, 4)``: Fy, Mx, Fx, My of the first valid samples)."""
    pk = np.zeros(N_PK)
    d_fy, d_mx = config.ft_sigma_fy_n**2, config.ft_sigma_mx_nm**2
    pk[[PK_R_FY, PK_R_FX, PK_DEF_FY]] = d_fy
    pk[[PK_R_MX, PK_R_MY, PK_DEF_MX]] = d_mx
    pk[PK_WINDOW] = config.noise_window
    pk[PK_MIN_DEPTH] = config.min_depth_m
    pk[PK_MAX_FY] = config.ft_max_fy_n
    pk[PK_MAX_MX] = config.ft_max_mx_nm
    if template:
        pk[PK_TEMPLATE] = 1.0
        pk[PK_R_TPL] = config.template_force_sigma_n**2
        # hole_variance's numerator: sigma_h^2 * interval, then / dt per sample
        pk[PK_HOLE_NUM] = config.template_hole_sigma_m**2 * config.template_hole_interval_s
    return pk, np.zeros((max(int(config.noise_window), 1), 4))


def measure_noise(pk: NDArray, nb: NDArray, config: FilterConfig, planes: int) -> None:
    """The window is full: measure the F/T noise from it (``_filter.measure_ft_noise``,
    two planes ``measure_ft_noise_pairs``) for every later valid sample."""
    from ._filter import measure_ft_noise, measure_ft_noise_pairs

    if planes == 2:
        rf, rm = measure_ft_noise_pairs(nb[:, 2], nb[:, 0], nb[:, 1], nb[:, 3], config)
        pk[[PK_R_FY, PK_R_MX, PK_R_FX, PK_R_MY]] = rf, rm, rf, rm
    else:
        rf, rm = measure_ft_noise(nb[:, 0], nb[:, 1], config)
        pk[[PK_R_FY, PK_R_MX]] = rf, rm


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def pack(sf, flags, k, pk, nb, t, b, w0, w1, w2, w3, w4, w5, roll, tx, ty, sensed, two):
    """Sample k's row ``sf[k]`` (columns ``K.S_*``) and input flags (``K.F_VALID``,
    ``F_UPDATE``, ``F_IMPLAUSIBLE``; the kernel's verdicts cleared) from its time,
    depth, wrench ``w0..w5`` (``[Fx, Fy, Fz, Mx, My, Mz]``), roll (0 for one plane),
    template reading ``tx, ty`` (NaN: none) and ``sensed``.  Returns True when this
    sample fills the noise window (the caller then calls :func:`measure_noise`)."""
    valid = (np.isfinite(w0) and np.isfinite(w1) and np.isfinite(w2) and np.isfinite(w3)
             and np.isfinite(w4) and np.isfinite(w5))
    if two is not None and not np.isfinite(roll):
        valid = False
    dspan = tspan = rspan = 0.0
    r_fy = r_mx = r_fx = r_my = 0.0  # (unused for a skipped sample)
    full = False
    if valid:
        if pk[PK_HAS_LAST] != 0.0:
            dspan = abs(b - pk[PK_LAST_B])
            tspan = t - pk[PK_LAST_T]
            rspan = abs(roll - pk[PK_LAST_ROLL])
        pk[PK_LAST_T] = t
        pk[PK_LAST_B] = b
        pk[PK_LAST_ROLL] = roll
        pk[PK_HAS_LAST] = 1.0
        v = pk[PK_N_VALID]
        pk[PK_N_VALID] = v + 1.0
        win = pk[PK_WINDOW]
        if win > 0.0 and v < win:
            # the defaults until the window is measured (both pairs alike)
            r_fy = r_fx = pk[PK_DEF_FY]
            r_mx = r_my = pk[PK_DEF_MX]
            i = int(v)
            nb[i, 0] = w1
            nb[i, 1] = w3
            nb[i, 2] = w0
            nb[i, 3] = w4
            full = v + 1.0 == win
        else:
            r_fy = pk[PK_R_FY]
            r_mx = pk[PK_R_MX]
            r_fx = pk[PK_R_FX]
            r_my = pk[PK_R_MY]
    # a dropped sample keeps the needle's roll (detections interpolate it); a
    # non-finite roll carries the last finite one (0 before any)
    if np.isfinite(roll):
        pk[PK_CARRY_ROLL] = roll
    th = pk[PK_CARRY_ROLL]
    r_tpl = 0.0
    r_hole = 0.0
    if pk[PK_TEMPLATE] != 0.0:
        if sensed:
            r_tpl = pk[PK_R_TPL]
        elif valid and tspan > 0.0:
            r_hole = pk[PK_HOLE_NUM] / tspan  # _filter.hole_variance
    row = sf[k]
    row[K.S_TIME_S] = t
    row[K.S_DEPTH_M] = b
    row[K.S_FY_N] = w1
    row[K.S_MX_NM] = w3
    row[K.S_DSPAN_M] = dspan
    row[K.S_TSPAN_S] = tspan
    row[K.S_R_FY] = r_fy
    row[K.S_R_MX] = r_mx
    row[K.S_FT_NIS] = np.nan
    row[K.S_FX_N] = w0
    row[K.S_MY_NM] = w4
    row[K.S_R_FX] = r_fx
    row[K.S_R_MY] = r_my
    row[K.S_ROLL_RAD] = th
    row[K.S_RSPAN_RAD] = rspan
    row[K.S_COS] = np.cos(th)
    row[K.S_SIN] = np.sin(th)
    row[K.S_TPL_Y_N] = ty
    row[K.S_TPL_X_N] = tx
    row[K.S_R_TPL] = r_tpl
    row[K.S_R_HOLE] = r_hole
    # deep enough, and within the plausibility bound (each sensor channel)
    deep = valid and b >= pk[PK_MIN_DEPTH]
    max_f, max_m = pk[PK_MAX_FY], pk[PK_MAX_MX]
    implausible = deep and not (abs(w1) <= max_f and abs(w3) <= max_m)
    if two is not None and deep and not implausible:
        implausible = not (abs(w0) <= max_f and abs(w4) <= max_m)
    fl = flags[k]
    fl[K.F_VALID] = valid
    fl[K.F_UPDATE] = deep and not implausible
    fl[K.F_IMPLAUSIBLE] = implausible
    fl[K.F_REJECTED] = False
    fl[K.F_GATE_OPEN] = False
    fl[K.F_RESET] = False
    return full


@njit(cache=True, error_model="numpy")
def pack_samples(sf, flags, pk, nb, t, b, w, roll, tpl, k0, two):
    """Batch: :func:`pack` for samples ``k0..`` of a trial (``roll``, ``tpl`` ``(N, 2)``
    ``[R_x, R_y]``: read only with ``two``, resp. a sensed template, else ``(0,)``,
    ``(0, 2)``).  Stops after the sample that fills the noise window; returns the next
    sample to pack (``t.size`` when done)."""
    n = t.size
    sensed = tpl.shape[0] > 0
    for k in range(k0, n):
        th = roll[k] if two is not None else 0.0
        tx = tpl[k, 0] if sensed else np.nan
        ty = tpl[k, 1] if sensed else np.nan
        if pack(sf, flags, k, pk, nb, t[k], b[k], w[k, 0], w[k, 1], w[k, 2], w[k, 3], w[k, 4], w[k, 5],
                th, tx, ty, sensed, two):
            return k + 1
    return n


# -- the variance scale -------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def scale_add(ss, t, y, r, row, x, p, roll):
    """One detection into the scale ``ss`` (``SS_*``): time ``t``, value ``y``, noise
    variance ``r``, row ``row``, against the state ``x, p`` it was applied to, roll at
    acquisition ``roll`` (:meth:`._sigmascale.SigmaScale.add`)."""
    n = x.shape[0]
    hph = 0.0
    hx = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += p[i, j] * row[j]
        hph += row[i] * acc
        hx += row[i] * x[i]
    innov = y - hx
    s = hph + r
    if not (np.isfinite(s) and s > 0.0 and np.isfinite(innov)):
        # an absurd detection or a state without a finite variance: inf / inf would
        # make the scale NaN for the rest of the run; it tells nothing: left out
        return
    h = hph / s
    ss[SS_A1] += h * (innov * innov / s)
    ss[SS_A2] += h * (r / s)
    ss[SS_A3] += h * h
    size = _CH_ROW + n
    c0 = SS_CHAIN
    c1 = SS_CHAIN + size
    nch = ss[SS_NCHAIN]
    if (nch == 2.0 and t - ss[c0 + _CH_T] <= TRIPLET_SPAN_S
            and abs(roll - ss[c0 + _CH_ROLL]) <= TRIPLET_MAX_ROLL_RAD
            and abs(roll - ss[c1 + _CH_ROLL]) <= TRIPLET_MAX_ROLL_RAD):
        # all three against one state: the model's prediction removes the trend,
        # its error is (nearly) common to all three and cancels
        e0 = ss[c0 + _CH_Y]
        e1 = ss[c1 + _CH_Y]
        for i in range(n):
            e0 -= ss[c0 + _CH_ROW + i] * x[i]
            e1 -= ss[c1 + _CH_ROW + i] * x[i]
        t0, t1 = ss[c0 + _CH_T], ss[c1 + _CH_T]
        r0, r1 = ss[c0 + _CH_R], ss[c1 + _CH_R]
        wgt = (t1 - t0) / (t - t0)
        d = e1 - ((1.0 - wgt) * e0 + wgt * innov)
        ss[SS_B1] += d * d / (r1 + (1.0 - wgt) * (1.0 - wgt) * r0 + wgt * wgt * r)
        ss[SS_B2] += 1.0
    # the chain keeps the last two: (older, newer)
    if nch == 2.0:
        for i in range(size):
            ss[c0 + i] = ss[c1 + i]
        dst = c1
    elif nch == 1.0:
        dst = c1
        ss[SS_NCHAIN] = 2.0
    else:
        dst = c0
        ss[SS_NCHAIN] = 1.0
    ss[dst + _CH_T] = t
    ss[dst + _CH_Y] = y
    ss[dst + _CH_R] = r
    ss[dst + _CH_ROLL] = roll
    for i in range(n):
        ss[dst + _CH_ROW + i] = row[i]


@njit(cache=True, error_model="numpy")
def scale_value(ss):
    """The current scale ``a`` (multiplies the reported variance), at least ``LAMBDA_FLOOR``."""
    nu0 = ss[SS_NU0]
    b = (nu0 + ss[SS_B1]) / (nu0 + ss[SS_B2])
    a = (nu0 + ss[SS_A1] - b * ss[SS_A2]) / (nu0 + ss[SS_A3])
    return max(a, LAMBDA_FLOOR)


@njit(cache=True, error_model="numpy")
def eligible(df, di, j, first_update, gate):
    """Whether detection row ``j`` counts in the scale: fused (attached, within the
    gate), attached after the first F/T update step ``first_update`` (in the index base
    of the rows' slots), and the first fused detection of its step."""
    if di[j, K.I_STATE] != K.DET_ATTACHED:
        return False
    if gate > 0.0 and not (df[j, K.D_NIS] <= gate):
        return False
    slot = di[j, K.I_SLOT]
    if slot - 1 <= first_update:
        return False
    i = j - 1
    while i >= 0 and di[i, K.I_SLOT] == slot:
        if di[i, K.I_STATE] == K.DET_ATTACHED:
            return False
        i -= 1
    return True


@njit(cache=True, error_model="numpy")
def det_row(c, df, j, row, two):
    """The y-plane measurement row of detection ``j`` (as the kernels build it)."""
    if two is not None:
        b = df[j, K.D_DEPTH_M]
        th = df[j, K.D_ROLL_RAD]
        K._shape_row2(df[j, K.D_Z_M], b, np.cos(th), np.sin(th), c.length_m, c.ei_nm2, c.cols, K.PLANE_Y,
                      row, K._zg(c.length_m, b, c.template_gap_m))
    else:
        K._shape_row(df[j, K.D_Z_M], df[j, K.D_DEPTH_M], c.length_m, c.ei_nm2, c.cols[0], c.cols[1], row)


@njit(cache=True, error_model="numpy")
def scale_add_det(c, ss, df, j, x, p, row, two):
    """Detection row ``j`` into the scale, against its step's stored state ``x, p``."""
    det_row(c, df, j, row, two)
    scale_add(ss, df[j, K.D_TIME_S], df[j, K.D_Y_M], df[j, K.D_R_M2], row, x, p, df[j, K.D_ROLL_RAD])


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def fold(c, d, w, ss, oi, t, two):
    """Online: fold in the detections that no late detection can replay any more
    (acquired before ``t - history_s - SETTLE_S``), in acquisition order, from their
    steps' stored pre-detection states (``_filter.sigma_scale_series`` batch)."""
    if oi[OI_FIRST] < 0:
        return  # no F/T update yet: nothing can count (batch: the same rows fail `eligible`)
    df, di = d.f, d.i
    thr = t - ss[SS_SETTLE]
    i = oi[OI_FOLD]
    m = df.shape[0]
    first_buf = oi[OI_FIRST] - oi[OI_BASE]
    changed = False
    row = w.scratch[5]
    while i < m and df[i, K.D_TIME_S] < thr:
        if eligible(df, di, i, first_buf, c.gate_chi2):
            step = di[i, K.I_SLOT] - 1
            scale_add_det(c, ss, df, i, w.pre_x[step], w.pre_p[step], row, two)
            changed = True
        i += 1
    oi[OI_FOLD] = i
    if changed:
        ss[SS_LAM] = scale_value(ss)


def new_scale(pseudo_detections: float, n: int, settle_s: float = 0.0) -> NDArray:
    """A variance scale's state (``SS_*``) with ``n``-state rows, before any detection."""
    ss = np.zeros(SS_CHAIN + 2 * (_CH_ROW + n))
    ss[SS_NU0] = float(pseudo_detections)
    ss[SS_LAM] = 1.0
    ss[SS_SETTLE] = settle_s
    return ss


# -- one online sample ------------------------------------------------------------------


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _online_step(c, s, d, w, o, pk, nb, ss, oi, ev, two, em, est, k, t, b, w0, w1, w2, w3, w4, w5, roll, tx,
                 ty, sensed):
    """:func:`online_step` on the groups."""
    full = pack(s.f, s.flags, k, pk, nb, t, b, w0, w1, w2, w3, w4, w5, roll, tx, ty, sensed, two)
    K._on_sample(c, s, d, w, o, k, two)
    tip = o.tip[k, 0]
    var = o.tip[k, 1]
    tip_x = np.nan
    var_x = 0.0
    if two is not None:
        tip_x = o.tip[k, 2]
        var_x = o.tip[k, 3]
    if em is not None:
        _error_steps(em, s, est, k, k + 1, ev[0:1], ev[1:2], two)
        var = ev[0]
        if two is not None:
            var_x = ev[1]
    if oi[OI_SCALE] != 0:
        if oi[OI_FIRST] < 0:
            first = d.count[K.CNT_FIRST_UPDATE]
            if first >= 0:
                oi[OI_FIRST] = oi[OI_BASE] + first
        if oi[OI_FOLD] < d.f.shape[0] and d.f[oi[OI_FOLD], K.D_TIME_S] < t - ss[SS_SETTLE]:
            fold(c, d, w, ss, oi, t, two)
        lam = ss[SS_LAM]
        var = max(var, 0.0) * lam
        var_x = max(var_x, 0.0) * lam
    # a restarted state is no estimate of this sample (flagged, counted)
    skipped = not s.flags[k, K.F_VALID] or s.flags[k, K.F_RESET]
    return (t, b, tip, math.sqrt(max(var, 0.0)), skipped, tip_x, math.sqrt(max(var_x, 0.0))), full


# -- the online arena -------------------------------------------------------------------
# Every buffer of an online estimator is a view of one float, one int and one bool
# array: numba unboxes each array argument of a call from Python (~70 ns), and the
# groups hold ~25 of them (2 µs a call, more than the step itself).  ``lay`` (int64)
# holds the sizes (``L_*``) and then each view's offset (``VIEWS`` order).
L_N, L_CAP, L_M, L_MCAP, L_WIN, L_SCR_R, L_SCR_C, L_SS = range(8)
N_L_SIZES = 8
#: (name, arena, shape in terms of the sizes); arena 0 float, 1 int, 2 bool
VIEWS = (
    ("cs", 0, ("8",)), ("qdiag", 0, ("3", "n")), ("x0", 0, ("n",)), ("p0", 0, ("n", "n")),
    ("sf", 0, ("cap", "NS")), ("df", 0, ("mcap", "ND")), ("x", 0, ("n",)), ("p", 0, ("n", "n")),
    ("pre_x", 0, ("cap", "n")), ("pre_p", 0, ("cap", "n", "n")), ("scratch", 0, ("sr", "sc")),
    ("ox", 0, ("cap", "n")), ("otip", 0, ("cap", "4")), ("op", 0, ("1", "n", "n")), ("pk", 0, ("NPK",)),
    ("nb", 0, ("win", "4")), ("ss", 0, ("nss",)), ("ev", 0, ("2",)),
    ("cols", 1, ("3", "n")), ("di", 1, ("mcap", "NI")), ("slots", 1, ("cap1", "2")), ("count", 1, ("NC",)),
    ("oi", 1, ("NOI",)), ("planes", 1, ("1",)),
    ("flags", 2, ("cap", "NF")), ("store_p", 2, ("1",)),
    # the spare sample buffers, filled ahead of a trim (precopy) and then swapped in
    ("sf_b", 0, ("cap", "NS")), ("pre_x_b", 0, ("cap", "n")), ("pre_p_b", 0, ("cap", "n", "n")),
    ("flags_b", 2, ("cap", "NF")),
)
(V_CS, V_QDIAG, V_X0, V_P0, V_SF, V_DF, V_X, V_P, V_PRE_X, V_PRE_P, V_SCRATCH, V_OX, V_OTIP, V_OP, V_PK,
 V_NB, V_SS, V_EV, V_COLS, V_DI, V_SLOTS, V_COUNT, V_OI, V_PLANES, V_FLAGS, V_STORE_P,
 V_SF_B, V_PRE_X_B, V_PRE_P_B, V_FLAGS_B) = range(len(VIEWS))
#: Consts' scalars in the ``cs`` view
CS_LENGTH, CS_EI, CS_CLAMP, CS_GATE, CS_HISTORY, CS_FT_GATE, CS_FT_MAX_RUN, CS_GAP = range(8)


def arena(n: int, cap: int, mcap: int, win: int, scratch: tuple[int, int], nss: int
          ) -> tuple[NDArray, NDArray, NDArray, NDArray, dict[str, NDArray]]:
    """A new arena ``(fa, ia, ba, lay, views)`` (zeros): the views by name, as numpy views."""
    dims = {"n": n, "cap": cap, "cap1": cap + 1, "mcap": mcap, "win": win, "sr": scratch[0],
            "sc": scratch[1], "nss": nss, "NS": K.N_S_FIELDS, "ND": K.N_D_FIELDS, "NI": K.N_I_FIELDS,
            "NF": K.N_F_FIELDS, "NC": K.N_COUNTS, "NOI": N_OI, "NPK": N_PK}
    shapes = [tuple(dims[d] if d in dims else int(d) for d in shape) for _, _, shape in VIEWS]
    lay = np.zeros(N_L_SIZES + len(VIEWS), dtype=np.int64)
    lay[[L_N, L_CAP, L_M, L_MCAP, L_WIN, L_SCR_R, L_SCR_C, L_SS]] = n, cap, 0, mcap, win, *scratch, nss
    ends = [0, 0, 0]
    for v, ((_, a, _), shape) in enumerate(zip(VIEWS, shapes)):
        lay[N_L_SIZES + v] = ends[a]
        ends[a] += int(np.prod(shape))
    fa, ia, ba = np.zeros(ends[0]), np.zeros(ends[1], dtype=np.int64), np.zeros(ends[2], dtype=np.bool_)
    views = {}
    for v, ((name, a, _), shape) in enumerate(zip(VIEWS, shapes)):
        o = int(lay[N_L_SIZES + v])
        views[name] = (fa, ia, ba)[a][o : o + int(np.prod(shape))].reshape(shape)
    return fa, ia, ba, lay, views


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _v(a, lay, v, size):
    o = lay[N_L_SIZES + v]
    return a[o : o + size]


def _c_view_py(a, shape):
    return a.reshape(shape)


try:  # numba's array internals (stable since 0.5x; if they move, the general reshape)
    from numba.core import cgutils
    from numba.core.imputils import impl_ret_borrowed
    from numba.extending import intrinsic
    from numba.np.arrayobj import make_array, populate_array
except ImportError:  # pragma: no cover
    intrinsic = None

if numba.config.DISABLE_JIT:
    _c_view = _c_view_py
elif intrinsic is None:  # pragma: no cover
    _c_view = njit(cache=True, no_cpython_wrapper=True)(_c_view_py)
else:
    @intrinsic
    def _c_view(typingctx, a, shape):
        """``a.reshape(shape)`` for a 1-D C-contiguous ``a`` of exactly ``prod(shape)``
        items (the caller checks), without numba's general reshape (a C helper call,
        ~27 ns; the step builds ~20 views a call: half a microsecond)."""
        if not (isinstance(a, types.Array) and a.ndim == 1 and a.layout == "C"
                and isinstance(shape, types.BaseTuple) and len(shape) >= 1
                and all(isinstance(d, types.Integer) for d in shape)):
            return None
        ret = a.copy(ndim=len(shape), layout="C")

        def codegen(context, builder, sig, args):
            ary = make_array(sig.args[0])(context, builder, args[0])
            dims = [context.cast(builder, d, t, types.intp)
                    for d, t in zip(cgutils.unpack_tuple(builder, args[1]), sig.args[1])]
            strides, acc = [], ary.itemsize
            for d in reversed(dims):  # C order: the last axis is the itemsize apart
                strides.insert(0, acc)
                acc = builder.mul(acc, d)
            out = make_array(sig.return_type)(context, builder)
            populate_array(out, data=ary.data, shape=dims, strides=strides, itemsize=ary.itemsize,
                           meminfo=ary.meminfo)
            return impl_ret_borrowed(context, builder, sig.return_type, out._getvalue())

        return ret(a, shape), codegen


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _vs(a, lay, v, rows, cols):
    """View ``v`` of the arena ``a`` as a ``(rows, cols)`` C-ordered array."""
    x = _v(a, lay, v, rows * cols)
    if x.size != rows * cols:  # (an arena too short: never, but a view must not run past it)
        raise IndexError("arena view out of range")
    return _c_view(x, (rows, cols))


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _vs3(a, lay, v, d0, d1, d2):
    """View ``v`` of the arena ``a`` as a ``(d0, d1, d2)`` C-ordered array."""
    x = _v(a, lay, v, d0 * d1 * d2)
    if x.size != d0 * d1 * d2:
        raise IndexError("arena view out of range")
    return _c_view(x, (d0, d1, d2))


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _groups(fa, ia, ba, lay):
    """The kernels' groups (and the step's arrays) as views of the arena."""
    n, cap, m = lay[L_N], lay[L_CAP], lay[L_M]
    cs = _v(fa, lay, V_CS, 8)
    c = K.Consts(cs[CS_LENGTH], cs[CS_EI], cs[CS_CLAMP], _vs(ia, lay, V_COLS, 3, n),
                 _vs(fa, lay, V_QDIAG, 3, n), _v(fa, lay, V_X0, n),
                 _vs(fa, lay, V_P0, n, n), cs[CS_GATE], cs[CS_HISTORY], cs[CS_FT_GATE],
                 cs[CS_FT_MAX_RUN], _v(ia, lay, V_PLANES, 1)[0], cs[CS_GAP])
    s = K.Samples(_vs(fa, lay, V_SF, cap, K.N_S_FIELDS),
                  _vs(ba, lay, V_FLAGS, cap, K.N_F_FIELDS))
    # the first m rows of the detection rows (capacity mcap): the first m * fields entries
    d = K.Dets(_vs(fa, lay, V_DF, m, K.N_D_FIELDS),
               _vs(ia, lay, V_DI, m, K.N_I_FIELDS),
               _vs(ia, lay, V_SLOTS, cap + 1, 2), _v(ia, lay, V_COUNT, K.N_COUNTS))
    sr, sc = lay[L_SCR_R], lay[L_SCR_C]
    w = K.Work(_v(fa, lay, V_X, n), _vs(fa, lay, V_P, n, n),
               _vs(fa, lay, V_PRE_X, cap, n),
               _vs3(fa, lay, V_PRE_P, cap, n, n),
               _vs(fa, lay, V_SCRATCH, sr, sc))
    o = K.Out(_vs(fa, lay, V_OX, cap, n), _vs(fa, lay, V_OTIP, cap, 4),
              _vs3(fa, lay, V_OP, 1, n, n), _v(ba, lay, V_STORE_P, 1)[0])
    win = lay[L_WIN]
    return (c, s, d, w, o, _v(fa, lay, V_PK, N_PK), _vs(fa, lay, V_NB, win, 4),
            _v(fa, lay, V_SS, lay[L_SS]), _v(ia, lay, V_OI, N_OI), _v(fa, lay, V_EV, 2))


@njit(cache=True, error_model="numpy")
def online_step(fa, ia, ba, lay, two, em, est, k, t, b, w0, w1, w2, w3, w4, w5, roll, tx, ty, sensed):
    """One :meth:`OnlineEstimator.add_ft` (its inputs checked) on the estimator's arena
    (:func:`arena`): :func:`pack` into buffer row ``k``, the event kernel, ``kf``'s error
    model (``em, est``; None for a filter without one: pruned), the variance scale
    (``oi[OI_SCALE]``).  Returns the fields of the :class:`~needlefuse.fusion.Estimate`
    (``time_s, depth_m, tip_m, tip_sigma_m, skipped, tip_x_m, tip_x_sigma_m``; the x
    fields are meaningless for one plane) and whether the noise window just filled."""
    c, s, d, w, o, pk, nb, ss, oi, ev = _groups(fa, ia, ba, lay)
    res = _online_step(c, s, d, w, o, pk, nb, ss, oi, ev, two, em, est, k, t, b, w0, w1, w2, w3, w4, w5,
                       roll, tx, ty, sensed)
    if oi[OI_CP_SRC] > 0:  # a trim is coming: a few more rows to keep moved ahead of it
        precopy(fa, ba, lay, oi, k + 1, PRECOPY_ROWS)
    elif k + 1 >= oi[OI_CP_AT]:
        start_move(s.f, k + 1, t - c.history_s - TRIM_MARGIN_S, oi)
    return res


@njit(cache=True, error_model="numpy")
def online_arrival(fa, ia, ba, lay, two, n_len, t, z, y, r, ux):
    """One :meth:`OnlineEstimator.add_us` (its inputs checked, a free detection row):
    the row inserted in acquisition order (equal times: arrival order) with the slot
    ranges kept up to date, then the event kernel ``_on_arrival`` (pending, dropped,
    or attached and replayed); a dropped row leaves again.  Returns the detection's
    state (the estimate it changes is the next :meth:`~OnlineEstimator.add_ft`'s)."""
    c, s, d, w, o, pk, nb, ss, oi, ev = _groups(fa, ia, ba, lay)
    m, mcap = lay[L_M], lay[L_MCAP]
    df = _vs(fa, lay, V_DF, mcap, K.N_D_FIELDS)
    di = _vs(ia, lay, V_DI, mcap, K.N_I_FIELDS)
    sf = s.f
    if n_len == 0 or t > sf[n_len - 1, K.S_TIME_S]:
        slot = K.SLOT_UNKNOWN  # pending: its step is the next sample's
    else:
        slot = _after(sf[:n_len, K.S_TIME_S], t)
    j = _after(df[:m, K.D_TIME_S], t)
    for i in range(m, j, -1):
        df[i] = df[i - 1]
        di[i] = di[i - 1]
    df[j] = (t, z, y, r, np.nan, 0.0, ux, 0.0)  # columns K.D_*
    di[j] = (slot, K.DET_NOT_ARRIVED, 0, 0)  # columns K.I_*
    lay[L_M] = m + 1
    ranges_insert(d.slots, di, j, m + 1)
    if j < oi[OI_FOLD]:  # among the folded rows: far too late, it will be dropped
        oi[OI_FOLD] += 1
    dn = K.Dets(df[: m + 1], di[: m + 1], d.slots, d.count)
    state = K._on_arrival(c, s, dn, w, o, j, n_len, two)
    if state == K.DET_DROPPED:
        for i in range(j, m):
            df[i] = df[i + 1]
            di[i] = di[i + 1]
        lay[L_M] = m
        ranges_remove(d.slots, di, j, m)
        if j < oi[OI_FOLD]:
            oi[OI_FOLD] -= 1
    elif state == K.DET_ATTACHED and n_len > 0:
        if oi[OI_CP_SRC] > 0 and di[j, K.I_SLOT] < oi[OI_CP_CUR]:
            # the replay rewrote the rows from the detection's slot on (_kernels._recompute):
            # those moved ahead of the trim are moved again
            oi[OI_CP_CUR] = max(di[j, K.I_SLOT], oi[OI_CP_SRC])
    return state


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _after(a, t):
    """The number of entries of the sorted ``a`` that are ``<= t`` (numpy's
    ``searchsorted(a, t, side="right")``)."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if a[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    return lo


# -- counts and trimming ------------------------------------------------------------------
#: ``count_ft`` outcome order (``_filter.FT_COUNT_KEYS``)
FT_USED, FT_REJECTED, FT_IMPLAUSIBLE, FT_SHALLOW, FT_NONFINITE, FT_RESET = range(6)
#: ``trim``'s totals: the F/T outcomes (``FT_*``), then detections used, rejected, dropped
T_US_USED, T_US_REJECTED, T_US_DROPPED = 6, 7, 8
N_T = 9


@njit(cache=True, error_model="numpy")
def count_ft(flags, lo, hi, out):
    """Add the outcomes of samples ``lo..hi-1`` (``Samples.flags`` rows) to ``out[FT_*]``:
    each sample once, a reset sample only as ``reset`` (``_filter.ft_counts``)."""
    for k in range(lo, hi):
        if not flags[k, K.F_VALID]:
            out[FT_NONFINITE] += 1
        elif flags[k, K.F_RESET]:
            out[FT_RESET] += 1
        elif flags[k, K.F_REJECTED]:
            out[FT_REJECTED] += 1
        elif flags[k, K.F_IMPLAUSIBLE]:
            out[FT_IMPLAUSIBLE] += 1
        elif flags[k, K.F_UPDATE]:
            out[FT_USED] += 1
        else:
            out[FT_SHALLOW] += 1


@njit(cache=True, error_model="numpy")
def count_det(df, di, j, gate, out):
    """Add detection row ``j``'s outcome to ``out[T_US_*]`` (attached: used, or rejected
    beyond the gate; dropped); pending and held rows count nowhere."""
    state = di[j, K.I_STATE]
    if state == K.DET_ATTACHED:
        if gate > 0.0 and df[j, K.D_NIS] > gate:
            out[T_US_REJECTED] += 1
        else:
            out[T_US_USED] += 1
    elif state == K.DET_DROPPED:
        out[T_US_DROPPED] += 1


@njit(cache=True, error_model="numpy")
def reslot(di, slots):
    """The slot ranges ``slots[s] = [first, last + 1)`` of the rows ``di`` attached to
    slot ``s`` (empty where none), from scratch."""
    for s_ in range(slots.shape[0]):
        slots[s_, 0] = 0
        slots[s_, 1] = 0
    _set_ranges(di, slots)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _set_ranges(di, slots):
    """The rows' ranges into a table empty at their slots (:func:`reslot`)."""
    for j in range(di.shape[0]):
        s_ = di[j, K.I_SLOT]
        if 0 <= s_ < slots.shape[0]:
            if slots[s_, 1] <= slots[s_, 0]:
                slots[s_, 0] = j
            slots[s_, 1] = j + 1


@njit(cache=True, error_model="numpy")
def trim(fa, ia, ba, lay, drop, n_len, gate, totals):
    """Online: the buffer's first ``drop`` of ``n_len`` samples go (their F/T outcomes and
    the detections of their steps into ``totals``); the rest move to the front with
    their stored states, the detection rows with their slots.  Returns the rows kept.
    (The fallback of :func:`swap_trim`, when no move ran ahead of the trim: then nothing was
    counted ahead either, ``OI_CNT_CUR`` is 0, and every dropped row is counted here.)"""
    c, s, d, w, o, pk, nb, ss, oi, ev = _groups(fa, ia, ba, lay)
    count_ft(s.flags, 0, drop, totals)
    sf, flags, pre_x, pre_p = s.f, s.flags, w.pre_x, w.pre_p
    n = pre_x.shape[1]
    for k in range(n_len - drop):
        for i in range(sf.shape[1]):
            sf[k, i] = sf[k + drop, i]
        for i in range(flags.shape[1]):
            flags[k, i] = flags[k + drop, i]
        for i in range(n):
            pre_x[k, i] = pre_x[k + drop, i]
            for j in range(n):
                pre_p[k, i, j] = pre_p[k + drop, i, j]
    return _forget(d, lay, drop, gate, totals)


@njit(cache=True, error_model="numpy")
def swap_trim(fa, ia, ba, lay, n_len, gate, totals):
    """Online, the buffer full and the rows to keep moved ahead (:func:`precopy`, from row
    ``oi[OI_CP_SRC]``): the last rows moved, the first ``OI_CP_SRC`` rows' F/T outcomes
    and detections into ``totals``, then the spare buffers swapped in (their offsets in
    ``lay``): :func:`trim`'s result, without moving the whole kept window in one call;
    the bookkeeping (``OI_BASE``, ``OI_FOLD``) too.  Returns the detection rows kept."""
    c, s, d, w, o, pk, nb, ss, oi, ev = _groups(fa, ia, ba, lay)
    drop = oi[OI_CP_SRC]
    precopy(fa, ba, lay, oi, n_len, n_len)  # (the rest of the rows to drop counted too)
    for i in range(N_FT):
        totals[i] += oi[OI_CNT + i]
        oi[OI_CNT + i] = 0
    oi[OI_CNT_CUR] = 0
    _swap(lay, V_SF, V_SF_B)
    _swap(lay, V_PRE_X, V_PRE_X_B)
    _swap(lay, V_PRE_P, V_PRE_P_B)
    _swap(lay, V_FLAGS, V_FLAGS_B)
    oi[OI_CP_SRC] = 0
    oi[OI_CP_CUR] = 0
    m_before = d.f.shape[0]
    kept = _forget(d, lay, drop, gate, totals)
    oi[OI_BASE] += drop
    # the forgotten rows are the oldest, folded in already (older than the settle time)
    oi[OI_FOLD] = max(oi[OI_FOLD] - (m_before - kept), 0)
    return kept


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _swap(lay, a, b):
    o = lay[N_L_SIZES + a]
    lay[N_L_SIZES + a] = lay[N_L_SIZES + b]
    lay[N_L_SIZES + b] = o


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def start_move(sf, n_len, keep_from_t, oi):
    """Online, an eighth before the buffer is full: the move ahead of the trim starts from
    the first row to keep, the last sample before ``keep_from_t`` (no admissible late
    detection reaches further back, now or later); none while that is row 0."""
    lo, hi = 0, n_len
    while lo < hi:  # numpy's searchsorted(times, keep_from_t, side="left")
        mid = (lo + hi) // 2
        if sf[mid, K.S_TIME_S] < keep_from_t:
            lo = mid + 1
        else:
            hi = mid
    if lo - 1 > 0:
        oi[OI_CP_SRC] = lo - 1
        oi[OI_CP_CUR] = lo - 1


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def precopy(fa, ba, lay, oi, hi, most):
    """Online, ahead of a trim: up to ``most`` sample rows from ``oi[OI_CP_CUR]`` (below
    ``hi``) with their stored states to the spare buffers, row ``r`` to ``r - OI_CP_SRC``.
    A row moved is rewritten only by a late detection's replay: :func:`online_arrival`
    then moves it again (``OI_CP_CUR`` back to the detection's slot).  And up to ``most``
    of the rows to drop have their F/T outcomes counted (into ``oi[OI_CNT:]``; final:
    no replay reaches them), so that the trim counts only what is left of them."""
    c_lo = oi[OI_CNT_CUR]
    c_hi = min(oi[OI_CP_SRC], c_lo + most)
    if c_hi > c_lo:
        count_ft(_vs(ba, lay, V_FLAGS, lay[L_CAP], K.N_F_FIELDS), c_lo, c_hi, oi[OI_CNT : OI_CNT + N_FT])
        oi[OI_CNT_CUR] = c_hi
    lo = oi[OI_CP_CUR]
    hi = min(hi, lo + most)
    if hi <= lo:
        return
    src, n = oi[OI_CP_SRC], lay[L_N]
    _move(fa, lay, V_SF, V_SF_B, K.N_S_FIELDS, lo, hi, src)
    _move(fa, lay, V_PRE_X, V_PRE_X_B, n, lo, hi, src)
    _move(fa, lay, V_PRE_P, V_PRE_P_B, n * n, lo, hi, src)
    _move(ba, lay, V_FLAGS, V_FLAGS_B, K.N_F_FIELDS, lo, hi, src)
    oi[OI_CP_CUR] = hi


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _move(a, lay, live, spare, width, lo, hi, src):
    """Rows ``lo..hi-1`` of view ``live`` (``width`` entries a row, C order) to rows
    ``lo - src..`` of view ``spare`` (another part of the same arena ``a``)."""
    o_from = lay[N_L_SIZES + live]
    o_to = lay[N_L_SIZES + spare] - src * width
    for i in range(lo * width, hi * width):
        a[o_to + i] = a[o_from + i]


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _forget(d, lay, drop, gate, totals):
    """A trim's detection part: the rows of the dropped steps are counted into ``totals``
    and forgotten, the others move with their slots (shifted by ``drop``)."""
    cnt = d.count
    cnt[K.CNT_TRIMMED] += drop
    if cnt[K.CNT_FIRST_UPDATE] >= 0:
        # older than the buffer: any detection that can still arrive is after it
        cnt[K.CNT_FIRST_UPDATE] = max(cnt[K.CNT_FIRST_UPDATE] - drop, 0)
    # detections of the dropped steps are forgotten (counted); the others move with their slots
    df, di, slots = d.f, d.i, d.slots
    kept = 0
    for j in range(df.shape[0]):
        slot = di[j, K.I_SLOT]
        if slot != K.SLOT_UNKNOWN:
            # only the slots of the rows hold ranges: cleared here, set at their new slots
            # below (not the whole table of cap + 1 rows rebuilt)
            if 0 <= slot < slots.shape[0]:
                slots[slot, 0] = 0
                slots[slot, 1] = 0
            slot -= drop
            di[j, K.I_SLOT] = slot
            if slot < 1:
                count_det(df, di, j, gate, totals)
                continue
        for i in range(df.shape[1]):
            df[kept, i] = df[j, i]
        for i in range(di.shape[1]):
            di[kept, i] = di[j, i]
        kept += 1
    lay[L_M] = kept
    _set_ranges(di[:kept], slots)
    return kept


@njit(cache=True, error_model="numpy")
def ranges_insert(slots, di, j, m):
    """Online: detection row ``j`` of ``m`` was inserted (rows ``j..`` moved down one): every
    slot's row range ``[a, b)`` follows its rows (``a >= j``: ``a + 1``; ``b > j``: ``b + 1``).
    Only the slots of the rows after ``j`` can hold such a range (:func:`_shift_ranges`)."""
    if not _shift_ranges(slots, di, j + 1, m, j, 1):
        for s_ in range(slots.shape[0]):
            _shift_range(slots, s_, j, 1)


@njit(cache=True, error_model="numpy")
def ranges_remove(slots, di, j, m):
    """Online: detection row ``j`` was removed (rows after it, now ``j..m-1``, moved up one)."""
    if not _shift_ranges(slots, di, j, m, j, -1):
        for s_ in range(slots.shape[0]):
            _shift_range(slots, s_, j, -1)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _shift_range(slots, s_, j, step):
    """One slot's range after a row inserted (``step`` 1) or removed (-1) at ``j``."""
    if slots[s_, 0] > j or (step > 0 and slots[s_, 0] == j):
        slots[s_, 0] += step
    if slots[s_, 1] > j:
        slots[s_, 1] += step


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _shift_ranges(slots, di, lo, hi, j, step):
    """:func:`_shift_range` for the slots of rows ``lo..hi-1`` only, each once, instead of
    all ``cap + 1`` slots (a detection's cost grew with the buffer).  A non-empty range
    ``[a, b)`` holds rows of its own slot only; one that moves (``b > j``) holds a row
    after ``j``, so its slot is among these rows' (an empty range, moved or not, stays
    empty: it can be left).  Rows are in acquisition order and so are their slots; if
    not, nothing is changed and False returned (the caller then shifts every slot)."""
    n_slots = slots.shape[0]
    last = -1
    for i in range(lo, hi):
        s_ = di[i, K.I_SLOT]
        if 0 <= s_ < n_slots:
            if s_ < last:
                return False
            last = s_
    last = -1
    for i in range(lo, hi):
        s_ = di[i, K.I_SLOT]
        if 0 <= s_ < n_slots and s_ != last:
            _shift_range(slots, s_, j, step)
            last = s_
    return True
