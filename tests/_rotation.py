"""Small format-1.1 logs built by hand (roll with 180-degree flips, x data),
written with plain h5py from the log-format spec, not with needlefuse.

The truth is in the world frame W: per plane a linear distributed load on the
inserted part plus a tip force (so that no paper model is exact), its base
force and moment by the beam integrals below, then the world wrench rotated
into the sensor frame by the roll schedule.  Reference tips are the exact
tip deflection of that load (plus a little noise).  Nothing here calls
needlefuse, so the logs can check the reader and the evaluation.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np

L, C, EI = 0.19, 0.05275, 0.0207
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)  # exact for degree <= 11


def _integral(f, lo, hi):
    """Integral of f over [lo, hi] per row (lo, hi arrays), Gauss-Legendre."""
    half = (hi - lo) / 2.0
    mid = (hi + lo) / 2.0
    s = mid[:, None] + half[:, None] * _GL_X[None, :]
    return half * (f(s) * _GL_W[None, :]).sum(axis=1)


def influence(s):
    """Cantilever tip deflection times EI for a unit lateral force at s: s^2 (3L - s) / 6."""
    return s * s * (3 * L - s) / 6.0


@dataclasses.dataclass
class HandTrial:
    name: str
    tissue: str
    time_s: np.ndarray
    depth_m: np.ndarray
    roll_rad: np.ndarray
    wrench: np.ndarray          # sensor frame, what the file holds
    tip_y_m: np.ndarray         # true tip deflection at every ft sample (W)
    tip_x_m: np.ndarray
    ref_time_s: np.ndarray
    ref_y_m: np.ndarray
    ref_x_m: np.ndarray
    us: dict | None = None


def _plane(b, q0, q1, tip):
    """(F_b, M_b, tip deflection) of q(s) = q0 + q1 (s - a)/b on [a, L] plus ``tip`` at L."""
    a = L - b
    q = lambda s, a=a, b=b: q0[:, None] + q1[:, None] * (s - a[:, None]) / b[:, None]  # noqa: E731
    f = _integral(q, a, np.full_like(a, L)) + tip
    m = -(_integral(lambda s: q(s) * s, a, np.full_like(a, L)) + tip * L)
    u = (_integral(lambda s: q(s) * influence(s), a, np.full_like(a, L))
         + tip * influence(np.full_like(a, L))) / EI
    return f, m, u


def hand_trial(name, tissue, *, seed, flips_m=(0.06,), roll0=0.4, n=700, final_depth=0.12,
               noise=True, x_scale=1.0, dropped=(11, 300)):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    b = np.linspace(0.01, final_depth, n)
    roll = np.full(n, roll0)
    for d in flips_m:  # a 180-degree flip over ~10 samples, at depth d
        k = int(np.searchsorted(b, d))
        ramp = np.clip((np.arange(n) - k) / 10.0, 0.0, 1.0)
        roll = roll + np.pi * ramp
    scale = b / final_depth
    fy, my, uy = _plane(b, -0.8 * scale, 1.8 * scale, 0.003 * scale)
    fx, mx_, ux = _plane(b, x_scale * 0.5 * scale, -x_scale * 0.7 * scale, -x_scale * 0.002 * scale)
    # world wrench from the base loads: F_b,y = Fy, M_b,y = Mx + c Fy; F_b,x = Fx, M_b,x = -My + c Fx
    w_world = np.zeros((n, 6))
    w_world[:, 0] = fx
    w_world[:, 1] = fy
    w_world[:, 2] = -0.3 * scale
    w_world[:, 3] = my - C * fy
    w_world[:, 4] = -(mx_ - C * fx)
    w_world[:, 5] = 1e-4
    # sensor frame: R(theta)^T applied to the lateral pairs
    ct, st = np.cos(roll), np.sin(roll)
    w = w_world.copy()
    w[:, 0] = ct * w_world[:, 0] + st * w_world[:, 1]
    w[:, 1] = -st * w_world[:, 0] + ct * w_world[:, 1]
    w[:, 3] = ct * w_world[:, 3] + st * w_world[:, 4]
    w[:, 4] = -st * w_world[:, 3] + ct * w_world[:, 4]
    if noise:
        w[:, :3] += rng.normal(0.0, 0.004, (n, 3))
        w[:, 3:] += rng.normal(0.0, 2e-4, (n, 3))
    for i in dropped:
        w[i] = np.nan
    tr = np.arange(0.05, t[-1] + 0.5, 0.1)  # the last ones lie beyond the ft span
    ref_y = np.interp(tr, t, uy) + (rng.normal(0, 3e-5, tr.size) if noise else 0.0)
    ref_x = np.interp(tr, t, ux) + (rng.normal(0, 3e-5, tr.size) if noise else 0.0)
    k = np.arange(0, n, 25)
    us_x = np.interp(t[k], t, ux)
    us_x[::3] = np.nan  # only y detected there
    us = {"time_s": t[k], "z_m": np.full(k.size, L - 0.005), "deflection_m": np.interp(t[k], t, uy),
          "deflection_x_m": us_x, "sigma_m": np.full(k.size, 1e-4)}
    return HandTrial(name, tissue, t, b, roll, w, uy, ux, tr, ref_y, ref_x, us)


def write_hand_log(path, trials, *, version="1.1", with_x_ref=True, with_roll=True, with_us=True):
    """The trials as a format-1.1 file (plain h5py)."""
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = version
        g = f.create_group("needle")
        g.attrs["length_m"] = L
        g.attrs["clamp_offset_m"] = C
        g.attrs["flexural_rigidity_nm2"] = EI
        ts = f.create_group("trials")
        for tr in trials:
            g = ts.create_group(tr.name)
            g.attrs["tissue"] = tr.tissue
            g["ft/time_s"] = tr.time_s
            g["ft/depth_m"] = tr.depth_m
            g["ft/wrench"] = tr.wrench
            if with_roll:
                g["ft/roll_rad"] = tr.roll_rad
            if with_us and tr.us is not None:
                for k, v in tr.us.items():
                    g[f"us/{k}"] = v
            ref = g.create_group("reference")
            ref.attrs["source"] = "camera"
            ref["tip/time_s"] = tr.ref_time_s
            ref["tip/deflection_m"] = tr.ref_y_m
            if with_x_ref:
                ref["tip/deflection_x_m"] = tr.ref_x_m
    return path


def mutate(src, dst, fn):
    """Copy the file ``src`` to ``dst`` and apply ``fn(h5py.File)`` to the copy."""
    import shutil

    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)
    return dst


def _partly_nan_rows():
    rows = np.zeros((700, 2))
    rows[3] = [np.nan, 1.0]
    return rows


def _replace(f, path, data, **attrs):
    del f[path]
    f[path] = data
    for k, v in attrs.items():
        f[path].attrs[k] = v


#: Bad 1.1 files: (id, mutation of a valid hand log with trial t1,
#: object named in the message, words of the problem)
BAD_1_1 = [
    ("roll-nan", lambda f: f["trials/t1/ft/roll_rad"].__setitem__(5, np.nan),
     "/trials/t1/ft/roll_rad", "non-finite"),
    ("roll-inf", lambda f: f["trials/t1/ft/roll_rad"].__setitem__(0, np.inf),
     "/trials/t1/ft/roll_rad", "non-finite"),
    ("roll-length", lambda f: _replace(f, "trials/t1/ft/roll_rad", np.zeros(7)),
     "/trials/t1/ft/roll_rad", "disagrees"),
    ("roll-2d", lambda f: _replace(f, "trials/t1/ft/roll_rad", np.zeros((700, 2))),
     "/trials/t1/ft/roll_rad", "expected shape"),
    ("roll-degrees", lambda f: f["trials/t1/ft/roll_rad"].attrs.__setitem__("unit", "deg"),
     "/trials/t1/ft/roll_rad", "unit"),
    ("template-without-gap", lambda f: f.__setitem__("trials/t1/ft/template_force", np.zeros((700, 2))),
     "/trials/t1/ft/template_force", "template_gap_m"),
    ("template-shape", lambda f: (f["trials/t1"].attrs.__setitem__("template_gap_m", 0.02),
                                  f.__setitem__("trials/t1/ft/template_force", np.zeros((700, 3)))),
     "/trials/t1/ft/template_force", "expected shape"),
    ("template-length", lambda f: (f["trials/t1"].attrs.__setitem__("template_gap_m", 0.02),
                                   f.__setitem__("trials/t1/ft/template_force", np.zeros((699, 2)))),
     "/trials/t1/ft/template_force", "disagrees"),
    ("template-partly-nan", lambda f: (f["trials/t1"].attrs.__setitem__("template_gap_m", 0.02),
                                       f.__setitem__("trials/t1/ft/template_force", _partly_nan_rows())),
     "/trials/t1/ft/template_force", "row 3 is partly non-finite"),
    ("template-inf-row", lambda f: (f["trials/t1"].attrs.__setitem__("template_gap_m", 0.02),
                                    f.__setitem__("trials/t1/ft/template_force",
                                                  np.array([[np.inf, np.inf]] + [[0.0, 0.0]] * 699))),
     "/trials/t1/ft/template_force", "row 0 is partly non-finite"),
    ("gap-negative", lambda f: f["trials/t1"].attrs.__setitem__("template_gap_m", -0.001),
     "/trials/t1", "template_gap_m"),
    ("gap-nan", lambda f: f["trials/t1"].attrs.__setitem__("template_gap_m", np.nan),
     "/trials/t1", "template_gap_m"),
    ("gap-inf", lambda f: f["trials/t1"].attrs.__setitem__("template_gap_m", np.inf),
     "/trials/t1", "template_gap_m"),
    ("gap-text", lambda f: f["trials/t1"].attrs.__setitem__("template_gap_m", "20 mm"),
     "/trials/t1", "template_gap_m"),
    ("us-x-length", lambda f: _replace(f, "trials/t1/us/deflection_x_m", np.zeros(3)),
     "/trials/t1/us/deflection_x_m", "disagrees"),
    ("us-x-inf", lambda f: f["trials/t1/us/deflection_x_m"].__setitem__(1, -np.inf),
     "/trials/t1/us/deflection_x_m", "non-finite"),
    ("tip-x-length", lambda f: _replace(f, "trials/t1/reference/tip/deflection_x_m", np.zeros(4)),
     "/trials/t1/reference/tip/deflection_x_m", "disagrees"),
    ("tip-x-nan", lambda f: f["trials/t1/reference/tip/deflection_x_m"].__setitem__(2, np.nan),
     "/trials/t1/reference/tip/deflection_x_m", "non-finite"),
    ("shape-x-shape", lambda f: (f.__setitem__("trials/t1/reference/shape/time_s", [1.0, 2.0]),
                                 f.__setitem__("trials/t1/reference/shape/z_m", np.ones((2, 4))),
                                 f.__setitem__("trials/t1/reference/shape/deflection_m", np.zeros((2, 4))),
                                 f.__setitem__("trials/t1/reference/shape/deflection_x_m", np.zeros((2, 5)))),
     "/trials/t1/reference/shape/deflection_x_m", "disagrees"),
]
