"""Whole-insertion runs of the load-state Kalman filter (online replay and smoothed)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import (
    ForceTorqueStream,
    LoadModel,
    Needle,
    TrialEstimate,
    UltrasoundStream,
)

from . import _kernels as K
from ._config import FilterConfig

__all__ = ["filter_insertion", "measure_ft_noise", "load_model_of"]

DET_NOT_ARRIVED, DET_PENDING, DET_USED, DET_TOO_LATE = 0, 1, 2, 3


def load_model_of(config: FilterConfig) -> LoadModel:
    """The load model whose magnitudes are the filter's first states."""
    return LoadModel.polynomial(config.order, tip_load=config.tip_load)


def measure_ft_noise(fy: NDArray, mx: NDArray, config: FilterConfig) -> tuple[float, float]:
    """F/T white-noise variances from a block of samples.

    Robust spread (1.4826 MAD) of first differences, divided by sqrt(2): the
    signal moves by micro-newtons per millisecond, the noise by its full
    size, so differences see the noise alone.  Floors keep a noise-free
    (synthetic) block from making the filter infinitely confident.
    """
    out = []
    for x, floor in ((fy, 1e-4), (mx, 1e-6)):
        d = np.diff(np.asarray(x, dtype=float))
        mad = np.median(np.abs(d - np.median(d)))
        sigma = max(1.4826 * mad / np.sqrt(2.0), floor)
        out.append(sigma * sigma * config.ft_noise_inflation)
    return out[0], out[1]


def _ft_arrays(time_s, depth_m, wrench, config: FilterConfig):
    t = np.ascontiguousarray(time_s, dtype=float)
    b = np.ascontiguousarray(depth_m, dtype=float)
    w = np.asarray(wrench, dtype=float)
    valid = np.isfinite(w).all(axis=1)
    fy = np.ascontiguousarray(w[:, 1])
    mx = np.ascontiguousarray(w[:, 3])
    vi = np.flatnonzero(valid)
    dspan = np.zeros(t.shape)
    tspan = np.zeros(t.shape)
    dspan[vi[1:]] = np.abs(b[vi[1:]] - b[vi[:-1]])
    tspan[vi[1:]] = t[vi[1:]] - t[vi[:-1]]
    update = valid & (b >= config.min_depth_m)
    r_fy = np.full(t.shape, config.ft_sigma_fy_n**2)
    r_mx = np.full(t.shape, config.ft_sigma_mx_nm**2)
    w_n = config.noise_window
    if w_n and vi.size > w_n:
        first = vi[:w_n]
        rf, rm = measure_ft_noise(fy[first], mx[first], config)
        r_fy[vi[w_n:]] = rf
        r_mx[vi[w_n:]] = rm
    return t, b, fy, mx, valid, update, dspan, tspan, r_fy, r_mx


def filter_insertion(
    needle: Needle,
    ft: ForceTorqueStream,
    us: UltrasoundStream | None = None,
    *,
    config: FilterConfig | None = None,
    smooth: bool = False,
) -> TrialEstimate:
    """Run the filter over a whole insertion.

    ``ft`` holds the force/torque samples, ``us`` (optional) the ultrasound
    detections; ``config`` defaults to :class:`FilterConfig` ().

    Without ``smooth`` this is the causal online replay: sample for sample
    what :class:`~needlefuse.fusion.OnlineEstimator` returns when fed the
    force/torque samples in order and each detection when it becomes
    available (``us.available_time_s``, default ``us.time_s``).  With
    ``smooth`` every detection is applied at its acquisition time and a
    Rauch-Tung-Striebel pass uses the whole insertion (offline).

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.model import ForceTorqueStream, Needle
    >>> from needlefuse.fusion import filter_insertion
    >>> needle = Needle(length_m=0.19, clamp_offset_m=0.05, flexural_rigidity_nm2=0.0207)
    >>> t = np.arange(0.0, 1.0, 0.001)
    >>> depth = 0.02 + 0.005 * t
    >>> wrench = np.zeros((t.size, 6))
    >>> wrench[:, 1] = 0.05                       # Fy: a tip force of 0.05 N
    >>> wrench[:, 3] = -0.05 * (0.19 + 0.05)      # Mx about the sensor centre
    >>> res = filter_insertion(needle, ForceTorqueStream(t, depth, wrench))
    >>> res.tip_m.shape, bool(res.tip_sigma_m[-1] < res.tip_sigma_m[0])
    ((1000,), True)
    """
    cfg = config or FilterConfig()
    time_s, depth_m, wrench = ft.time_s, ft.depth_m, ft.wrench
    t, b, fy, mx, valid, update, dspan, tspan, r_fy, r_mx = _ft_arrays(time_s, depth_m, wrench, cfg)
    n_samples = t.size
    x0, p0 = cfg.prior()
    qdiag = cfg.process_noise()
    n = x0.size

    if cfg.use_ultrasound and us is not None and len(us):
        ut = np.asarray(us.time_s, dtype=float)
        uz = np.asarray(us.z_m, dtype=float)
        uy = np.asarray(us.deflection_m, dtype=float)
        us_sig = (
            np.full(ut.shape, cfg.us_sigma_m) if us.sigma_m is None else np.asarray(us.sigma_m, float)
        )
        ua = np.asarray(us.available_s, dtype=float)
    else:
        ut = uz = uy = us_sig = ua = np.zeros(0)
    if smooth:
        ua = ut
    usable = (uz >= 0) & (uz <= needle.length_m) & np.isfinite(uy) & np.isfinite(ut)
    idx = np.flatnonzero(usable)
    order = idx[np.argsort(ut[idx], kind="stable")]
    det_t = np.ascontiguousarray(ut[order])
    det_z = np.ascontiguousarray(uz[order])
    det_y = np.ascontiguousarray(uy[order])
    det_r = np.ascontiguousarray(us_sig[order] ** 2 + cfg.us_model_sigma_m**2)
    det_slot = np.searchsorted(t, det_t, side="right").astype(np.int64)
    slots = np.arange(n_samples + 1)
    det_lo = np.searchsorted(det_slot, slots, side="left").astype(np.int64)
    det_hi = np.searchsorted(det_slot, slots, side="right").astype(np.int64)
    avail = ua[order]
    det_avail_step = np.searchsorted(t, avail, side="left").astype(np.int64)
    det_by_avail = np.lexsort((det_t, avail)).astype(np.int64)
    det_state = np.zeros(det_t.size, dtype=np.int64)
    det_nis = np.full(det_t.size, np.nan)
    det_depth = np.zeros(det_t.size)

    out_x = np.empty((n_samples, n))
    out_tip = np.empty(n_samples)
    out_var = np.empty(n_samples)
    out_p = np.empty((n_samples if smooth else 1, n, n))
    final_p = K.run_online(
        x0, p0, qdiag, t, b, fy, mx, valid, update, dspan, tspan, r_fy, r_mx,
        needle.length_m, needle.flexural_rigidity_nm2, needle.clamp_offset_m,
        cfg.order, cfg.tip_load, cfg.bias_states,
        det_t, det_z, det_y, det_r, det_lo, det_hi, det_slot, det_avail_step, det_by_avail,
        cfg.gate_chi2, cfg.history_s, out_x, out_tip, out_var, out_p, smooth,
        det_state, det_nis, det_depth,
    )
    if smooth:
        qs = qdiag[0][None, :] * dspan[:, None] + qdiag[1][None, :] * tspan[:, None]
        out_x, out_p = K.rts_identity(out_x, out_p, qs)
        g = load_model_of(cfg).tip_map(needle, b)
        nl = g.shape[1]
        out_tip = np.einsum("nk,nk->n", g, out_x[:, :nl])
        out_var = np.einsum("nk,nkl,nl->n", g, out_p[:, :nl, :nl], g)
    final_cov = out_p[-1].copy() if smooth else final_p
    tip = np.where(valid, out_tip, np.nan)
    sigma = np.where(valid, np.sqrt(np.maximum(out_var, 0.0)), np.nan)
    used = np.zeros(ut.size, dtype=bool)
    nis = np.full(ut.size, np.nan)
    gate = cfg.gate_chi2
    ok = (det_state == DET_USED) & ((gate <= 0) | (det_nis <= gate))
    used[order] = ok
    nis[order] = det_nis
    model = load_model_of(cfg)
    return TrialEstimate(
        tip_m=tip,
        params=out_x[:, : model.n_params],
        load_model=model,
        time_s=np.asarray(time_s),
        depth_m=np.asarray(depth_m),
        tip_sigma_m=sigma,
        final_cov=final_cov,
        state=out_x,
        state_names=cfg.state_names(),
        us_used=used,
        us_nis=nis,
    )
