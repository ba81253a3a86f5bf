"""The honest 1-sigma of a reduced filter: its error covariance under a fuller world model.

The ``kf`` variant estimates only the two load directions that force/torque
determine (the load model of the paper's Model 3).  Its own covariance says
how well those two parameters are pinned by the sensor noise, not how wrong
the tip deflection is: the real error is dominated by what the two-parameter
model cannot see from the base (a tip load from the bevel, a sensor bias that
drifts after taring).  Reporting that covariance made ``kf`` cover 5-25 % of
the reference samples instead of ~68 %.

So ``kf`` reports the covariance of its *actual* error under the fuller world
model that ``kf-us`` uses (loads, tip load, Fy/Mx biases, with the same
priors and random walks): the classical sensitivity analysis of a suboptimal
linear filter (Gelb, *Applied Optimal Estimation*, 1974, section 7.2).  The
joint covariance ``C`` of ``[x_world, x_hat]`` is propagated along with the
filter: a prediction adds the world's process noise to the world block; a
scalar measurement ``z = h_w x_world + v`` updated with the filter's gain
``K`` (row ``h_f``) maps ``x_hat -> x_hat + K (z - h_f x_hat)``, i.e.
``C -> A C A^T + r u u^T`` with ``A = I + u w^T``, ``u = [0; K]``,
``w = [h_w; -h_f]``.  The tip error is ``e = g_w x_world - g_f x_hat``, its
variance ``c C c^T`` with ``c = [g_w; -g_f]``.  The mean is untouched, so the
estimate (and its MAE) is exactly the reduced filter's.

Everything here is linear and needs no data beyond the samples' depths, time
steps and noise variances, which is why it runs as its own small loop.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from . import _kernels as K

__all__ = ["ErrorModel", "ErrorState", "error_steps", "shape_error_variance"]


class ErrorModel(NamedTuple):
    length_m: float
    ei_nm2: float
    clamp_m: float
    cols: np.ndarray  # (2, nw + nf) int64: the world's columns, then the filter's (kind, power)
    qdiag_f: np.ndarray  # (2, nf): the filter's process noise per metre, per second
    qdiag_w: np.ndarray  # (2, nw): the world's
    p0_f: np.ndarray  # (nf, nf): the filter's prior covariance (restart)
    c0: np.ndarray  # (nw + nf, nw + nf): the joint covariance at the start (restart)
    planes: int  # 1 planar (y); 2 both planes: four sensor channels, roll, x tip error
    template_gap_m: float  # grid template (two planes): as K.Consts; < 0 none


class ErrorState(NamedTuple):
    p: np.ndarray  # (nf, nf): the filter's own covariance (recomputed: gains need it)
    c: np.ndarray  # (nw + nf, nw + nf): joint covariance of [x_world, x_hat]
    scratch: np.ndarray  # (8, nw + nf): Fy, Mx, tip row (world then filter), ph, Fx, My, cw


# One row call per kind over the world's and the filter's columns side by side
# (rows [h_w, h_f]): each inlined row kernel is compiled once here.  The joint
# update is not inlined: inlining it and four row calls tripled the cold
# compile time of this loop (~4.7 s) for ~20 ns a sample.
@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _joint_update(p, cm, hf, hw, r, nw, ph, cw):
    """One scalar measurement of noise variance ``r``: filter row ``hf``, world row ``hw``."""
    nf = p.shape[0]
    n = nw + nf
    s = r
    for i in range(nf):
        acc = 0.0
        for j in range(nf):
            acc += p[i, j] * hf[j]
        ph[i] = acc
        s += hf[i] * acc
    inv_s = 1.0 / s
    # cw = C w with w = [hw; -hf]; a = w^T C w + r
    for i in range(n):
        acc = 0.0
        for j in range(nw):
            acc += cm[i, j] * hw[j]
        for j in range(nf):
            acc -= cm[i, nw + j] * hf[j]
        cw[i] = acc
    a = r
    for j in range(nw):
        a += hw[j] * cw[j]
    for j in range(nf):
        a -= hf[j] * cw[nw + j]
    # C += u cw^T + cw u^T + a u u^T, u = [0; K], K = ph / s
    for i in range(nf):
        ki = ph[i] * inv_s
        for j in range(n):
            cm[nw + i, j] += ki * cw[j]
    for i in range(n):
        for j in range(nf):
            cm[i, nw + j] += cw[i] * (ph[j] * inv_s)
    for i in range(nf):
        ki = ph[i] * inv_s
        for j in range(nf):
            cm[nw + i, nw + j] += a * ki * (ph[j] * inv_s)
    # the filter's own update (as K.scalar_update, without the mean)
    for i in range(nf):
        phi = ph[i]
        for j in range(nf):
            p[i, j] -= (phi * ph[j]) * inv_s


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _tip_error_var(cm, g, nw):
    """``c C cᵀ`` with ``c = [g_w; -g_f]`` (``g`` holds the world's row, then the filter's)."""
    n = cm.shape[0]
    var = 0.0
    for i in range(n):
        gi = g[i] if i < nw else -g[i]
        acc = 0.0
        for j in range(n):
            acc += cm[i, j] * (g[j] if j < nw else -g[j])
        var += gi * acc
    return var


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _template_joint(e, p, cm, sc, sf, k, nw):
    """The template rows of sample k (``K._template_rows``) on the joint covariance:
    the same measurement of the world's and the filter's template states."""
    b = sf[k, K.S_DEPTH_M]
    zg = K._zg(e.length_m, b, e.template_gap_m)
    if zg <= 0.0:
        return
    kinds, planes = e.cols[0], e.cols[2]
    row, ph, cw = sc[7], sc[3], sc[6]
    r_tpl = sf[k, K.S_R_TPL]
    r_hole = sf[k, K.S_R_HOLE]
    for want in (K.PLANE_Y, K.PLANE_X):
        if r_tpl > 0.0:
            val = sf[k, K.S_TPL_Y_N] if want == K.PLANE_Y else sf[k, K.S_TPL_X_N]
            if np.isfinite(val):
                for i in range(row.shape[0]):
                    row[i] = 1.0 / zg if (kinds[i] == K.COL_TEMPLATE and planes[i] == want) else 0.0
                _joint_update(p, cm, row[nw:], row[:nw], r_tpl, nw, ph, cw)
        if r_hole > 0.0:
            K._shape_row2(zg, b, sf[k, K.S_COS], sf[k, K.S_SIN], e.length_m, e.ei_nm2, e.cols, want, row, zg)
            _joint_update(p, cm, row[nw:], row[:nw], r_hole, nw, ph, cw)


@njit(cache=True, error_model="numpy")
def error_steps(e, s, st, k0, k1, out_var, out_var_x, two):
    """Samples ``k0..k1-1`` of :class:`~needlefuse.fusion._kernels.Samples` ``s``:
    propagate the joint covariance; ``out_var[k - k0]`` = variance of the tip error (m²),
    with two planes ``out_var_x[k - k0]`` that of the x tip.  ``two``:
    :func:`~needlefuse.fusion._kernels.two_flag` (``None``: planar, the
    two-plane branches pruned at compile time)."""
    p, cm = st.p, st.c
    sc = st.scratch
    nf = p.shape[0]
    n = cm.shape[0]
    nw = n - nf
    h_fy, h_mx, g, ph, cw = sc[0], sc[1], sc[2], sc[3], sc[6]
    h_fx, h_my = sc[4], sc[5]
    hw_fx, hf_fx, hw_my, hf_my = h_fx[:nw], h_fx[nw:], h_my[:nw], h_my[nw:]
    # views: the world's and the filter's parts of each row
    hw_fy, hf_fy, hw_mx, hf_mx = h_fy[:nw], h_fy[nw:], h_mx[:nw], h_mx[nw:]
    kinds, powers = e.cols[0], e.cols[1]
    sf, flags = s.f, s.flags
    for k in range(k0, k1):
        b = sf[k, K.S_DEPTH_M]
        if flags[k, K.F_VALID]:
            dsp = sf[k, K.S_DSPAN_M]
            tsp = sf[k, K.S_TSPAN_S]
            for i in range(nf):
                p[i, i] += e.qdiag_f[0, i] * dsp + e.qdiag_f[1, i] * tsp
            for i in range(nw):
                cm[i, i] += e.qdiag_w[0, i] * dsp + e.qdiag_w[1, i] * tsp
            if two is not None:
                rsp = sf[k, K.S_RSPAN_RAD]
                for i in range(nf):
                    p[i, i] += e.qdiag_f[2, i] * rsp
                for i in range(nw):
                    cm[i, i] += e.qdiag_w[2, i] * rsp
            # a sample the filter's gate rejected was not used: neither is it here
            if flags[k, K.F_UPDATE] and not flags[k, K.F_REJECTED]:
                if two is not None:
                    K._ft_rows2(b, sf[k, K.S_COS], sf[k, K.S_SIN], e.length_m, e.clamp_m, kinds, powers,
                                e.cols[2], sc, K._zg(e.length_m, b, e.template_gap_m))
                else:
                    K._ft_rows(b, e.length_m, e.clamp_m, kinds, powers, h_fy, h_mx)
                _joint_update(p, cm, hf_fy, hw_fy, sf[k, K.S_R_FY], nw, ph, cw)
                _joint_update(p, cm, hf_mx, hw_mx, sf[k, K.S_R_MX], nw, ph, cw)
                if two is not None:
                    _joint_update(p, cm, hf_fx, hw_fx, sf[k, K.S_R_FX], nw, ph, cw)
                    _joint_update(p, cm, hf_my, hw_my, sf[k, K.S_R_MY], nw, ph, cw)
            if two is not None and flags[k, K.F_UPDATE] and e.template_gap_m >= 0.0:
                _template_joint(e, p, cm, sc, sf, k, nw)
            if flags[k, K.F_RESET]:
                # the filter restarted from its prior: so does its error, as at the
                # start of an insertion (a world that broke the filter's numbers,
                # e.g. after a 1e300 s gap, has no finite error to carry either)
                for i in range(nf):
                    for j in range(nf):
                        p[i, j] = e.p0_f[i, j]
                for i in range(n):
                    for j in range(n):
                        cm[i, j] = e.c0[i, j]
        # tip error row c = [g_w; -g_f]
        if two is not None:
            cs, sn = sf[k, K.S_COS], sf[k, K.S_SIN]
            zg = K._zg(e.length_m, b, e.template_gap_m)
            K._shape_row2(e.length_m, b, cs, sn, e.length_m, e.ei_nm2, e.cols, K.PLANE_Y, g, zg)
            out_var[k - k0] = _tip_error_var(cm, g, nw)
            K._shape_row2(e.length_m, b, cs, sn, e.length_m, e.ei_nm2, e.cols, K.PLANE_X, g, zg)
            out_var_x[k - k0] = _tip_error_var(cm, g, nw)
        else:
            K._shape_row(e.length_m, b, e.length_m, e.ei_nm2, kinds, powers, g)
            out_var[k - k0] = _tip_error_var(cm, g, nw)


def shape_error_variance(
    c: np.ndarray, g_world: np.ndarray, g_filter: np.ndarray
) -> np.ndarray:
    """Variance of ``g_world x_world - g_filter x_hat`` for rows ``(..., nw)``, ``(..., nf)``."""
    row = np.concatenate([g_world, -g_filter], axis=-1)
    return np.einsum("...i,ij,...j->...", row, c, row)
