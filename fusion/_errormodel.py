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
    scratch: np.ndarray  # (16, nw + nf): Fy, Mx, tip row (world then filter), ph, Fx, My, cw,
    #   template / x tip row; 8-15 the four channels' C w and gains (_joint_update4)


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
def _joint_update4(p, cm, sc, sf, k, nw):
    """Both planes: the four channels of sample k (Fy, Mx, Fx, My: rows ``sc[0, 1, 4, 5]``)
    in sequence, as four :func:`_joint_update` calls, with one pass over ``C``.

    Update m adds ``u cwᵀ + cw uᵀ + a u uᵀ`` (``cw = C_m w_m``), so
    ``C_{m+1} w' = C_m w' + cw (uᵀ w') + u (cwᵀ w' + a uᵀ w')``: the
    ``C_0 w_m`` of all four in one pass, corrected by the earlier updates in
    ``O(n)`` each, and ``C`` updated once at the end (as ``K._ft_update2``;
    equal to the four calls up to round-off).  Scratch rows 8-15: ``C w_m``, gains.
    """
    nf = p.shape[0]
    n = nw + nf
    h0, h1, h2, h3 = sc[0], sc[1], sc[4], sc[5]
    c0, c1, c2, c3 = sc[8], sc[9], sc[10], sc[11]
    ph = sc[3]
    for i in range(n):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        a3 = 0.0
        for j in range(nw):
            cij = cm[i, j]
            a0 += cij * h0[j]
            a1 += cij * h1[j]
            a2 += cij * h2[j]
            a3 += cij * h3[j]
        for j in range(nw, n):
            cij = cm[i, j]
            a0 -= cij * h0[j]
            a1 -= cij * h1[j]
            a2 -= cij * h2[j]
            a3 -= cij * h3[j]
        c0[i] = a0
        c1[i] = a1
        c2[i] = a2
        c3[i] = a3
    amp = sc[7, :4]  # a_m of each update (row 7 is free here)
    for m in range(4):
        hm = h0 if m == 0 else (h1 if m == 1 else (h2 if m == 2 else h3))
        cwm = c0 if m == 0 else (c1 if m == 1 else (c2 if m == 2 else c3))
        um = sc[12 + m]
        r = sf[k, K.S_R_FY + m] if m < 2 else sf[k, K.S_R_FX + m - 2]
        # the filter's gain and its own update (as _joint_update)
        s = r
        for i in range(nf):
            acc = 0.0
            for j in range(nf):
                acc += p[i, j] * hm[nw + j]
            ph[i] = acc
            s += hm[nw + i] * acc
        inv_s = 1.0 / s
        for i in range(nf):
            um[i] = ph[i] * inv_s
        for i in range(nf):
            phi = ph[i]
            for j in range(nf):
                p[i, j] -= (phi * ph[j]) * inv_s
        a = r
        for j in range(nw):
            a += hm[j] * cwm[j]
        for j in range(nf):
            a -= hm[nw + j] * cwm[nw + j]
        amp[m] = a
        # the later channels' C w' after this update
        for q in range(m + 1, 4):
            hq = h0 if q == 0 else (h1 if q == 1 else (h2 if q == 2 else h3))
            cwq = c0 if q == 0 else (c1 if q == 1 else (c2 if q == 2 else c3))
            beta = 0.0  # u^T w' = -K . hf'
            for i in range(nf):
                beta -= um[i] * hq[nw + i]
            gam = 0.0  # cw^T w'
            for j in range(nw):
                gam += cwm[j] * hq[j]
            for j in range(nf):
                gam -= cwm[nw + j] * hq[nw + j]
            gam += a * beta
            for i in range(n):
                cwq[i] += cwm[i] * beta
            for i in range(nf):
                cwq[nw + i] += um[i] * gam
    u0, u1, u2, u3 = sc[12], sc[13], sc[14], sc[15]
    a0, a1, a2, a3 = amp[0], amp[1], amp[2], amp[3]
    # C += sum_m u cw^T + cw u^T + a u u^T (u = [0; K]): rows and columns of the filter's part
    for i in range(nf):
        k0, k1, k2, k3 = u0[i], u1[i], u2[i], u3[i]
        for j in range(n):
            cm[nw + i, j] += ((k0 * c0[j] + k1 * c1[j]) + k2 * c2[j]) + k3 * c3[j]
    for i in range(n):
        d0, d1, d2, d3 = c0[i], c1[i], c2[i], c3[i]
        for j in range(nf):
            cm[i, nw + j] += ((d0 * u0[j] + d1 * u1[j]) + d2 * u2[j]) + d3 * u3[j]
    for i in range(nf):
        b0, b1, b2, b3 = a0 * u0[i], a1 * u1[i], a2 * u2[i], a3 * u3[i]
        for j in range(nf):
            cm[nw + i, nw + j] += ((b0 * u0[j] + b1 * u1[j]) + b2 * u2[j]) + b3 * u3[j]


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _tip_error_var(cm, g, nw):
    """``c C cᵀ`` with ``c = [g_w; -g_f]`` (``g`` holds the world's row, then the
    filter's; its filter part is negated in place, so that ``g`` becomes ``c``)."""
    n = cm.shape[0]
    # the sign once, not per entry in the inner loop (the same products: bitwise equal)
    for i in range(nw, n):
        g[i] = -g[i]
    var = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += cm[i, j] * g[j]
        var += g[i] * acc
    return var


@njit(cache=True, error_model="numpy", no_cpython_wrapper=True)
def _tip_error_var2(cm, gy, gx, nw):
    """Both planes: :func:`_tip_error_var` of the y and the x tip rows in one pass
    over ``C`` (each sum in the same order: bitwise what two calls give)."""
    n = cm.shape[0]
    for i in range(nw, n):
        gy[i] = -gy[i]
        gx[i] = -gx[i]
    vy = 0.0
    vx = 0.0
    for i in range(n):
        ay = 0.0
        ax = 0.0
        for j in range(n):
            cij = cm[i, j]
            ay += cij * gy[j]
            ax += cij * gx[j]
        vy += gy[i] * ay
        vx += gx[i] * ax
    return vy, vx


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
def error_steps(e, s, st, k0, k1, out_var, out_var_x):
    """Samples ``k0..k1-1`` of :class:`~needlefuse.fusion._kernels.Samples` ``s``:
    propagate the joint covariance; ``out_var[k - k0]`` = variance of the tip error (m²),
    with two planes ``out_var_x[k - k0]`` that of the x tip."""
    p, cm = st.p, st.c
    sc = st.scratch
    nf = p.shape[0]
    n = cm.shape[0]
    nw = n - nf
    h_fy, h_mx, g, ph, cw = sc[0], sc[1], sc[2], sc[3], sc[6]
    gx = sc[7]  # the x tip row (row 7 is the template's row only inside an update)
    two = e.planes == 2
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
            if two:
                rsp = sf[k, K.S_RSPAN_RAD]
                for i in range(nf):
                    p[i, i] += e.qdiag_f[2, i] * rsp
                for i in range(nw):
                    cm[i, i] += e.qdiag_w[2, i] * rsp
            # a sample the filter's gate rejected was not used: neither is it here
            if flags[k, K.F_UPDATE] and not flags[k, K.F_REJECTED]:
                if two:
                    K._ft_rows2(b, sf[k, K.S_COS], sf[k, K.S_SIN], e.length_m, e.clamp_m, kinds, powers,
                                e.cols[2], sc, K._zg(e.length_m, b, e.template_gap_m))
                else:
                    K._ft_rows(b, e.length_m, e.clamp_m, kinds, powers, h_fy, h_mx)
                if two:
                    _joint_update4(p, cm, sc, sf, k, nw)
                else:
                    _joint_update(p, cm, hf_fy, hw_fy, sf[k, K.S_R_FY], nw, ph, cw)
                    _joint_update(p, cm, hf_mx, hw_mx, sf[k, K.S_R_MX], nw, ph, cw)
            if two and flags[k, K.F_UPDATE] and e.template_gap_m >= 0.0:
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
        if two:
            cs, sn = sf[k, K.S_COS], sf[k, K.S_SIN]
            zg = K._zg(e.length_m, b, e.template_gap_m)
            K._shape_row2(e.length_m, b, cs, sn, e.length_m, e.ei_nm2, e.cols, K.PLANE_Y, g, zg)
            K._shape_row2(e.length_m, b, cs, sn, e.length_m, e.ei_nm2, e.cols, K.PLANE_X, gx, zg)
            out_var[k - k0], out_var_x[k - k0] = _tip_error_var2(cm, g, gx, nw)
        else:
            K._shape_row(e.length_m, b, e.length_m, e.ei_nm2, kinds, powers, g)
            out_var[k - k0] = _tip_error_var(cm, g, nw)


def shape_error_variance(
    c: np.ndarray, g_world: np.ndarray, g_filter: np.ndarray
) -> np.ndarray:
    """Variance of ``g_world x_world - g_filter x_hat`` for rows ``(..., nw)``, ``(..., nf)``."""
    row = np.concatenate([g_world, -g_filter], axis=-1)
    return np.einsum("...i,ij,...j->...", row, c, row)
