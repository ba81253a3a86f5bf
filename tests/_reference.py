"""Independent reference implementations shared by several tests.

Written from the paper (Lehmann et al. 2016) and the specs in docs/, with
raw h5py and numpy only: nothing here imports needlefuse, so a test that
compares needlefuse with these functions compares two implementations.
"""

from __future__ import annotations

import h5py
import numpy as np

#: Below this inserted length needlefuse gives no closed-form estimate (evaluation.md).
MIN_DEPTH_M = 0.005


def text(v: object) -> str:
    """An HDF5 string attribute as ``str`` (h5py may return bytes)."""
    return v.decode() if isinstance(v, bytes) else str(v)


def read_needle(f: h5py.File) -> tuple[float, float, float]:
    """``(L, c, EI)`` from a log's ``/needle`` attributes (EI from E and the diameters if absent)."""
    nd = f["needle"].attrs
    L = float(nd["length_m"])
    c = float(nd["clamp_offset_m"])
    if "flexural_rigidity_nm2" in nd:
        ei = float(nd["flexural_rigidity_nm2"])
    else:
        do, di = float(nd["outer_diameter_m"]), float(nd["inner_diameter_m"])
        ei = float(nd["youngs_modulus_pa"]) * np.pi / 64.0 * (do**4 - di**4)
    return L, c, ei


def model3_tip(fy, mx, b, L, c, ei):
    """Model 3: eq. 13 inverted on ``[F_b, M_b]``, then eq. 14 at ``z = L`` (vectorised)."""
    fb = fy
    mb = mx + c * fy
    c11, c12 = b, b / 2
    c21, c22 = b * (-L + b / 2), b / 2 * (-L + b / 3)
    det = c11 * c22 - c12 * c21
    q0 = (c22 * fb - c12 * mb) / det
    q1 = (-c21 * fb + c11 * mb) / det
    d1 = b * (q0 + q1 / 2)
    d2 = b**2 * (q0 / 2 + q1 / 6)
    # <L - a> = b at the tip
    return (q0 * b**4 / 24 + q1 * b**4 / 120 - d1 / 6 * L**3 - (d2 - d1 * L) / 2 * L**2) / ei


def tip_models(fy, mx, b, L, c, ei) -> dict:
    """Tip deflection of the paper's Models 1-3 from the sensor's ``F_y``, ``M_x`` (superposition)."""
    fb = fy
    mb = mx + c * fy
    a = L - b
    out = {}
    # Model 1: F_q at the centroid p = a + b/2 and F_t at L:
    #   F_b = F_q + F_t,  M_b = -(F_q p + F_t L)
    p = a + b / 2
    ft = -(mb + fb * p) / (L - p)
    fq = fb - ft
    out["model1"] = fq * p**2 * (3 * L - p) / (6 * ei) + ft * L**3 / (3 * ei)
    # Model 2: uniform q on (a, L] and F_t:  F_b = q b + F_t,  M_b = -(q b (a + b/2) + F_t L)
    q = (-mb - fb * L) / (b * (a + b / 2) - b * L)
    ft = fb - q * b
    uniform_tip = q / (24 * ei) * (3 * L**4 - 4 * a**3 * L + a**4)
    out["model2"] = uniform_tip + ft * L**3 / (3 * ei)
    out["model3"] = model3_tip(fy, mx, b, L, c, ei)
    return out


def spring_k(truth, b, s):
    """The simulator's spring stiffness as docs/simulator.md states it: ``k(s)``, ramped from 0
    at the tip over the preset's closure length (written out here, not the code's); ``truth`` is
    a simulated trial's truth (its ``tissue``), ``b`` the inserted length, ``s`` positions."""
    k = truth.tissue.stiffness_n_per_m2(s)
    ell = truth.tissue.preset.closure_length_m
    return k if ell == 0 else k * np.clip((b - s) / ell, 0.0, 1.0)
