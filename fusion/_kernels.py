"""The one compiled core of the Kalman filter (numba).

A lean implementation of the linear Kalman filter for the load state;
``tests/fusion/test_filter.py`` proves it equal to filterpy's ``KalmanFilter``
(predict with ``F = I`` and ``Q``, update with a per-call ``H`` and full
``R``) and ``rts_smoother`` on the same inputs, for every shipped layout.  It
exists for speed only: filterpy costs ~60 µs per step, this well under 1 µs.

Every piece is written once:

* :func:`ft_rows` / :func:`shape_row` -- the measurement rows (equal to
  ``needlefuse.model.LoadModel.base_map`` / ``shape_map``, tested to 1e-12);
* :func:`scalar_update` -- the Kalman update with one scalar measurement;
* :func:`innovation_nis`, :func:`_gate_open`, :func:`_restart_if_not_finite` --
  the force/torque protections: innovation gate (which opens for a persistent
  change) and the restart of a state that stopped being finite;
* :func:`_steps` -- the sequential force/torque step over a range of samples;
* :func:`_apply_slot` -- the detections attached to one step;
* :func:`on_arrival` / :func:`on_sample` -- the late-detection logic (arrival,
  pending, attach, roll back and replay), used by *both* the batch replay
  :func:`run_trial` and :class:`~needlefuse.fusion.OnlineEstimator`.

Inputs are grouped in four namedtuples (numba types a namedtuple by its
fields, so every group is one argument and no kernel takes more than a few):

``Consts``  needle constants, state layout, tuning, prior and process noise;
``Samples`` the per-sample force/torque values (a buffer online);
``Dets``    the detections, sorted by acquisition time, and the slots;
``Work``    the filter state, the stored pre-detection states and scratch;
``Out``     the per-sample outputs.

A group packs its fields as columns of a few 2-D arrays (named column
indices ``S_*``, ``D_*``, ``I_*``): see the note at ``S_TIME_S``.

The state layout is a list of *columns*: ``Consts.cols[0, i]`` says what
state ``i`` is (``COL_POLY`` with power ``cols[1, i]``, ``COL_TIP``, ``COL_BIAS_FY``,
``COL_BIAS_MX``); the measurement rows are built column by column, so a new
kind of state is a new column kind, not a new kernel (docs/fusion.md).

Only the entry points (``run_trial``, ``on_arrival``, ``on_sample``,
``readout``, ``_rts_backward``, and ``ft_rows`` / ``shape_row`` for the tests)
get a CPython wrapper: the others are called from compiled code alone
(``no_cpython_wrapper``; a wrapper is ~0.4 s of a cold start each).  The
public ``on_arrival`` / ``on_sample`` / ``ft_rows`` / ``shape_row`` are thin
wrappers of ``_on_arrival`` / ... so that the batch path compiles no wrapper
it never calls.  The per-sample pieces (rows, scalar update, tip readout,
output store) are compiled once each and *called*, not inlined: every
``inline="always"`` call site compiled its own copy, and calling them cost
~2 s less of a cold start for a per-sample cost within noise (LLVM still
inlines them where the linked module allows).

Callers must hand in writable C-contiguous float64 / int64 / bool arrays
(see :func:`needlefuse.fusion._filter.f64`): numba compiles one
specialisation per distinct argument type, and read-only or strided arrays
would each compile (and cache) another one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

# -- named constants --------------------------------------------------------------

#: Detection states (``Dets.state``).
DET_NOT_ARRIVED = 0  #: known to the caller, not yet available to the filter
DET_PENDING = 1  #: arrived, acquired after the newest sample: waits for the next one
DET_ATTACHED = 2  #: attached to a step (and applied, unless the gate rejected it)
DET_DROPPED = 3  #: arrived more than ``history_s`` after its acquisition
#: acquired before the state had any force/torque data (before the first
#: accepted F/T update): gating it against the bare prior would let an outlier
#: in, so it waits and is applied right after that first update
DET_HELD = 4

#: An open F/T gate closes at the first sample whose NIS is below this
#: fraction of ``ft_gate_chi2`` (10 for the default 100: a ~3-sigma innovation,
#: which a clean sample is below 99.8 % of the time).  Hysteresis: closing at
#: the gate itself would shut the filter out again, 50 ms at a time, while it
#: converges to a new load.  Clean logs never open the gate, so this never
#: changes their results.
GATE_CLOSE_FRACTION = 0.1

#: Column kinds of the state layout (``Consts.col_kind``).
COL_POLY = 0  #: distributed load of power ``col_power`` (N/m), eq. 3
COL_TIP = 1  #: tip load (N)
COL_BIAS_FY = 2  #: Fy sensor bias (N)
COL_BIAS_MX = 3  #: Mx sensor bias (N·m)
# Two bending planes (format 1.1): ``Consts.cols[2]`` is each column's plane
# (PLANE_Y, PLANE_X).  Loads of kind COL_POLY / COL_TIP are world-frame loads
# of their plane; the sensor biases live in the sensor frame, which turns with
# the needle; COL_TIP_NEEDLE is a tip load fixed to the needle (the bevel's
# cutting load), component ``plane`` of the needle frame: it turns with the roll.
COL_BIAS_FX = 4  #: Fx sensor bias (N), sensor frame
COL_BIAS_MY = 5  #: My sensor bias (N·m), sensor frame
COL_TIP_NEEDLE = 6  #: tip load in the needle (sensor) frame (N)
#: Two planes, a grid template (format 1.1): the moment ``m = R z_g`` (N·m) of
#: the template's lateral reaction R on the needle (world frame, component
#: ``plane``) about the clamp tip; R = m / z_g is a point load at
#: ``z_g = L - b - gap`` while ``z_g > 0`` (its rows are zero otherwise).
COL_TEMPLATE = 7
PLANE_Y = 0
PLANE_X = 1

#: ``Dets.count`` entries.
CNT_PENDING = 0  #: detections in state DET_PENDING
CNT_TRIMMED = 1  #: samples dropped from the front of an online buffer (0 in batch)
CNT_FIRST_UPDATE = 2  #: step of the first accepted F/T update (buffer index), -1 before it
CNT_HELD = 3  #: detections in state DET_HELD
N_COUNTS = 4

#: ``Dets.slot`` of a pending detection online (its step is not known yet).
SLOT_UNKNOWN = np.iinfo(np.int64).max
#: What :func:`_attach` returns for a held detection (no step yet).
STEP_HELD = -2

# Columns of the packed per-sample and per-detection arrays.  Each group holds
# a few 2-D arrays rather than one array per field on purpose: numba passes
# every array as ~7 machine words and reference-counts it at every call, so
# with one array per field a kernel that does nothing took 1.1 s to compile
# (0.07 s with one array) and 10 µs to call from Python.
S_TIME_S, S_DEPTH_M, S_FY_N, S_MX_NM, S_DSPAN_M, S_TSPAN_S, S_R_FY, S_R_MX, S_FT_NIS = range(9)
# two planes only (Consts.planes == 2): the sensor's x pair, its noise, the roll
# (rad) and the roll travelled since the previous valid sample (rad)
S_FX_N, S_MY_NM, S_R_FX, S_R_MY, S_ROLL_RAD, S_RSPAN_RAD, S_COS, S_SIN = range(9, 17)
# a grid template (two planes, Consts.template_gap_m >= 0): the measured
# template force [R_y, R_x] in W (NaN: not measured at this sample), its noise
# variance (0: no sensed-force row), the hole constraint's noise variance this
# sample (0: no hole row)
S_TPL_Y_N, S_TPL_X_N, S_R_TPL, S_R_HOLE = range(17, 21)
N_S_FIELDS = 21  # S_COS, S_SIN: cos and sin of the roll (computed once, at the boundary)
# Samples.flags.  Inputs (set at the boundary): F_VALID finite wrench;
# F_UPDATE valid, deep enough and physically plausible; F_IMPLAUSIBLE valid and
# deep enough but beyond FilterConfig.ft_max_*.  Written by _steps (outputs,
# rewritten on every replay): F_REJECTED the F/T innovation gate rejected the
# sample; F_GATE_OPEN used although beyond the gate (a persistent change, not a
# glitch); F_RESET the state stopped being finite and restarted from the prior.
F_VALID, F_UPDATE, F_IMPLAUSIBLE, F_REJECTED, F_GATE_OPEN, F_RESET = range(6)
N_F_FIELDS = 6
D_TIME_S, D_Z_M, D_Y_M, D_R_M2, D_NIS, D_DEPTH_M = range(6)
# two planes: the x deflection (NaN: y only) and the roll at acquisition
D_X_M, D_ROLL_RAD = 6, 7
N_D_FIELDS = 8
#: Batch only: ``Dets.f`` may carry, from this column on, each attached
#: detection's pre-detection state (``n`` means, then the ``n x n`` covariance
#: row by row) as stored for its step: what the variance scale and the
#: detection predictions read after a run, now that ``Work.pre_*`` is a ring.
D_PRE = N_D_FIELDS
I_SLOT, I_STATE, I_AVAIL_STEP, I_BY_AVAIL = range(4)
N_I_FIELDS = 4


class Consts(NamedTuple):
    length_m: float
    ei_nm2: float
    clamp_m: float
    cols: np.ndarray  # (3, n) int64: kind (COL_*), power of a COL_POLY column, plane
    qdiag: np.ndarray  # (3, n): variance per metre of insertion, per second, per radian of roll
    x0: np.ndarray  # (n,) prior mean
    p0: np.ndarray  # (n, n) prior covariance
    gate_chi2: float
    history_s: float
    ft_gate_chi2: float  # F/T innovation gate (NIS per channel); 0 disables
    ft_gate_max_run_s: float  # a rejected run longer than this opens the gate
    planes: int  # 1: today's planar filter (y); 2: both planes, sensor-frame channels, roll
    template_gap_m: float  # grid template to tissue entry (m); < 0: no template columns


class Samples(NamedTuple):
    f: np.ndarray  # (N, N_S_FIELDS) float64: columns S_*
    flags: np.ndarray  # (N, N_F_FIELDS) bool: columns F_*


class Dets(NamedTuple):
    f: np.ndarray  # (M, N_D_FIELDS) float64, rows sorted by acquisition time: columns D_*
    i: np.ndarray  # (M, N_I_FIELDS) int64: I_SLOT (step + 1), I_STATE (DET_*),
    #                I_AVAIL_STEP (first sample index at which it is available; batch),
    #                I_BY_AVAIL (row j: the j-th detection by availability; batch)
    slots: np.ndarray  # (N + 1, 2) int64: detections of slot s are rows slots[s, 0]:slots[s, 1]
    count: np.ndarray  # (N_COUNTS,) int64: CNT_*


class Work(NamedTuple):
    x: np.ndarray  # (n,) current mean
    p: np.ndarray  # (n, n) current covariance
    pre_x: np.ndarray  # (W, n) state after step k's F/T update, before its detections, in row k % W
    pre_p: np.ndarray  # (W, n, n)   (a ring: W covers the replay window; online W = buffer, k < W)
    scratch: np.ndarray  # (6, n): rows h_fy, h_mx, ph, row, h_fx, h_my; two planes
    #                      (12, max(n, 4)): also P h per channel (6-9), innovation variances (10)


class Out(NamedTuple):
    x: np.ndarray  # (N, n) posterior mean per sample
    tip: np.ndarray  # (N, 4): tip deflection (m) and its variance (m²), y then x (planes 2)
    p: np.ndarray  # (N, n, n) posteriors when store_p, else (1, n, n)
    store_p: bool


def two_flag(planes: int) -> bool | None:
    """The ``two`` argument of the event kernels: ``None`` for a planar filter
    (numba then prunes the two-plane branches and never compiles their
    kernels), ``True`` for two planes."""
    return True if int(planes) == 2 else None


def bound(kernel, *example_args):
    """The compiled entry point of ``kernel`` for the types of ``example_args``.

    Calling a numba dispatcher first types every argument (for the grouped
    namedtuples here ~20 µs a call); the online estimator calls the same
    kernels with the same argument types thousands of times a second, so it
    resolves the specialisation once.  Falls back to the dispatcher itself
    (e.g. under ``NUMBA_DISABLE_JIT=1``, where kernels are Python functions).
    """
    try:
        from numba import typeof

        sig = tuple(typeof(a) for a in example_args)
        kernel.compile(sig)
        return kernel.overloads[sig].entry_point
    except Exception:  # not a dispatcher (DISABLE_JIT), or numba internals changed
        return kernel


# -- measurement rows (a kernel copy of model/_loads.py, tested equal) ------------


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _zg(length_m, depth_m, gap_m):
    """The template hole's position ``z_g = (L - b) - gap`` (as
    ``needlefuse.model.template_position_m``), 0 where it does not act
    (``z_g <= 0``, or no template: ``gap_m < 0``)."""
    if gap_m < 0.0:
        return 0.0
    zg = (length_m - depth_m) - gap_m
    return zg if zg > 0.0 else 0.0


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_rows(depth_m, length_m, clamp_m, kinds, powers, h_fy, h_mx):
    """Rows with ``Fy = h_fy @ x`` (eq. 7 plus bias) and ``Mx = h_mx @ x``
    (``M_b - c F_b``, eq. 9, moments about the sensor centre, plus bias).

    ``kinds, powers`` are ``Consts.cols[0], cols[1]``.  The row kernels take
    the fields, not the group: they run per sample inside the hot loop, where
    every field read of a group costs a reference-count update.
    """
    b = depth_m
    for k in range(kinds.shape[0]):
        kind = kinds[k]
        if kind == COL_POLY:
            i = powers[k]
            d1 = b / (i + 1)
            d2 = b * b / ((i + 1) * (i + 2))
            h_fy[k] = d1
            h_mx[k] = (d2 - d1 * length_m) - clamp_m * d1
        elif kind == COL_TIP:
            h_fy[k] = 1.0
            h_mx[k] = -length_m - clamp_m
        elif kind == COL_BIAS_FY:
            h_fy[k] = 1.0
            h_mx[k] = 0.0
        else:  # COL_BIAS_MX
            h_fy[k] = 0.0
            h_mx[k] = 1.0


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_rows2(depth_m, cs, sn, length_m, clamp_m, kinds, powers, planes, sc, zg):
    """Both planes: rows of the four sensor channels ``Fy, Mx, Fx, My`` (sensor
    frame, turned by the roll ``theta`` with ``cs, sn = cos, sin theta``) in
    ``sc[0], sc[1], sc[4], sc[5]``.

    World-frame loads ``p_y, p_x`` give ``Fy_W = h_f p_y``, ``Mx_W = h_m p_y``,
    ``Fx_W = h_f p_x``, ``My_W = -h_m p_x`` (``h_f, h_m`` the planar rows of
    :func:`_ft_rows`); the sensor reads them turned back,
    ``[Fx, Fy]_S = R(theta)^T [Fx, Fy]_W`` (and the moments alike), plus its
    own biases.  A needle-frame tip load enters its sensor pair unturned.
    The template (``COL_TEMPLATE``, state ``m = R z_g``) is a world-frame point
    load ``R = m / z_g`` at ``zg`` (``h_f = 1 / z_g``, ``h_m = -(z_g + c) / z_g``),
    nothing where ``zg = 0``.
    """
    b = depth_m
    tip_m = -length_m - clamp_m
    for k in range(kinds.shape[0]):
        kind = kinds[k]
        hf = 0.0
        hm = 0.0
        if kind == COL_POLY:
            i = powers[k]
            d1 = b / (i + 1)
            d2 = b * b / ((i + 1) * (i + 2))
            hf = d1
            hm = (d2 - d1 * length_m) - clamp_m * d1
        elif kind == COL_TIP:
            hf = 1.0
            hm = tip_m
        elif kind == COL_TEMPLATE and zg > 0.0:
            hf = 1.0 / zg
            hm = (-zg - clamp_m) / zg
        sc[0, k] = 0.0
        sc[1, k] = 0.0
        sc[4, k] = 0.0
        sc[5, k] = 0.0
        if kind == COL_POLY or kind == COL_TIP or kind == COL_TEMPLATE:
            if planes[k] == PLANE_Y:
                sc[0, k] = cs * hf
                sc[1, k] = cs * hm
                sc[4, k] = sn * hf
                sc[5, k] = -(sn * hm)
            else:
                sc[0, k] = -(sn * hf)
                sc[1, k] = -(sn * hm)
                sc[4, k] = cs * hf
                sc[5, k] = -(cs * hm)
        elif kind == COL_TIP_NEEDLE:
            if planes[k] == PLANE_Y:
                sc[0, k] = 1.0
                sc[1, k] = tip_m
            else:
                sc[4, k] = 1.0
                sc[5, k] = -tip_m
        elif kind == COL_BIAS_FY:
            sc[0, k] = 1.0
        elif kind == COL_BIAS_MX:
            sc[1, k] = 1.0
        elif kind == COL_BIAS_FX:
            sc[4, k] = 1.0
        else:  # COL_BIAS_MY
            sc[5, k] = 1.0


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _shape_row2(z_m, depth_m, cs, sn, length_m, ei_nm2, cols, want, out, zg):
    """Both planes: row with ``u_want(z) = out @ x`` (world plane ``want``).

    World-frame loads of the other plane are zero; a needle-frame tip load
    turned into the world by the roll (``F_W = R(theta) F_S``); the template
    a point load ``m / z_g`` at ``zg`` (:func:`_green`), nothing where ``zg = 0``.
    """
    kinds = cols[0]
    _shape_row(z_m, depth_m, length_m, ei_nm2, kinds, cols[1], out)
    planes = cols[2]
    g_tip = z_m * z_m * (3.0 * length_m - z_m) / 6.0 / ei_nm2
    for k in range(kinds.shape[0]):
        kind = kinds[k]
        if kind == COL_TEMPLATE:
            out[k] = _green(z_m, zg) / (ei_nm2 * zg) if (planes[k] == want and zg > 0.0) else 0.0
        elif kind == COL_TIP_NEEDLE:
            if want == PLANE_Y:
                out[k] = (cs if planes[k] == PLANE_Y else sn) * g_tip
            else:
                out[k] = (cs * g_tip) if planes[k] == PLANE_X else -(sn * g_tip)
        elif planes[k] != want:
            out[k] = 0.0


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _green(z_m, s_m):
    """``EI u(z)`` of a unit point load at ``s_m`` on the cantilever:
    ``z^2 (3 s - z) / 6`` for ``z <= s``, ``s^2 (3 z - s) / 6`` beyond (0 for ``s = 0``)."""
    if z_m <= s_m:
        return z_m * z_m * (3.0 * s_m - z_m) / 6.0
    return s_m * s_m * (3.0 * z_m - s_m) / 6.0


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _shape_row(z_m, depth_m, length_m, ei_nm2, kinds, powers, out):
    """Row with ``u(z) = out @ x`` (eq. 11, m); bias entries are zero."""
    b = depth_m
    s = z_m - (length_m - b)
    if s < 0.0:
        s = 0.0
    r = s / b if b > 0.0 else 0.0
    for k in range(kinds.shape[0]):
        kind = kinds[k]
        if kind == COL_POLY:
            i = powers[k]
            d1 = b / (i + 1)
            d2 = b * b / ((i + 1) * (i + 2))
            ri = 1.0
            for _ in range(i):
                ri *= r  # r**i by repeated products (model/ uses a power: equal to 1e-15)
            out[k] = (
                s**4 * ri / ((i + 1) * (i + 2) * (i + 3) * (i + 4))
                - d1 * z_m**3 / 6.0
                - (d2 - d1 * length_m) * z_m * z_m / 2.0
            ) / ei_nm2
        elif kind == COL_TIP:
            out[k] = z_m * z_m * (3.0 * length_m - z_m) / 6.0 / ei_nm2
        else:
            out[k] = 0.0


@njit(cache=True, error_model="numpy")
def ft_rows(depth_m, length_m, clamp_m, kinds, powers, h_fy, h_mx):
    """:func:`_ft_rows` from Python (tests); the kernels call ``_ft_rows``."""
    _ft_rows(depth_m, length_m, clamp_m, kinds, powers, h_fy, h_mx)


@njit(cache=True, error_model="numpy")
def shape_row(z_m, depth_m, length_m, ei_nm2, kinds, powers, out):
    """:func:`_shape_row` from Python (tests); the kernels call ``_shape_row``."""
    _shape_row(z_m, depth_m, length_m, ei_nm2, kinds, powers, out)


@njit(cache=True, error_model="numpy")
def fill_trig(sf):
    """``S_COS``, ``S_SIN`` from ``S_ROLL_RAD`` for every sample (libm's, as
    ``math.cos`` / ``math.sin`` online, so that both paths agree bit for bit)."""
    for k in range(sf.shape[0]):
        th = sf[k, S_ROLL_RAD]
        sf[k, S_COS] = np.cos(th)
        sf[k, S_SIN] = np.sin(th)


@njit(cache=True, error_model="numpy")
def ft_rows2(depth_m, roll_rad, length_m, clamp_m, cols, sc, zg=0.0):
    """:func:`_ft_rows2` from Python (tests); ``zg`` the template position (0: none)."""
    _ft_rows2(depth_m, np.cos(roll_rad), np.sin(roll_rad), length_m, clamp_m, cols[0], cols[1], cols[2], sc,
              zg)


@njit(cache=True, error_model="numpy")
def shape_row2(z_m, depth_m, roll_rad, length_m, ei_nm2, cols, want, out, zg=0.0):
    """:func:`_shape_row2` from Python (tests, the online shape); ``zg`` as :func:`ft_rows2`."""
    _shape_row2(z_m, depth_m, np.cos(roll_rad), np.sin(roll_rad), length_m, ei_nm2, cols, want, out, zg)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _quad(x, p, g):
    """``g x`` and ``g P gᵀ``."""
    n = x.shape[0]
    tip = 0.0
    var = 0.0
    for i in range(n):
        tip += g[i] * x[i]
        for j in range(n):
            var += g[i] * p[i, j] * g[j]
    return tip, var



@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _tips2(x, p, sc, depth_m, cs, sn, length_m, ei_nm2, cols, zg):
    """Both planes: ``(tip_y, var_y, tip_x, var_x)`` (``cs, sn``: cos, sin of the roll).

    The rows are scratch ``sc[3]``, ``sc[4]`` (equal to :func:`_shape_row2`
    at ``z = L``); both quadratic forms in one pass over ``P``.  (Skipping
    the rows' zeros through an index list was slower at n = 10.)
    """
    kinds, planes = cols[0], cols[2]
    g, gx = sc[3], sc[4]
    _shape_row(length_m, depth_m, length_m, ei_nm2, kinds, cols[1], g)
    g_tip = length_m * length_m * (3.0 * length_m - length_m) / 6.0 / ei_nm2
    n = x.shape[0]
    for k in range(n):
        if kinds[k] == COL_TEMPLATE:
            # R = m / z_g at z_g; then into its plane below
            g[k] = _green(length_m, zg) / (ei_nm2 * zg) if zg > 0.0 else 0.0
        if kinds[k] == COL_TIP_NEEDLE:
            if planes[k] == PLANE_Y:
                g[k] = cs * g_tip
                gx[k] = -(sn * g_tip)
            else:
                g[k] = sn * g_tip
                gx[k] = cs * g_tip
        elif planes[k] == PLANE_Y:
            gx[k] = 0.0
        else:
            gx[k] = g[k]
            g[k] = 0.0
    ty = 0.0
    tx = 0.0
    vy = 0.0
    vx = 0.0
    for i in range(n):
        ty += g[i] * x[i]
        tx += gx[i] * x[i]
        ay = 0.0
        ax = 0.0
        for j in range(n):
            pij = p[i, j]
            ay += pij * g[j]
            ax += pij * gx[j]
        vy += g[i] * ay
        vx += gx[i] * ax
    return ty, vy, tx, vx


#: Both planes: the channel rows (Fy, Mx, Fx, My) are scratch rows 0, 1, 4, 5,
#: ``P h`` per channel rows 6-9 (Work.scratch has 12 rows, at least 4 columns).


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_nis2(x, p, sc, sf, k):
    """Both planes: the four channels' NIS against the prediction (the gate);
    leaves ``P h_m`` in ``sc[6 + m]`` for :func:`_ft_update2`.  One pass over ``P``.

    Written out for the four channels on 1-D row views: indexing the scratch
    rows by a computed row number cost ~2x in the inner loops.
    """
    n = x.shape[0]
    h0, h1, h2, h3 = sc[0], sc[1], sc[4], sc[5]
    u0, u1, u2, u3 = sc[6], sc[7], sc[8], sc[9]
    for i in range(n):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        a3 = 0.0
        for j in range(n):
            pij = p[i, j]
            a0 += pij * h0[j]
            a1 += pij * h1[j]
            a2 += pij * h2[j]
            a3 += pij * h3[j]
        u0[i] = a0
        u1[i] = a1
        u2[i] = a2
        u3[i] = a3
    e0 = sf[k, S_FY_N]
    e1 = sf[k, S_MX_NM]
    e2 = sf[k, S_FX_N]
    e3 = sf[k, S_MY_NM]
    s0 = sf[k, S_R_FY]
    s1 = sf[k, S_R_MX]
    s2 = sf[k, S_R_FX]
    s3 = sf[k, S_R_MY]
    for i in range(n):
        xi = x[i]
        e0 -= h0[i] * xi
        e1 -= h1[i] * xi
        e2 -= h2[i] * xi
        e3 -= h3[i] * xi
        s0 += h0[i] * u0[i]
        s1 += h1[i] * u1[i]
        s2 += h2[i] * u2[i]
        s3 += h3[i] * u3[i]
    # the larger decides (as the planar gate: a NaN first channel stays NaN)
    nis = e0 * e0 / s0
    for nis_m in (e1 * e1 / s1, e2 * e2 / s2, e3 * e3 / s3):
        if nis_m > nis:
            nis = nis_m
    return nis


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_update2(x, p, sc, sf, k):
    """Both planes: the four scalar updates Fy, Mx, Fx, My in sequence (the exact
    joint update of independent channels), from the ``P h_m`` of :func:`_ft_nis2`.

    With ``P_{m+1} = P_m - a_m a_mᵀ / s_m``, ``a_m = P_m h_m`` is ``P h_m``
    corrected by the earlier updates (``O(n)`` each), and ``P`` is updated
    once at the end: two passes over ``P`` per sample instead of twelve.
    """
    n = x.shape[0]
    h0, h1, h2, h3 = sc[0], sc[1], sc[4], sc[5]
    a0, a1, a2, a3 = sc[6], sc[7], sc[8], sc[9]
    # channel 0 (Fy): a0 = P h0 as it is
    e = sf[k, S_FY_N]
    s0 = sf[k, S_R_FY]
    d01 = 0.0
    d02 = 0.0
    d03 = 0.0
    for i in range(n):
        e -= h0[i] * x[i]
        s0 += h0[i] * a0[i]
        d01 += a0[i] * h1[i]
        d02 += a0[i] * h2[i]
        d03 += a0[i] * h3[i]
    g = e / s0
    f1 = d01 / s0
    f2 = d02 / s0
    f3 = d03 / s0
    # channel 1 (Mx): a1 -= a0 (a0 . h1) / s0; each x[i] is updated before it is read
    e = sf[k, S_MX_NM]
    s1 = sf[k, S_R_MX]
    for i in range(n):
        x[i] += a0[i] * g
        a1[i] -= a0[i] * f1
        e -= h1[i] * x[i]
        s1 += h1[i] * a1[i]
    g = e / s1
    d12 = 0.0
    d13 = 0.0
    for i in range(n):
        d12 += a1[i] * h2[i]
        d13 += a1[i] * h3[i]
    f2b = d12 / s1
    f3b = d13 / s1
    # channel 2 (Fx)
    e = sf[k, S_FX_N]
    s2 = sf[k, S_R_FX]
    for i in range(n):
        x[i] += a1[i] * g
        a2[i] -= a0[i] * f2
        a2[i] -= a1[i] * f2b
        e -= h2[i] * x[i]
        s2 += h2[i] * a2[i]
    g = e / s2
    d23 = 0.0
    for i in range(n):
        d23 += a2[i] * h3[i]
    f3c = d23 / s2
    # channel 3 (My)
    e = sf[k, S_MY_NM]
    s3 = sf[k, S_R_MY]
    for i in range(n):
        x[i] += a2[i] * g
        a3[i] -= a0[i] * f3
        a3[i] -= a1[i] * f3b
        a3[i] -= a2[i] * f3c
        e -= h3[i] * x[i]
        s3 += h3[i] * a3[i]
    g = e / s3
    for i in range(n):
        x[i] += a3[i] * g
    i0 = 1.0 / s0
    i1 = 1.0 / s1
    i2 = 1.0 / s2
    i3 = 1.0 / s3
    for i in range(n):
        b0 = a0[i] * i0
        b1 = a1[i] * i1
        b2 = a2[i] * i2
        b3 = a3[i] * i3
        # the upper triangle, mirrored: P stays exactly symmetric
        for j in range(i, n):
            v = p[i, j] - (((b0 * a0[j] + b1 * a1[j]) + b2 * a2[j]) + b3 * a3[j])
            p[i, j] = v
            p[j, i] = v


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def tip_readout(x, p, g, depth_m, length_m, ei_nm2, kinds, powers):
    """Tip deflection ``g x`` (m) and its variance ``g P gᵀ`` at ``depth_m``
    (``g`` is scratch: it receives the tip row)."""
    _shape_row(length_m, depth_m, length_m, ei_nm2, kinds, powers, g)
    return _quad(x, p, g)


# -- the update ---------------------------------------------------------------------


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def scalar_update(x, p, h, z, r, gate, ph):
    """Kalman update with one scalar measurement ``z = h @ x + v``, ``v ~ N(0, r)``.

    Returns the normalised innovation squared; the update is skipped (state
    untouched) when ``gate > 0`` and it exceeds ``gate``.  ``ph`` is scratch.
    """
    n = x.shape[0]
    innov = z
    for i in range(n):
        innov -= h[i] * x[i]
        acc = 0.0
        for j in range(n):
            acc += p[i, j] * h[j]
        ph[i] = acc
    s = r
    for i in range(n):
        s += h[i] * ph[i]
    nis = innov * innov / s
    if gate > 0.0 and nis > gate:
        return nis
    inv_s = 1.0 / s
    gain = innov * inv_s
    for i in range(n):
        x[i] += ph[i] * gain
    for i in range(n):
        phi = ph[i]
        for j in range(n):
            # (ph_i ph_j) / s: the product commutes bitwise, so P stays symmetric
            p[i, j] -= (phi * ph[j]) * inv_s
    return nis


@njit(cache=True, error_model="numpy")
def readout(c, w, depth_m):
    """Tip deflection (m) and its variance of the current state at ``depth_m``."""
    return tip_readout(w.x, w.p, w.scratch[3], depth_m, c.length_m, c.ei_nm2, c.cols[0], c.cols[1])


@njit(cache=True, error_model="numpy")
def readout2(c, w, depth_m, roll_rad):
    """Both planes: ``(tip_y, var_y, tip_x, var_x)`` of the current state."""
    return _tips2(w.x, w.p, w.scratch, depth_m, np.cos(roll_rad), np.sin(roll_rad), c.length_m, c.ei_nm2,
                  c.cols, _zg(c.length_m, depth_m, c.template_gap_m))


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _store(k, x, p, tip, var, out_x, out_tip, out_p, store_p):
    """Outputs of sample k: mean, tip and its variance, posterior if ``store_p``."""
    n = x.shape[0]
    for i in range(n):
        out_x[k, i] = x[i]
    if store_p:
        for i in range(n):
            for j in range(n):
                out_p[k, i, j] = p[i, j]
    out_tip[k, 0] = tip
    out_tip[k, 1] = var


# -- force/torque protections --------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def innovation_nis(x, p, h, z, r):
    """Normalised innovation squared of ``z = h @ x + v``, ``v ~ N(0, r)``, without updating."""
    n = x.shape[0]
    innov = z
    s = r
    for i in range(n):
        innov -= h[i] * x[i]
        acc = 0.0
        for j in range(n):
            acc += p[i, j] * h[j]
        s += h[i] * acc
    return innov * innov / s


# out of line: only reached when a sample's NIS nears the gate (rare)
@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _gate_open(sf, flags, k, max_run_s, beyond):
    """Whether sample k is used through an open F/T gate (a persistent change).

    A glitch is short; an innovation that stays beyond the gate for longer
    than ``max_run_s`` is a real change of the loads (or a model error) that
    a gate must not lock out forever.  The gate opens when every valid sample
    of the last ``max_run_s`` was rejected, and stays open (samples used)
    while the NIS stays above ``GATE_CLOSE_FRACTION`` of the gate, so that the
    filter is not shut out again while it converges to the new load.
    ``beyond``: sample k's NIS exceeds the gate itself.  The walk back stops
    at the window's edge: it costs at most the samples of ``max_run_s``, and
    runs only for a sample above the closing level.
    """
    t_k = sf[k, S_TIME_S]
    j = k - 1
    while j >= 0 and t_k - sf[j, S_TIME_S] <= max_run_s:
        if flags[j, F_VALID]:
            if flags[j, F_GATE_OPEN]:
                return True
            if not beyond or not flags[j, F_REJECTED]:
                return False  # closed, and an accepted sample inside the window
        j -= 1
    # the edge of the window: open if a rejected run reaches beyond it
    return beyond and j >= 0 and flags[j, F_VALID] and flags[j, F_REJECTED]


@njit(cache=True, inline="always", error_model="numpy")
def _restart_if_not_finite(x, p, x0, p0):
    """Restart from the prior (True) when the state stopped being finite.

    Finite inputs can still overflow (a time gap of 1e300 s makes the
    covariance infinite, then NaN); a non-finite state would stay so forever.
    One sum catches every entry: a NaN or an infinity makes it non-finite.
    """
    n = x.shape[0]
    acc = 0.0
    for i in range(n):
        acc += x[i]
        for j in range(n):
            acc += p[i, j]
    if np.isfinite(acc):
        return False
    for i in range(n):
        x[i] = x0[i]
        for j in range(n):
            p[i, j] = p0[i, j]
    return True


# -- force/torque steps and detection slots -------------------------------------------


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _steps(c, s, d, w, o, k0, k1, out_from, two):
    """Force/torque samples k0..k1-1: predict, update, store the pre-detection
    state; then per sample the detections attached to it, the outputs (mean,
    tip and its variance; from sample ``out_from`` on) and, with
    ``o.store_p``, the posterior for smoothing.

    No flag arguments on purpose: numba types a constant ``True`` / ``0`` at a
    call site as a literal and compiles one specialisation per literal
    combination (seven of this function before).  The one exception is
    ``two``, passed down unchanged from the entry point: ``None`` for the
    planar filter, ``True`` for two planes.  On ``None`` numba prunes every
    ``two is not None`` branch before typing, so a planar (format 1.0) run
    never compiles the two-plane kernels (about a third of a cold start).  Applying the slots is
    always right (only attached detections are applied, and none is attached
    to a step before it is processed); a replay passes ``out_from = k1``.

    The arrays are taken out of their groups once, before the loop, and the
    per-sample pieces are inlined: a call or a slice per sample costs
    reference-count updates comparable to the Kalman step itself.
    """
    x, p, pre_x, pre_p = w.x, w.p, w.pre_x, w.pre_p
    ring = pre_x.shape[0]
    h_fy, h_mx, ph, row = w.scratch[0], w.scratch[1], w.scratch[2], w.scratch[3]
    length, clamp, ei = c.length_m, c.clamp_m, c.ei_nm2
    kinds, powers, qd = c.cols[0], c.cols[1], c.qdiag
    sf, flags = s.f, s.flags
    out_x, out_tip, out_p, store_p = o.x, o.tip, o.p, o.store_p
    slots, cnt = d.slots, d.count
    gate, max_run, x0, p0 = c.ft_gate_chi2, c.ft_gate_max_run_s, c.x0, c.p0
    n = x.shape[0]
    sc = w.scratch
    for k in range(k0, k1):
        # this step's verdicts: outputs, rewritten when a replay redoes the step
        flags[k, F_REJECTED] = False
        flags[k, F_GATE_OPEN] = False
        flags[k, F_RESET] = False
        sf[k, S_FT_NIS] = np.nan
        if flags[k, F_VALID]:
            dsp = sf[k, S_DSPAN_M]
            tsp = sf[k, S_TSPAN_S]
            if two is not None:
                rsp = sf[k, S_RSPAN_RAD]
                for i in range(n):
                    p[i, i] += qd[0, i] * dsp + qd[1, i] * tsp + qd[2, i] * rsp
            else:
                for i in range(n):
                    p[i, i] += qd[0, i] * dsp + qd[1, i] * tsp
            if flags[k, F_UPDATE]:
                if two is not None:
                    _ft_rows2(sf[k, S_DEPTH_M], sf[k, S_COS], sf[k, S_SIN], length, clamp, kinds, powers,
                              c.cols[2], sc, _zg(length, sf[k, S_DEPTH_M], c.template_gap_m))
                else:
                    _ft_rows(sf[k, S_DEPTH_M], length, clamp, kinds, powers, h_fy, h_mx)
                # the gate: each channel's NIS against the prediction (both before
                # either update, so that one glitching channel cannot move the
                # state that judges the other); the larger decides
                # (two planes: the four sensor channels, _ft_nis2 / _ft_update2)
                if two is not None:
                    nis = _ft_nis2(x, p, sc, sf, k)
                else:
                    nis = _ft_nis1(x, p, h_fy, h_mx, sf, k)
                sf[k, S_FT_NIS] = nis
                use = True
                if gate > 0.0 and nis > gate * GATE_CLOSE_FRACTION:
                    beyond = nis > gate
                    opened = _gate_open(sf, flags, k, max_run, beyond)
                    flags[k, F_GATE_OPEN] = opened
                    use = opened or not beyond
                    flags[k, F_REJECTED] = not use
                if use:
                    if two is not None:
                        _ft_update2(x, p, sc, sf, k)
                    else:
                        _ft_update1(x, p, h_fy, h_mx, sf, k, ph)
                    if cnt[CNT_FIRST_UPDATE] < 0:
                        cnt[CNT_FIRST_UPDATE] = k
                        if cnt[CNT_HELD] > 0:
                            _release_held(c, s, d, k)
                if two is not None and c.template_gap_m >= 0.0:
                    _template_rows(c, x, p, sc, sf, k)
            if _restart_if_not_finite(x, p, x0, p0):
                flags[k, F_RESET] = True
                flags[k, F_REJECTED] = False
                flags[k, F_GATE_OPEN] = False
        kr = k % ring
        for i in range(n):
            pre_x[kr, i] = x[i]
            for j in range(n):
                pre_p[kr, i, j] = p[i, j]
        if slots[k + 1, 1] > slots[k + 1, 0]:  # most steps have no detection: skip the call
            _snap_slot(d, w, k + 1)
            _apply_slot(c, d, w, k + 1, two)
        if k >= out_from:
            if two is not None:
                _store2(c, k, x, p, sc, sf[k], o)
            else:
                tip, var = tip_readout(x, p, row, sf[k, S_DEPTH_M], length, ei, kinds, powers)
                _store(k, x, p, tip, var, out_x, out_tip, out_p, store_p)
        elif store_p:
            # a replayed step of the smoother: its posterior now has the late detections
            for i in range(n):
                out_x[k, i] = x[i]
                for j in range(n):
                    out_p[k, i, j] = p[i, j]


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_nis1(x, p, h_fy, h_mx, sf, k):
    """One plane: the larger of the Fy and Mx NIS against the prediction (the gate;
    a NaN first channel stays NaN).  One call site of the inlined ``innovation_nis``
    in a loop over the two channels: each inlined copy costs cold compile time (the
    columns are adjacent: ``S_MX_NM = S_FY_N + 1``, ``S_R_MX = S_R_FY + 1``)."""
    nis = 0.0
    for m in range(2):
        h = h_fy if m == 0 else h_mx
        nis_m = innovation_nis(x, p, h, sf[k, S_FY_N + m], sf[k, S_R_FY + m])
        if nis_m > nis or m == 0:
            nis = nis_m
    return nis


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _ft_update1(x, p, h_fy, h_mx, sf, k, ph):
    """One plane: the Fy then the Mx scalar update (the exact joint update of independent channels)."""
    for m in range(2):
        h = h_fy if m == 0 else h_mx
        scalar_update(x, p, h, sf[k, S_FY_N + m], sf[k, S_R_FY + m], 0.0, ph)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _template_rows(c, x, p, sc, sf, k):
    """The grid template's own measurements of sample k (two planes), while it acts.

    Sensed (``S_R_TPL > 0`` and a finite reading): ``R_meas = m / z_g + v``
    per plane, ``v ~ N(0, S_R_TPL)``.  Unsensed (``S_R_HOLE > 0``): the needle
    passes through the hole, ``0 = u(z_g) + v`` per plane (the shape row at
    ``z_g``, ``v ~ N(0, S_R_HOLE)``: the clearance).  Not gated: the template
    is part of the setup, not a glitching channel.
    """
    b = sf[k, S_DEPTH_M]
    zg = _zg(c.length_m, b, c.template_gap_m)
    if zg <= 0.0:
        return
    kinds, planes = c.cols[0], c.cols[2]
    row, ph = sc[3], sc[2]
    n = x.shape[0]
    r_tpl = sf[k, S_R_TPL]
    r_hole = sf[k, S_R_HOLE]
    for want in (PLANE_Y, PLANE_X):
        if r_tpl > 0.0:
            val = sf[k, S_TPL_Y_N] if want == PLANE_Y else sf[k, S_TPL_X_N]
            if np.isfinite(val):
                for i in range(n):
                    row[i] = 1.0 / zg if (kinds[i] == COL_TEMPLATE and planes[i] == want) else 0.0
                scalar_update(x, p, row, val, r_tpl, 0.0, ph)
        if r_hole > 0.0:
            _shape_row2(zg, b, sf[k, S_COS], sf[k, S_SIN], c.length_m, c.ei_nm2, c.cols, want, row, zg)
            scalar_update(x, p, row, 0.0, r_hole, 0.0, ph)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _store2(c, k, x, p, sc, sfk, o):
    """Both planes: outputs of sample k (tips and variances of y and x); ``sfk`` its sample row."""
    ty, vy, tx, vx = _tips2(x, p, sc, sfk[S_DEPTH_M], sfk[S_COS], sfk[S_SIN], c.length_m, c.ei_nm2, c.cols,
                            _zg(c.length_m, sfk[S_DEPTH_M], c.template_gap_m))
    _store(k, x, p, ty, vy, o.x, o.tip, o.p, o.store_p)
    o.tip[k, 2] = tx
    o.tip[k, 3] = vx


@njit(cache=True, inline="always", error_model="numpy")
def _output(c, s, w, o, k, two):
    """Outputs of sample k from the current state (after its detections)."""
    x, p = w.x, w.p
    if two is not None:
        _store2(c, k, x, p, w.scratch, s.f[k], o)
        return
    tip, var = tip_readout(x, p, w.scratch[3], s.f[k, S_DEPTH_M], c.length_m, c.ei_nm2,
                           c.cols[0], c.cols[1])
    _store(k, x, p, tip, var, o.x, o.tip, o.p, o.store_p)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _snap_slot(d, w, slot):
    """Batch: copy step ``slot - 1``'s stored pre-detection state into the snapshot
    columns (``D_PRE``...) of its attached detections, for the variance scale and the
    detection predictions after the run (the ring ``Work.pre_*`` forgets old steps).
    The last copy is of the step's final state: every (re)write of the step's
    pre-state while a detection is attached to it, and every attachment, copies.
    Online (``Dets.f`` without the columns) a no-op."""
    df, di = d.f, d.i
    n = w.x.shape[0]
    if df.shape[1] < D_PRE + n + n * n:
        return
    kr = (slot - 1) % w.pre_x.shape[0]
    for j in range(d.slots[slot, 0], d.slots[slot, 1]):
        if di[j, I_STATE] == DET_ATTACHED and di[j, I_SLOT] == slot:
            for i in range(n):
                df[j, D_PRE + i] = w.pre_x[kr, i]
                for m in range(n):
                    df[j, D_PRE + n + i * n + m] = w.pre_p[kr, i, m]


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _apply_slot(c, d, w, slot, two):
    """The detections attached to step ``slot - 1`` (acquired in its interval)."""
    df, di = d.f, d.i
    x, p, row, ph = w.x, w.p, w.scratch[3], w.scratch[2]
    kinds, powers = c.cols[0], c.cols[1]
    for j in range(d.slots[slot, 0], d.slots[slot, 1]):
        if di[j, I_STATE] == DET_ATTACHED and di[j, I_SLOT] == slot:
            if two is not None:
                _apply_det2(c, df, j, w)
                continue
            _shape_row(df[j, D_Z_M], df[j, D_DEPTH_M], c.length_m, c.ei_nm2, kinds, powers, row)
            df[j, D_NIS] = scalar_update(x, p, row, df[j, D_Y_M], df[j, D_R_M2], c.gate_chi2, ph)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _apply_det2(c, df, j, w):
    """Both planes: detection j updates y and, with a finite x, x too.

    One detection, one verdict: both NIS against the prediction (before
    either update); the larger is the detection's NIS and decides the gate.
    The two coordinates' errors are taken as independent, same variance.
    """
    x, p, sc = w.x, w.p, w.scratch
    row, ph, row_x = sc[3], sc[2], sc[4]
    th = df[j, D_ROLL_RAD]
    cs, sn = np.cos(th), np.sin(th)
    z, b, r = df[j, D_Z_M], df[j, D_DEPTH_M], df[j, D_R_M2]
    zg = _zg(c.length_m, b, c.template_gap_m)
    _shape_row2(z, b, cs, sn, c.length_m, c.ei_nm2, c.cols, PLANE_Y, row, zg)
    ux = df[j, D_X_M]
    if not np.isfinite(ux):
        df[j, D_NIS] = scalar_update(x, p, row, df[j, D_Y_M], r, c.gate_chi2, ph)
        return
    _shape_row2(z, b, cs, sn, c.length_m, c.ei_nm2, c.cols, PLANE_X, row_x, zg)
    nis = max(innovation_nis(x, p, row, df[j, D_Y_M], r), innovation_nis(x, p, row_x, ux, r))
    df[j, D_NIS] = nis
    if c.gate_chi2 > 0.0 and nis > c.gate_chi2:
        return
    scalar_update(x, p, row, df[j, D_Y_M], r, 0.0, ph)
    scalar_update(x, p, row_x, ux, r, 0.0, ph)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _attach(s, d, j, step, n_known):
    """Attach detection j to ``step``: depth at acquisition by linear
    interpolation between samples ``step`` and ``step + 1`` (if known).

    A detection acquired before the first accepted F/T update is applied
    right after it (its depth stays that of its acquisition); before that
    update it is held (``DET_HELD``).  Returns the step it was attached to,
    or ``STEP_HELD``.
    """
    t_acq = d.f[j, D_TIME_S]
    sf = s.f
    # the roll at acquisition (two planes; 0 in a planar filter) is
    # interpolated like the depth
    if step < 0:
        depth = sf[0, S_DEPTH_M]
        roll = sf[0, S_ROLL_RAD]
    elif step + 1 < n_known and t_acq > sf[step, S_TIME_S]:
        t0 = sf[step, S_TIME_S]
        b0 = sf[step, S_DEPTH_M]
        wgt = (t_acq - t0) / (sf[step + 1, S_TIME_S] - t0)
        depth = b0 + (sf[step + 1, S_DEPTH_M] - b0) * wgt
        r0 = sf[step, S_ROLL_RAD]
        roll = r0 + (sf[step + 1, S_ROLL_RAD] - r0) * wgt
    else:
        depth = sf[step, S_DEPTH_M]
        roll = sf[step, S_ROLL_RAD]
    d.f[j, D_DEPTH_M] = depth
    d.f[j, D_ROLL_RAD] = roll
    first = d.count[CNT_FIRST_UPDATE]
    if first < 0:
        # no F/T data yet: held until the first accepted F/T update
        d.i[j, I_STATE] = DET_HELD
        d.i[j, I_SLOT] = SLOT_UNKNOWN
        d.count[CNT_HELD] += 1
        return np.int64(STEP_HELD)
    if step < first:
        step = first  # acquired before any F/T data: applied after the first update
    _slot_in(d, j, step + 1)
    return step


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _slot_in(d, j, slot):
    """Attach detection j to ``slot`` (applied after step ``slot - 1``)."""
    d.i[j, I_STATE] = DET_ATTACHED
    d.i[j, I_SLOT] = slot
    # keep the slot's range covering j (a no-op in batch, where slots are laid out up front)
    sl = d.slots
    if sl[slot, 1] <= sl[slot, 0]:
        sl[slot, 0] = j
        sl[slot, 1] = j + 1
    else:
        if j < sl[slot, 0]:
            sl[slot, 0] = j
        if j + 1 > sl[slot, 1]:
            sl[slot, 1] = j + 1


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _release_held(c, s, d, k):
    """The first accepted F/T update was step k: attach the held detections to it.

    Those acquired more than ``history_s`` before it are dropped, as a late
    arrival would be.  Runs once per trial (held rows are scanned once).
    """
    di, df = d.i, d.f
    t_k = s.f[k, S_TIME_S]
    for j in range(df.shape[0]):
        if di[j, I_STATE] == DET_HELD:
            d.count[CNT_HELD] -= 1
            if t_k - df[j, D_TIME_S] > c.history_s:
                di[j, I_STATE] = DET_DROPPED
                di[j, I_SLOT] = k + 1  # leaves an online buffer with its step
            else:
                _slot_in(d, j, k + 1)


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _recompute(c, s, d, w, o, step, k, two):
    """Restart from the state before ``step``'s detections and redo steps up to k-1.

    With ``o.store_p`` (offline smoothing) the posteriors of the redone steps
    are rewritten, so that each step's posterior includes every detection
    acquired before the next sample.
    """
    x, p = w.x, w.p
    n = x.shape[0]
    sr = step % w.pre_x.shape[0]
    for i in range(n):
        x[i] = c.x0[i] if step < 0 else w.pre_x[sr, i]
        for j in range(n):
            p[i, j] = c.p0[i, j] if step < 0 else w.pre_p[sr, i, j]
    if step >= 0:
        _snap_slot(d, w, step + 1)
    _apply_slot(c, d, w, step + 1, two)
    if o.store_p and step >= 0:
        for i in range(n):
            o.x[step, i] = x[i]
            for j in range(n):
                o.p[step, i, j] = p[i, j]
    _steps(c, s, d, w, o, step + 1, k, k, two)


# -- the late-detection logic (shared by batch and online) ---------------------------------


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _on_arrival(c, s, d, w, o, j, k, two):
    """Detection j arrives before sample k is processed (samples 0..k-1 known).

    Acquired after the newest sample: pending until the next one.  More than
    ``history_s`` late: dropped.  Otherwise attached to its step, then the
    filter rolls back to that step and replays the samples since.  Returns
    the new state of j.
    """
    sf = s.f
    t_acq = d.f[j, D_TIME_S]
    if k == 0 or t_acq > sf[k - 1, S_TIME_S]:
        d.i[j, I_STATE] = DET_PENDING
        d.count[CNT_PENDING] += 1
        return DET_PENDING
    if sf[k - 1, S_TIME_S] - t_acq > c.history_s:
        d.i[j, I_STATE] = DET_DROPPED
        return DET_DROPPED
    # the step whose interval [t_s, t_s+1) holds the acquisition time
    lo, hi = np.int64(0), k
    while lo < hi:
        mid = (lo + hi) // 2
        if sf[mid, S_TIME_S] <= t_acq:
            lo = mid + 1
        else:
            hi = mid
    step = lo - 1
    if step < 0 and d.count[CNT_TRIMMED] > 0:
        # before the oldest kept sample of an online buffer: nothing to replay from
        d.i[j, I_STATE] = DET_DROPPED
        return DET_DROPPED
    step = _attach(s, d, j, step, k)
    if step == STEP_HELD:
        return DET_HELD
    _recompute(c, s, d, w, o, step, k, two)
    return DET_ATTACHED


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _on_sample(c, s, d, w, o, k, two):
    """Process sample k (its arrays already written) with the pending detections."""
    n_det = d.f.shape[0]
    t_k = s.f[k, S_TIME_S]
    di, df = d.i, d.f
    # Every pending detection was acquired after sample k-1 (that is why it
    # waits), and the rows are sorted by acquisition time: only rows from the
    # first one after t_{k-1} up to t_k can attach now.  A binary search finds
    # them, so far-future pending rows cost nothing per sample.
    lo = np.int64(0)
    if d.count[CNT_PENDING] > 0 and k > 0:
        t_prev = s.f[k - 1, S_TIME_S]
        hi = np.int64(n_det)
        while lo < hi:
            mid = (lo + hi) // 2
            if df[mid, D_TIME_S] <= t_prev:
                lo = mid + 1
            else:
                hi = mid
    if d.count[CNT_PENDING] > 0:
        # pending detections acquired before this sample belong to step k-1;
        # their depth interpolates towards sample k, which is known now
        touched = False
        j = lo
        while j < n_det and df[j, D_TIME_S] < t_k:
            if di[j, I_STATE] == DET_PENDING:
                d.count[CNT_PENDING] -= 1
                if _attach(s, d, j, k - 1, k + 1) != STEP_HELD:
                    touched = True
            j += 1
        if touched:
            _recompute(c, s, d, w, o, k - 1, k, two)
    _steps(c, s, d, w, o, k, k + 1, k + 1, two)
    if d.count[CNT_PENDING] > 0:
        # pending detections acquired exactly at this sample belong to step k
        touched = False
        j = lo
        while j < n_det and df[j, D_TIME_S] <= t_k:
            if di[j, I_STATE] == DET_PENDING and df[j, D_TIME_S] == t_k:
                d.count[CNT_PENDING] -= 1
                if _attach(s, d, j, k, k + 1) != STEP_HELD:
                    touched = True
            j += 1
        if touched:
            # back to step k's pre-detection state, then its whole slot once: _steps
            # has applied the detections attached to it before (those released at the
            # first F/T update); applying the slot again on top applied those twice
            _recompute(c, s, d, w, o, k, k + 1, two)
    _output(c, s, w, o, k, two)


# The entry points of the online estimator: thin wrappers, so that the batch
# replay (run_trial) compiles the two event kernels without a CPython wrapper
# each (~0.4 s of a cold start apiece that a batch evaluate never calls).
@njit(cache=True, error_model="numpy")
def on_arrival(c, s, d, w, o, j, k, two):
    """:func:`_on_arrival` from Python (the online estimator); ``two``: :func:`two_flag`."""
    return _on_arrival(c, s, d, w, o, j, k, two)


@njit(cache=True, error_model="numpy")
def on_sample(c, s, d, w, o, k, two):
    """:func:`_on_sample` from Python (the online estimator); ``two``: :func:`two_flag`."""
    _on_sample(c, s, d, w, o, k, two)


@njit(cache=True, error_model="numpy")
def run_trial(c, s, d, w, o, two):
    """Causal replay of a whole trial, event for event what
    :class:`~needlefuse.fusion.OnlineEstimator` does (the same two event kernels).

    Detection ``d.i[a, I_BY_AVAIL]`` is the a-th to become available, at
    sample index ``I_AVAIL_STEP``: it arrives just before that sample is processed.
    """
    n_samples = s.f.shape[0]
    n_det = d.f.shape[0]
    di = d.i
    # np.int64, not 0: a literal 0 would compile literal specialisations of the callees
    a_ptr = np.int64(0)
    k = np.int64(0)
    while True:
        while a_ptr < n_det and di[di[a_ptr, I_BY_AVAIL], I_AVAIL_STEP] <= k:
            _on_arrival(c, s, d, w, o, di[a_ptr, I_BY_AVAIL], k, two)
            a_ptr += 1
        if k == n_samples:
            break
        if d.count[CNT_PENDING] == 0:
            # the common case: the samples up to the next arrival in one tight
            # loop -- with nothing pending, on_sample reduces to exactly this
            stop = n_samples
            if a_ptr < n_det:
                stop = min(stop, di[di[a_ptr, I_BY_AVAIL], I_AVAIL_STEP])
            _steps(c, s, d, w, o, k, stop, k, two)
            k = stop
            continue
        _on_sample(c, s, d, w, o, k, two)
        k += 1


def rts_identity(xs: np.ndarray, ps: np.ndarray, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother for ``F = I``: ``xs, ps`` are the filtered
    (posterior) states, ``qs[k]`` the diagonal process noise added going into step k.

    The gains ``C_k = P_k (P_{k+1}^-)^{-1}`` depend on the filtered
    covariances only, so they are one batched LAPACK solve in numpy; the
    backward recursion is a loop kernel.  (``np.linalg`` and ``@`` inside numba
    cost ~10 s of compilation on a cold start.)
    """
    n = xs.shape[1]
    pp = ps[:-1].copy()
    idx = np.arange(n)
    pp[:, idx, idx] += qs[1:]
    # C = P_k (P_{k+1}^-)^-1 = (P^-^-1 P_k)^T, both symmetric
    cs = np.ascontiguousarray(np.linalg.solve(pp, ps[:-1]).transpose(0, 2, 1))
    sx = xs.copy()
    sp = ps.copy()
    _rts_backward(xs, ps, pp, cs, sx, sp)
    return sx, sp


#: Steps per block of :func:`rts_identity_inplace` (a few MiB of gains at most).
RTS_BLOCK = 4096


def rts_identity_inplace(xs: np.ndarray, ps: np.ndarray, qs, block: int = RTS_BLOCK) -> None:
    """:func:`rts_identity` with bounded memory: ``xs``, ``ps`` are overwritten with the
    smoothed states, block by block from the end (gains of one block at a time, not
    ``N x n x n`` of each of ``P^-``, ``C``, the smoothed ``P`` and the solve's temporaries).
    ``qs``: the ``(N, n)`` process noise, or a function ``qs(lo, hi)`` giving its rows
    ``lo:hi`` (so that not even ``N x n`` of it need exist at once).
    The same operations on the same numbers in the same order: bitwise equal to
    :func:`rts_identity` (each block's batched solve factors the same matrices).
    """
    q_rows = qs if callable(qs) else (lambda lo, hi: qs[lo:hi])
    n_s, n = xs.shape
    idx = np.arange(n)
    z = n_s - 1  # steps k < z are still filtered; xs[z], ps[z] are smoothed (the last: both)
    while z > 0:
        a = max(z - block, 0)
        pp = ps[a:z].copy()
        pp[:, idx, idx] += q_rows(a + 1, z + 1)
        cs = np.ascontiguousarray(np.linalg.solve(pp, ps[a:z]).transpose(0, 2, 1))
        sx = xs[a : z + 1].copy()
        sp = ps[a : z + 1].copy()
        _rts_backward(xs[a : z + 1], ps[a : z + 1], pp, cs, sx, sp)
        xs[a:z] = sx[:-1]
        ps[a:z] = sp[:-1]
        z = a


@njit(cache=True, error_model="numpy")
def _rts_backward(xs, ps, pp, cs, sx, sp):
    """sx[k] = xs[k] + C_k (sx[k+1] - xs[k]); sp[k] = P_k + C_k (sp[k+1] - P^-_{k+1}) C_kᵀ."""
    n_samples, n = xs.shape
    dp = np.empty((n, n))
    cd = np.empty((n, n))
    for k in range(n_samples - 2, -1, -1):
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += cs[k, i, j] * (sx[k + 1, j] - xs[k, j])
            sx[k, i] = xs[k, i] + acc
            for j in range(n):
                dp[i, j] = sp[k + 1, i, j] - pp[k, i, j]
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += cs[k, i, m] * dp[m, j]
                cd[i, j] = acc
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += cd[i, m] * cs[k, j, m]
                sp[k, i, j] = ps[k, i, j] + acc
