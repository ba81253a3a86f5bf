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


# -- rolled insertions (format 1.1): both planes, a needle that turns --------------

#: World-frame distributed loads of the x plane (q0, q1, N/m) at the end.
TRUE_PX = np.array([1.5, -3.0])
#: The bevel's cutting load in the needle frame (x, y components, N) at the end.
TIP_NEEDLE = np.array([0.02, 0.12])
#: Sensor-frame biases of Fx, Fy (N), Mx, My (N·m).
BIAS_S = np.array([-2e-3, 3e-3, 1e-4, 5e-5])


def rot(theta):
    """``R(theta) = [[cos, -sin], [sin, cos]]`` per sample, shape (N, 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def roll_schedule(t, depth, roll0=0.0, flips_at_m=(), flip_s=0.2):
    """Roll (rad): ``roll0``, plus a 180° turn (a smoothstep over ``flip_s``)
    starting when the depth reaches each of ``flips_at_m``."""
    roll = np.full(t.size, float(roll0))
    for b_f in flips_at_m:
        t0 = np.interp(b_f, depth, t)
        u = np.clip((t - t0) / flip_s, 0.0, 1.0)
        roll += np.pi * u * u * (3.0 - 2.0 * u)
    return roll


def world_loads(t, depth, roll, flips_at_m=(), relax_m=0.01):
    """World-frame load magnitudes per plane, ``(N, 3)`` each: q0, q1 (N/m), tip (N).

    Distributed loads grow with depth; after each flip the tissue's loads
    swing towards the other side over ``relax_m`` of insertion (the needle
    now curves the other way).  The tip load is the bevel's, fixed to the
    needle: ``F_W = R(roll) F_needle``.
    """
    scale = depth / depth[-1]
    sign = np.ones(t.size)
    for b_f in flips_at_m:
        at = min(int(np.searchsorted(depth, b_f)), t.size - 1)
        sign = sign - 1.6 * np.clip((depth - b_f) / relax_m, 0.0, 1.0) * sign[at]
    py = np.zeros((t.size, 3))
    px = np.zeros((t.size, 3))
    py[:, :2] = TRUE_P[None, :2] * (scale * sign)[:, None]
    px[:, :2] = TRUE_PX[None, :] * (scale * sign)[:, None]
    tip_w = np.einsum("nij,j->ni", rot(roll), TIP_NEEDLE) * scale[:, None]
    px[:, 2], py[:, 2] = tip_w[:, 0], tip_w[:, 1]
    return py, px


def sensor_wrench(depth, roll, py, px):
    """The noise-free sensor-frame wrench of world-frame loads (spec format 1.1).

    Plane y: ``Fy_W = F_b``, ``Mx_W = M_b - c F_b``; plane x: ``Fx_W = F_b``,
    ``My_W = -(M_b - c F_b)``; the sensor reads ``R(roll)^T`` of each pair.
    """
    hy = np.einsum("nij,nj->ni", MODEL.base_map(NEEDLE, depth), py)  # (F_b, M_b) of y
    hx = np.einsum("nij,nj->ni", MODEL.base_map(NEEDLE, depth), px)
    f_w = np.stack([hx[:, 0], hy[:, 0]], -1)  # [Fx_W, Fy_W]
    m_w = np.stack([hy[:, 1] - C * hy[:, 0], -(hx[:, 1] - C * hx[:, 0])], -1)  # [Mx_W, My_W]
    rt = rot(roll).transpose(0, 2, 1)
    f_s = np.einsum("nij,nj->ni", rt, f_w)
    m_s = np.einsum("nij,nj->ni", rt, m_w)
    w = np.zeros((depth.size, 6))
    w[:, 0], w[:, 1] = f_s[:, 0], f_s[:, 1]
    w[:, 3], w[:, 4] = m_s[:, 0], m_s[:, 1]
    return w


# -- the two-plane kf-us rows by linearity from the spec's definitions (test_3d, test_template) --


def world_of(x, roll, nl=3):
    """World-frame loads per plane of a two-plane kf-us state (needle-frame tip turned)."""
    py, px = np.array(x[:nl], float), np.array(x[nl : 2 * nl], float)
    t_n = np.array([x[2 * nl - 1], x[nl - 1]])  # needle frame (x, y)
    px[-1], py[-1] = rot(np.array([roll]))[0] @ t_n
    return py, px


def sensor_rows_ref(depth, roll, n=10):
    """Measurement rows [Fy, Mx, Fx, My] of each unit tissue/bias state, from the spec's
    definitions (:func:`sensor_wrench`, model-layer base maps), biases added."""
    out = np.zeros((4, n))
    for i in range(n):
        x = np.eye(n)[i]
        py, px = world_of(x, roll)
        w = sensor_wrench(np.array([depth]), np.array([roll]), py[None], px[None])[0]
        out[:, i] = np.array([w[1], w[3], w[0], w[4]]) + x[6:10]
    return out


def detection_rows_ref(depth, roll, z, n=10):
    """Detection rows (world y, world x) of each unit tissue state, by linearity."""
    out = np.zeros((2, n))
    g = MODEL.shape_map(NEEDLE, depth, np.array([z]))[0]
    for i in range(n):
        py, px = world_of(np.eye(n)[i], roll)
        out[0, i], out[1, i] = g @ py, g @ px
    return out


def synthetic3d(n=4000, seed=0, roll0=0.0, flips_at_m=(), flip_s=0.2, us_rate=20.0, latency=0.08,
                ft_noise=(0.01, 5e-4), bias=True, us_noise_m=0.15e-3, nan_rows=(5, 100)):
    """A rolled insertion: world loads in both planes, the sensor turning with the needle.

    Returns a dict: ``t, depth, roll, w`` (sensor frame, noise and bias in the
    sensor frame), ``us`` (keywords of :func:`run3d`: y and x detections),
    ``py, px`` (world loads per sample) and ``tip_y, tip_x`` (true tips).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    depth = 0.02 + 0.01 * t  # 10 mm/s
    roll = roll_schedule(t, depth, roll0, flips_at_m, flip_s)
    py, px = world_loads(t, depth, roll, flips_at_m)
    w = sensor_wrench(depth, roll, py, px)
    sf, sm = ft_noise
    w[:, [0, 1]] += rng.normal(0, sf, (n, 2))
    w[:, [3, 4]] += rng.normal(0, sm, (n, 2))
    if bias:
        w[:, [0, 1, 3, 4]] += BIAS_S
    w[[r for r in nan_rows if r < n]] = np.nan
    g_tip = MODEL.tip_map(NEEDLE, depth)
    tip_y = np.einsum("nk,nk->n", g_tip, py)
    tip_x = np.einsum("nk,nk->n", g_tip, px)
    ut = np.arange(0.013, t[-1] - 0.2, 1.0 / us_rate)
    b_acq = np.interp(ut, t, depth)
    uz = L - 0.004
    g_us = MODEL.shape_map(NEEDLE, b_acq, np.full((ut.size, 1), uz))[:, 0]
    interp = lambda p: np.stack([np.interp(ut, t, p[:, i]) for i in range(3)], -1)  # noqa: E731
    uy = np.einsum("nk,nk->n", g_us, interp(py)) + rng.normal(0, us_noise_m, ut.size)
    ux = np.einsum("nk,nk->n", g_us, interp(px)) + rng.normal(0, us_noise_m, ut.size)
    ua = ut + latency + rng.uniform(0, 0.02, ut.size)
    us = dict(us_time_s=ut, us_z_m=np.full(ut.size, uz), us_deflection_m=uy, us_available_time_s=ua,
              us_sigma_m=np.full(ut.size, us_noise_m), us_deflection_x_m=ux)
    return dict(t=t, depth=depth, roll=roll, w=w, us=us, py=py, px=px, tip_y=tip_y, tip_x=tip_x)


def run3d(t, depth, w, roll=None, *, config=None, smooth=False, planes=None, us_time_s=None, us_z_m=None,
          us_deflection_m=None, us_sigma_m=None, us_available_time_s=None, us_deflection_x_m=None):
    """filter_insertion on arrays with a roll and x detections (keywords of synthetic3d's ``us``)."""
    us = None
    if us_time_s is not None:
        us = UltrasoundStream(us_time_s, us_z_m, us_deflection_m, us_sigma_m, us_available_time_s,
                              deflection_x_m=us_deflection_x_m)
    return filter_insertion(NEEDLE, ForceTorqueStream(t, depth, w, roll_rad=roll), us, config=config,
                            smooth=smooth, planes=planes)


def feed_online(est, t, depth, w, us, roll=None, deflection_x_m=None):
    """Feed an ``OnlineEstimator`` as a live loop would and return its estimates, one per F/T
    sample: each detection once it is available (``us_available_time_s <= t[k]``, in order of
    availability, ties by acquisition time), then the F/T sample ``k`` (with ``roll[k]`` if
    given; ``deflection_x_m`` per detection if given)."""
    ua = us["us_available_time_s"]
    order = np.lexsort((us["us_time_s"], ua))
    j = 0
    out = []
    for k in range(t.size):
        while j < order.size and ua[order[j]] <= t[k]:
            i = order[j]
            extra = {} if deflection_x_m is None else {"deflection_x_m": deflection_x_m[i]}
            est.add_us(us["us_time_s"][i], us["us_z_m"][i], us["us_deflection_m"][i], us["us_sigma_m"][i],
                       **extra)
            j += 1
        out.append(est.add_ft(t[k], depth[k], w[k]) if roll is None else
                   est.add_ft(t[k], depth[k], w[k], roll[k]))
    return out
