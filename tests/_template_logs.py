"""Small template logs (format 1.1, grid template) built by hand with plain h5py.

Per plane a linear distributed tissue load plus a tip force, the template a
point load at z_g = L - b - gap whose reaction keeps the needle in the hole
(u(z_g) = 0, from the beam integrals below), the base wrench from statics,
the wrench rotated into the sensor frame by the roll, the reference tip the
exact deflection.  Nothing here calls needlefuse.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
from _rotation import EI, C, L, _integral, influence, write_hand_log

R_NOISE_N = 0.003


def _green(z, s):
    """EI u(z) for a unit force at s (cantilever): z^2 (3s - z) / 6 for z <= s."""
    return np.where(z <= s, z * z * (3 * s - z) / 6.0, s * s * (3 * z - s) / 6.0)


def _plane(b, zg, q0, q1, tip):
    """(F_b, M_b, tip, R) of one plane: tissue load q(s) = q0 + q1 (s - a)/b on
    [a, L] plus ``tip`` at L, and the template reaction R at z_g (0 where z_g <= 0)
    that makes u(z_g) = 0."""
    a = L - b
    hi = np.full_like(a, L)
    q = lambda s, a=a, b=b: q0[:, None] + q1[:, None] * (s - a[:, None]) / b[:, None]  # noqa: E731
    f = _integral(q, a, hi) + tip
    m = -(_integral(lambda s: q(s) * s, a, hi) + tip * L)
    u_tip = _integral(lambda s: q(s) * influence(s), a, hi) + tip * influence(hi)
    acting = zg > 0
    zz = np.where(acting, zg, 1.0)
    u_g = _integral(lambda s: q(s) * _green(zz[:, None], s), a, hi) + tip * _green(zz, hi)
    r = np.where(acting, -u_g / (zz**3 / 3.0), 0.0)
    zz = np.where(acting, zz, 0.0)
    return f + r, m - r * zz, (u_tip + r * influence(zz)) / EI, r


@dataclasses.dataclass
class TemplateTrial:
    name: str
    tissue: str
    gap_m: float
    time_s: np.ndarray
    depth_m: np.ndarray
    roll_rad: np.ndarray
    wrench: np.ndarray  # sensor frame
    template_force: np.ndarray  # measured [Rx, Ry] in W
    ref_time_s: np.ndarray
    ref_y_m: np.ndarray
    ref_x_m: np.ndarray
    us: dict


def template_trial(name, tissue, *, seed, gap=0.02, n=600, final_depth=0.12, roll0=0.0,
                   flip_at=None, dropped=(9,), dropped_template=(50, 400)):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    b = np.linspace(0.01, final_depth, n)
    zg = L - b - gap
    roll = np.full(n, roll0)
    if flip_at is not None:
        k = int(np.searchsorted(b, flip_at))
        roll = roll + np.pi * np.clip((np.arange(n) - k) / 10.0, 0.0, 1.0)
    s = b / final_depth
    fy, my, uy, ry = _plane(b, zg, -0.8 * s, 1.8 * s, 0.003 * s)
    fx, mx_, ux, rx = _plane(b, zg, 0.4 * s, -0.6 * s, -0.002 * s)
    ww = np.zeros((n, 6))
    ww[:, 0], ww[:, 1], ww[:, 2] = fx, fy, -0.3 * s
    ww[:, 3] = my - C * fy  # M_b,y = Mx + c Fy
    ww[:, 4] = -(mx_ - C * fx)  # M_b,x = -My + c Fx
    ct, st = np.cos(roll), np.sin(roll)
    w = ww.copy()  # sensor frame: R(theta)^T world
    w[:, 0], w[:, 1] = ct * ww[:, 0] + st * ww[:, 1], -st * ww[:, 0] + ct * ww[:, 1]
    w[:, 3], w[:, 4] = ct * ww[:, 3] + st * ww[:, 4], -st * ww[:, 3] + ct * ww[:, 4]
    w[:, :3] += rng.normal(0.0, 0.004, (n, 3))
    w[:, 3:] += rng.normal(0.0, 2e-4, (n, 3))
    for i in dropped:
        w[i] = np.nan
    tf = np.stack([rx, ry], axis=1) + rng.normal(0.0, R_NOISE_N, (n, 2))
    for i in dropped_template:
        tf[i] = np.nan
    tr = np.arange(0.05, t[-1], 0.1)
    ref_y = np.interp(tr, t, uy) + rng.normal(0, 3e-5, tr.size)
    ref_x = np.interp(tr, t, ux) + rng.normal(0, 3e-5, tr.size)
    k = np.arange(0, n, 20)
    us = {"time_s": t[k], "z_m": np.full(k.size, L - 0.005),
          "deflection_m": np.interp(t[k], t, uy) + rng.normal(0, 5e-5, k.size),
          "sigma_m": np.full(k.size, 1e-4)}
    return TemplateTrial(name, tissue, gap, t, b, roll, w, tf, tr, ref_y, ref_x, us)


def write_template_log(path, trials, *, sensed=True, with_us=True):
    """:func:`_rotation.write_hand_log`'s format-1.1 file, plus each trial's ``template_gap_m``
    and (``sensed``) its ``ft/template_force``."""
    write_hand_log(path, trials, with_us=with_us)
    with h5py.File(path, "a") as f:
        for tr in trials:
            g = f[f"trials/{tr.name}"]
            g.attrs["template_gap_m"] = tr.gap_m
            if sensed:
                g["ft/template_force"] = tr.template_force
    return path
