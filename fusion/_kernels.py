"""Compiled inner loops of the Kalman filter (numba).

These are a lean implementation of the linear Kalman filter for the load
state; ``tests/fusion/test_filter.py`` proves them equal to filterpy's
``KalmanFilter`` (predict with ``F = I`` and ``Q``, update with a per-call
``H`` and full ``R``) and ``rts_smoother`` on the same inputs.  They exist for
speed only: filterpy costs ~60 µs per step, these well under 1 µs.

State layout: the load magnitudes of a polynomial load model of order ``m``
(``q_0..q_m``, N/m), then the tip load (N) if present, then two sensor-bias
states (Fy in N, Mx in N·m) if present.  Force/torque samples are two scalar
measurements, ``Fy`` and ``Mx`` (independent sensor channels, so processing
them one after the other is the exact joint update).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# -- measurement rows (the closed forms of model/_loads.py; the force/torque
# rows, eqs. 7 and 9, are written inline in _steps) ---------------------------


@njit(cache=True, inline="always")
def shape_row(z_m, depth_m, length_m, ei, order, tip, out):
    """Row with ``u(z) = out @ x`` (eq. 11); bias entries are zero."""
    b = depth_m
    a = length_m - b
    s = z_m - a
    if s < 0.0:
        s = 0.0
    r = s / b if b > 0.0 else 0.0
    ri = 1.0
    k = 0
    for i in range(order + 1):
        d1 = b / (i + 1)
        d2 = b * b / ((i + 1) * (i + 2))
        out[k] = (
            s**4 * ri / ((i + 1) * (i + 2) * (i + 3) * (i + 4))
            - d1 * z_m**3 / 6.0
            - (d2 - d1 * length_m) * z_m * z_m / 2.0
        ) / ei
        ri *= r
        k += 1
    if tip:
        out[k] = z_m * z_m * (3.0 * length_m - z_m) / 6.0 / ei
        k += 1
    for j in range(k, out.shape[0]):
        out[j] = 0.0


# -- filter steps --------------------------------------------------------------


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
def store_state(x, p, dst_x, dst_p, k):
    """dst_x[k] = x, dst_p[k] = p.

    Written as element loops on purpose: a slice such as ``dst_p[k]`` is a new
    array view whose reference counting (atomic increments) cost more than the
    whole Kalman step.
    """
    n = x.shape[0]
    for i in range(n):
        dst_x[k, i] = x[i]
        for j in range(n):
            dst_p[k, i, j] = p[i, j]


@njit(cache=True, inline="always")
def load_state(src_x, src_p, k, x, p):
    """x = src_x[k], p = src_p[k] (see :func:`store_state`)."""
    n = x.shape[0]
    for i in range(n):
        x[i] = src_x[k, i]
        for j in range(n):
            p[i, j] = src_p[k, i, j]


@njit(cache=True, inline="always")
def quad_form(p, g, n_used):
    acc = 0.0
    for i in range(n_used):
        for j in range(n_used):
            acc += g[i] * p[i, j] * g[j]
    return acc


@njit(cache=True)
def online_step(x, p, pos, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan, tspan,
                r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row, no_det, no_slot):
    """One force/torque sample of :class:`OnlineEstimator` (buffer slot ``pos``):
    the same step as :func:`run_online`; returns tip deflection and its variance."""
    _steps(x, p, pos, pos + 1, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan, tspan,
           r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row,
           no_det, no_det, no_det, no_slot, no_slot, no_slot, no_det, no_det, 0.0,
           pre_x, no_det, no_det, pre_p, False, False, False)
    return tip_readout(x, p, depth_m[pos], length_m, ei, order, tip, row)


@njit(cache=True, inline="always")
def tip_readout(x, p, depth, length_m, ei, order, tip, row):
    n = x.shape[0]
    shape_row(length_m, depth, length_m, ei, order, tip, row)
    acc = 0.0
    for i in range(n):
        acc += row[i] * x[i]
    return acc, quad_form(p, row, n)


# -- whole-trial runs -----------------------------------------------------------


@njit(cache=True, inline="always")
def depth_at(t_acq, s, time_s, depth_m):
    """Depth at acquisition time by linear interpolation between samples s, s+1."""
    if s < 0:
        return depth_m[0]
    if s + 1 < time_s.shape[0] and t_acq > time_s[s]:
        w = (t_acq - time_s[s]) / (time_s[s + 1] - time_s[s])
        return depth_m[s] + (depth_m[s + 1] - depth_m[s]) * w
    return depth_m[s]


@njit(cache=True)
def _steps(x, p, k0, k1, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan, tspan,
           r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row,
           det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
           out_x, out_tip, out_var, out_p, apply_slots, outputs, store_post):
    """Force/torque samples k0..k1-1: predict, update, store the pre-detection
    state; then per sample the detections attached to it (``apply_slots``),
    the outputs (``outputs``: mean, tip and its variance) and the posterior
    for smoothing (``store_post``).

    The hot loop is written flat: every array handed to a helper costs atomic
    reference-count updates, more than the arithmetic of a Kalman step.  Its
    arithmetic is that of :func:`ft_step` (predict) and :func:`scalar_update`.
    """
    n = x.shape[0]
    for k in range(k0, k1):
        if valid[k]:
            dsp = dspan[k]
            tsp = tspan[k]
            for i in range(n):
                p[i, i] += qdiag[0, i] * dsp + qdiag[1, i] * tsp
            if update[k]:
                # measurement rows: Fy = F_b (eq. 7), Mx = M_b - c F_b (eq. 9)
                b = depth_m[k]
                c = 0
                for i in range(order + 1):
                    d1 = b / (i + 1)
                    d2 = b * b / ((i + 1) * (i + 2))
                    hh[0, c] = d1
                    hh[1, c] = (d2 - d1 * length_m) - clamp_m * d1
                    c += 1
                if tip:
                    hh[0, c] = 1.0
                    hh[1, c] = -length_m - clamp_m
                    c += 1
                if bias:
                    hh[0, c] = 1.0
                    hh[1, c] = 0.0
                    hh[0, c + 1] = 0.0
                    hh[1, c + 1] = 1.0
                for m in range(2):
                    z = fy[k] if m == 0 else mx[k]
                    r = r_fy[k] if m == 0 else r_mx[k]
                    # as scalar_update(), without the gate
                    innov = z
                    for i in range(n):
                        innov -= hh[m, i] * x[i]
                        acc = 0.0
                        for j in range(n):
                            acc += p[i, j] * hh[m, j]
                        ph[i] = acc
                    s = r
                    for i in range(n):
                        s += hh[m, i] * ph[i]
                    inv_s = 1.0 / s
                    gain = innov * inv_s
                    for i in range(n):
                        x[i] += ph[i] * gain
                    for i in range(n):
                        phi = ph[i]
                        for j in range(n):
                            p[i, j] -= (phi * ph[j]) * inv_s
        for i in range(n):
            pre_x[k, i] = x[i]
            for j in range(n):
                pre_p[k, i, j] = p[i, j]
        if apply_slots and det_hi[k + 1] > det_lo[k + 1]:
            _apply_slot(x, p, k + 1, det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis,
                        det_depth, gate, length_m, ei, order, tip, ph, row)
        if outputs:
            tip_m, var = tip_readout(x, p, depth_m[k], length_m, ei, order, tip, row)
            out_tip[k] = tip_m
            out_var[k] = var
        if outputs or store_post:
            for i in range(n):
                out_x[k, i] = x[i]
        if store_post:
            for i in range(n):
                for j in range(n):
                    out_p[k, i, j] = p[i, j]


@njit(cache=True)
def run_online(x0, p0, qdiag, time_s, depth_m, fy, mx, valid, update, dspan, tspan,
               r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias,
               det_t, det_z, det_y, det_r, det_lo, det_hi, det_slot, det_avail_step, det_by_avail,
               gate, history_s, out_x, out_tip, out_var, out_p, store_p,
               det_state, det_nis, det_depth):
    """Causal replay of a whole trial, step for step what :class:`OnlineEstimator` does.

    Detections are sorted by acquisition time ``det_t``; those acquired in
    ``[t_s, t_{s+1})`` are ``det_lo[s+1]:det_hi[s+1]`` (slot 0: before the first
    sample) and ``det_slot[j]`` is the slot of detection j.  ``det_by_avail``
    orders them by availability and ``det_avail_step[j]`` is the first sample
    index at which j is available: it arrives just before that sample is
    processed.  On arrival the filter rolls back to the acquisition step,
    applies the detection and replays the force/torque samples since.
    ``det_state``: 0 not arrived, 1 pending, 2 attached, 3 dropped (more than
    ``history_s`` late).  Returns the final covariance.
    """
    n = x0.shape[0]
    n_samples = time_s.shape[0]
    n_det = det_t.shape[0]
    x = x0.copy()
    p = p0.copy()
    pre_x = np.empty((n_samples, n))
    pre_p = np.empty((n_samples, n, n))
    hh = np.zeros((2, n))
    ph = np.zeros(n)
    row = np.zeros(n)
    a_ptr = 0
    n_pending = 0
    k = 0
    while True:
        # 1. arrivals before sample k (k == n_samples: after the last one)
        while a_ptr < n_det and det_avail_step[det_by_avail[a_ptr]] <= k:
            j = det_by_avail[a_ptr]
            a_ptr += 1
            if k == 0 or det_t[j] > time_s[k - 1]:
                det_state[j] = 1
                n_pending += 1
                continue
            if time_s[k - 1] - det_t[j] > history_s:
                det_state[j] = 3
                continue
            s = det_slot[j] - 1
            _attach(j, s, det_t, time_s, depth_m, det_depth, det_state)
            _recompute(x, p, s, k, x0, p0, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update,
                       dspan, tspan, r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias,
                       det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
                       hh, ph, row, out_x, out_tip, out_var, out_p, store_p)
        if k == n_samples:
            break
        if n_pending == 0:
            # the common case: the samples up to the next arrival, in a tight
            # loop (no detection can be attached to them before it arrives)
            stop = n_samples
            if a_ptr < n_det:
                stop = min(stop, det_avail_step[det_by_avail[a_ptr]])
            _steps(x, p, k, stop, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan,
                   tspan, r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row,
                   det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
                   out_x, out_tip, out_var, out_p, False, True, store_p)
            k = stop
            continue
        # 2. pending detections acquired before this sample belong to step k-1
        touched = False
        for j in range(n_det):
            if det_state[j] == 1 and det_t[j] < time_s[k]:
                n_pending -= 1
                # its depth interpolates towards sample k, which is known now
                _attach(j, k - 1, det_t, time_s, depth_m, det_depth, det_state)
                touched = True
        if touched:
            _recompute(x, p, k - 1, k, x0, p0, pre_x, pre_p, qdiag, depth_m, fy, mx, valid,
                       update, dspan, tspan, r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias,
                       det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
                       hh, ph, row, out_x, out_tip, out_var, out_p, store_p)
        # 3. the sample itself
        _steps(x, p, k, k + 1, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan,
               tspan, r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row,
               det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
               out_x, out_tip, out_var, out_p, False, False, False)
        # 4. pending detections acquired exactly at this sample
        for j in range(n_det):
            if det_state[j] == 1 and det_t[j] == time_s[k]:
                n_pending -= 1
                _attach(j, k, det_t, time_s, depth_m, det_depth, det_state)
        _apply_slot(x, p, k + 1, det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis,
                    det_depth, gate, length_m, ei, order, tip, ph, row)
        _output(x, p, k, depth_m, length_m, ei, order, tip, row, out_x, out_tip, out_var, out_p,
                store_p)
        k += 1
    return p


@njit(cache=True, inline="always")
def _output(x, p, k, depth_m, length_m, ei, order, tip, row, out_x, out_tip, out_var, out_p,
            store_p):
    n = x.shape[0]
    if store_p:
        store_state(x, p, out_x, out_p, k)
    else:
        for i in range(n):
            out_x[k, i] = x[i]
    tip_m, var = tip_readout(x, p, depth_m[k], length_m, ei, order, tip, row)
    out_tip[k] = tip_m
    out_var[k] = var


@njit(cache=True, inline="always")
def _attach(j, s, det_t, time_s, depth_m, det_depth, det_state):
    det_depth[j] = depth_at(det_t[j], s, time_s, depth_m)
    det_state[j] = 2


@njit(cache=True, inline="always")
def _apply_slot(x, p, slot, det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth,
                gate, length_m, ei, order, tip, ph, row):
    for j in range(det_lo[slot], det_hi[slot]):
        if det_state[j] == 2:
            shape_row(det_z[j], det_depth[j], length_m, ei, order, tip, row)
            det_nis[j] = scalar_update(x, p, row, det_y[j], det_r[j], gate, ph)


@njit(cache=True)
def _recompute(x, p, s, k, x0, p0, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan,
               tspan, r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, det_z, det_y, det_r,
               det_lo, det_hi, det_state, det_nis, det_depth, gate, hh, ph, row,
               out_x, out_tip, out_var, out_p, store_post):
    """Restart from the state before step s's detections and redo steps s..k-1.

    With ``store_post`` (offline smoothing) the posteriors of the redone steps
    are rewritten, so that each step's posterior includes every detection
    acquired before the next sample.
    """
    if s < 0:
        x[:] = x0
        p[:, :] = p0
    else:
        load_state(pre_x, pre_p, s, x, p)
    _apply_slot(x, p, s + 1, det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth,
                gate, length_m, ei, order, tip, ph, row)
    if store_post and s >= 0:
        store_state(x, p, out_x, out_p, s)
    _steps(x, p, s + 1, k, pre_x, pre_p, qdiag, depth_m, fy, mx, valid, update, dspan, tspan,
           r_fy, r_mx, length_m, ei, clamp_m, order, tip, bias, hh, ph, row,
           det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth, gate,
           out_x, out_tip, out_var, out_p, True, False, store_post)


@njit(cache=True)
def rts_identity(xs, ps, qs):
    """Rauch-Tung-Striebel smoother for ``F = I``: ``xs, ps`` are the filtered
    (posterior) states, ``qs[k]`` the diagonal process noise added going into step k."""
    n_samples, n = xs.shape
    sx = xs.copy()
    sp = ps.copy()
    for k in range(n_samples - 2, -1, -1):
        pp = ps[k].copy()
        for i in range(n):
            pp[i, i] += qs[k + 1, i]
        # C = P_k (P_{k+1}^-)^-1 = (P^-^-1 P_k)^T, both symmetric
        c = np.linalg.solve(pp, ps[k]).T
        dx = sx[k + 1] - xs[k]
        sx[k] = xs[k] + c @ dx
        sp[k] = ps[k] + c @ (sp[k + 1] - pp) @ c.T
    return sx, sp

