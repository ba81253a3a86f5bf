"""A synthetic insertion shared by the fusion tests: the filter's own model, exact.

Loads ``TRUE_P`` (order-1 load plus tip load) scaled with depth, white F/T
noise, detections near the tip arriving late.  Not a reference: the fusion
tests compare what the filter does on it against filterpy, Monte Carlo or
hand-computed truth.
"""

import numpy as np

from needlefuse.fusion import filter_insertion
from needlefuse.model import ForceTorqueStream, LoadModel, Needle, UltrasoundStream

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2
MODEL = LoadModel.polynomial(1, tip_load=True)
TRUE_P = np.array([-4.0, 9.0, 0.12])  # q0, q1 (N/m), tip load (N)


def synthetic(n=3000, seed=0, nan_rows=(5, 100, 2000), us_rate=20.0, latency=0.08, outlier=None):
    """A consistent insertion: loads TRUE_P scaled with depth, exact model, white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    depth = 0.02 + 0.005 * t
    scale = depth / depth[-1]
    p = TRUE_P[None, :] * scale[:, None]
    fm = np.einsum("nij,nj->ni", MODEL.base_map(NEEDLE, depth), p)
    w = np.zeros((n, 6))
    w[:, 1] = fm[:, 0] + rng.normal(0, 0.01, n)
    w[:, 3] = fm[:, 1] - C * fm[:, 0] + rng.normal(0, 5e-4, n)
    w[[r for r in nan_rows if r < n]] = np.nan
    ut = np.arange(0.013, t[-1] - 0.2, 1.0 / us_rate)
    b_acq = np.interp(ut, t, depth)
    uz = L - 0.004
    g_us = MODEL.shape_map(NEEDLE, b_acq, np.full((ut.size, 1), uz))[:, 0]
    truth = np.einsum("nk,nk->n", g_us, np.interp(ut, t, scale)[:, None] * TRUE_P)
    uy = truth + rng.normal(0, 0.15e-3, ut.size)
    if outlier is not None:
        uy[outlier] += 3e-3
    ua = ut + latency + rng.uniform(0, 0.02, ut.size)
    us = dict(us_time_s=ut, us_z_m=np.full(ut.size, uz), us_deflection_m=uy, us_available_time_s=ua,
              us_sigma_m=np.full(ut.size, 0.15e-3))
    return t, depth, w, us, p


def run_arrays(t, depth, w, *, config=None, smooth=False, us_time_s=None, us_z_m=None,
         us_deflection_m=None, us_sigma_m=None, us_available_time_s=None):
    """filter_insertion on arrays, with the detections of synthetic() as keywords."""
    us = None
    if us_time_s is not None:
        us = UltrasoundStream(us_time_s, us_z_m, us_deflection_m, us_sigma_m, us_available_time_s)
    return filter_insertion(NEEDLE, ForceTorqueStream(t, depth, w), us, config=config, smooth=smooth)
