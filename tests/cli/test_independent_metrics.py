"""Table III against an independent implementation of the paper and of evaluation.md.

The reference below reads the HDF5 file with raw h5py, solves the paper's
models by hand (textbook superposition for the point loads, eq. 13's matrix and
eq. 14 for Model 3) and applies the spec's interpolation and pooling.  It
shares no code with needlefuse.
"""

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import InsertionProtocol, simulate_log, write_log


def _tip_models(fy, mx, b, L, c, ei):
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
    # Model 3: eq. 13, then eq. 14 at z = L
    c11, c12 = b, b / 2
    c21, c22 = b * (-L + b / 2), b / 2 * (-L + b / 3)
    det = c11 * c22 - c12 * c21
    q0 = (c22 * fb - c12 * mb) / det
    q1 = (-c21 * fb + c11 * mb) / det
    d1 = b * (q0 + q1 / 2)
    d2 = b**2 * (q0 / 2 + q1 / 6)
    out["model3"] = (q0 * b**4 / 24 + q1 * b**4 / 120 - d1 / 6 * L**3 - (d2 - d1 * L) / 2 * L**2) / ei
    return out


def _reference_mae(path):
    pooled = {}
    with h5py.File(path, "r") as f:
        nd = f["needle"].attrs
        L, c = float(nd["length_m"]), float(nd["clamp_offset_m"])
        ei = float(nd["flexural_rigidity_nm2"]) if "flexural_rigidity_nm2" in nd else (
            float(nd["youngs_modulus_pa"]) * np.pi / 64 * (float(nd["outer_diameter_m"]) ** 4 - float(nd["inner_diameter_m"]) ** 4)
        )
        for name, tr in f["trials"].items():
            tissue = tr.attrs["tissue"]
            tissue = tissue.decode() if isinstance(tissue, bytes) else str(tissue)
            t = tr["ft/time_s"][...]
            b = tr["ft/depth_m"][...]
            w = tr["ft/wrench"][...]
            tref = tr["reference/tip/time_s"][...]
            uref = tr["reference/tip/deflection_m"][...]
            keep = (tref >= t[0]) & (tref <= t[-1])
            ok = ~np.isnan(w).all(axis=1) & (b >= 0.005)
            est = _tip_models(w[ok, 1], w[ok, 3], b[ok], L, c, ei)
            for model, u in est.items():
                e = np.interp(tref[keep], t[ok], u) - uref[keep]
                pooled.setdefault((tissue, model), []).append(e)
    return {k: float(np.mean(np.abs(np.concatenate(v))) * 1e3) for k, v in pooled.items()}


@pytest.mark.parametrize("tissue", ["gelatin-160", "porcine-loin"])
def test_table3_matches_an_independent_implementation(tmp_path, tissue):
    path = tmp_path / f"{tissue}.h5"
    log = simulate_log(tissue, n_trials=3, seed=21, protocol=InsertionProtocol(final_depth_m=0.09))
    write_log(log, path)
    ref = _reference_mae(path)
    res = CliRunner().invoke(app, ["evaluate", str(path), "--json"])
    assert res.exit_code == 0, res.stderr
    ours = {(r["tissue"], r["model"]): r["mae_mm"] for r in json.loads(res.stdout)["results"]}
    assert set(ours) == set(ref)
    for key, mae in ref.items():
        assert ours[key] == pytest.approx(mae, abs=1e-6), key
