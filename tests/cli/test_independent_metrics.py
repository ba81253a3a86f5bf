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
from _reference import MIN_DEPTH_M, read_needle, text, tip_models
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import InsertionProtocol, simulate_log, write_log


def _reference_mae(path):
    pooled = {}
    with h5py.File(path, "r") as f:
        L, c, ei = read_needle(f)
        for tr in f["trials"].values():
            tissue = text(tr.attrs["tissue"])
            t = tr["ft/time_s"][...]
            b = tr["ft/depth_m"][...]
            w = tr["ft/wrench"][...]
            tref = tr["reference/tip/time_s"][...]
            uref = tr["reference/tip/deflection_m"][...]
            keep = (tref >= t[0]) & (tref <= t[-1])
            ok = ~np.isnan(w).all(axis=1) & (b >= MIN_DEPTH_M)
            est = tip_models(w[ok, 1], w[ok, 3], b[ok], L, c, ei)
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
