"""identify (Table I), t-tests (Table II), estimate files, --jobs: against hand-built truth."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli.evaluation import TrialErrors, identify_logs
from needlefuse.cli.evaluation._evaluation import _at_depth, _ttests
from needlefuse.data import (
    ExperimentLog,
    ForceTorqueStream,
    Reference,
    ShapeReference,
    TipReference,
    Trial,
    write_log,
)
from needlefuse.model import LoadModel, Needle

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory, simulated_log) -> Path:
    p = tmp_path_factory.mktemp("rep") / "gel.h5"
    write_log(simulated_log("gelatin-194", 3, 5), p)
    return p


def _shape_trial(name, p_true, depth, noise=0.0, seed=0):
    """A trial whose final shape is produced by known loads (order 1 + tip)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, 11)
    ft = ForceTorqueStream(t, np.full(t.size, depth), np.zeros((t.size, 6)))
    z = np.linspace(NEEDLE.length_m - depth + 0.002, NEEDLE.length_m, 12)
    u = LoadModel.polynomial(1, tip_load=True).shape_map(NEEDLE, depth, z) @ p_true
    u = u + rng.normal(0, noise, u.size)
    zs = np.full((2, 14), np.nan)
    us = np.full((2, 14), np.nan)
    zs[1, :12], us[1, :12] = z, u
    zs[0, :3], us[0, :3] = z[:3], 0.0  # an earlier snapshot that must be ignored
    ref = Reference("synthetic", TipReference(t, np.zeros(t.size)),
                    ShapeReference(np.array([0.5, 1.0]), zs, us))
    return Trial(name, "synthetic", ft, reference=ref)


def test_identify_recovers_known_loads_exactly():
    p_true = np.array([-3.0, 12.0, 0.2])
    log = ExperimentLog(NEEDLE, {"a": _shape_trial("a", p_true, 0.12)}, path="mem.h5")
    rep = identify_logs([log], max_order=2)
    fit = next(f for f in rep.fits if f["order"] == 1 and f["tip_load"])
    np.testing.assert_allclose(list(fit["params"].values()), p_true, rtol=1e-6)
    assert fit["depth_mm"] == pytest.approx(120.0)
    assert fit["n_points"] == 12
    row = {(r["order"], r["tip_load"]): r for r in rep.results}
    assert row[(1, True)]["mae_mm"] < 1e-9 and row[(2, True)]["mae_mm"] < 1e-9
    assert row[(0, False)]["mae_mm"] > 0.01  # a uniform load alone cannot bend it so


def test_identify_pools_absolute_residuals_over_trials():
    p_true = np.array([-2.0, 8.0, 0.1])
    trials = {n: _shape_trial(n, p_true, 0.1, noise=1e-4, seed=k) for k, n in enumerate("abc")}
    log = ExperimentLog(NEEDLE, trials, path="mem.h5")
    rep = identify_logs([log], max_order=1)
    model = LoadModel.polynomial(0, tip_load=False)
    resid = []
    for tr in trials.values():
        z, u = tr.reference.shape.z_m[-1][:12], tr.reference.shape.deflection_m[-1][:12]
        g = model.shape_map(NEEDLE, 0.1, z)
        p, *_ = np.linalg.lstsq(g, u, rcond=None)
        resid.append(np.abs(g @ p - u))
    a = np.concatenate(resid) * 1e3
    r = next(r for r in rep.results if r["order"] == 0 and not r["tip_load"])
    assert r["n_trials"] == 3
    assert r["mae_mm"] == pytest.approx(a.mean(), rel=1e-9)
    assert r["std_mm"] == pytest.approx(a.std(), rel=1e-9)


def _errs(depth_mm, meas, est):
    d = np.asarray(depth_mm, float) / 1e3
    return TrialErrors(d * 0, d, np.asarray(meas, float), np.asarray(est, float), None)


def test_value_at_depth_interpolates_the_first_reach():
    e = _errs([10, 10, 20, 30, 30, 25], [1, 2, 3, 5, 9, 9], [0, 0, 1, 2, 2, 2])
    # first reach of each depth: (10, 1, 0), (20, 3, 1), (30, 5, 2); the rest and the retraction are ignored
    assert _at_depth(e, 0.015) == pytest.approx((2.0, 0.5))
    assert _at_depth(e, 0.035) is None
    assert _at_depth(e, 0.005) is None


def test_ttests_match_scipy_on_hand_built_trials():
    rng = np.random.default_rng(0)
    errs = []
    meas_at, est_at = [], []
    for _ in range(6):
        d = np.linspace(10, 140, 200)
        meas = 0.03 * d + rng.normal(0, 0.3)
        est = 0.032 * d + rng.normal(0, 0.3)
        errs.append(_errs(d, meas, est))
        meas_at.append(np.interp(69.0, d, meas))
        est_at.append(np.interp(69.0, d, est))
    rows = _ttests("t", "m", errs, [69.0, 200.0])
    ref = stats.ttest_ind(meas_at, est_at, equal_var=True)
    assert rows[0]["p_value"] == pytest.approx(ref.pvalue, rel=1e-12)
    assert rows[0]["reject"] == (ref.pvalue < 0.05) and rows[0]["n_trials"] == 6
    assert rows[1]["n_trials"] == 0 and rows[1]["p_value"] is None and rows[1]["reject"] is False


def test_evaluate_json_has_ttests_and_depths_option(sim_log):
    res = CliRunner().invoke(
        app, ["evaluate", str(sim_log), "--json", "--models", "model3", "--depths", "20,40"]
    )
    assert res.exit_code == 0, res.stderr
    rep = json.loads(res.stdout)
    assert [t["depth_mm"] for t in rep["ttests"]] == [20.0, 40.0]
    assert all(t["n_trials"] == 3 for t in rep["ttests"])
    res = CliRunner().invoke(app, ["evaluate", str(sim_log), "--depths", "x,1"])
    assert res.exit_code == 2


def test_evaluate_jobs_gives_the_same_results(sim_log, short_log_path):
    args = ["evaluate", str(sim_log), str(short_log_path), "--json", "--models", "model2,kf-us"]
    serial = json.loads(CliRunner().invoke(app, args).stdout)
    parallel = json.loads(CliRunner().invoke(app, args + ["--jobs", "2"]).stdout)
    assert serial["results"] == parallel["results"]
    assert serial["ttests"] == parallel["ttests"]


def test_identify_cli_json(sim_log):
    res = CliRunner().invoke(app, ["identify", str(sim_log), "--max-order", "1", "--json"])
    assert res.exit_code == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["report"] == "needlefuse-identification" and rep["version"] == 1
    keys = {"tissue", "order", "tip_load", "n_trials", "mae_mm", "std_mm"}
    assert all(keys <= set(r) for r in rep["results"]) and len(rep["results"]) == 4
    fkeys = {"file", "trial", "tissue", "order", "tip_load", "depth_mm", "params"}
    assert all(fkeys <= set(f) for f in rep["fits"]) and len(rep["fits"]) == 12
    human = CliRunner().invoke(app, ["identify", str(sim_log)])
    assert human.exit_code == 0 and "Table I" in human.stdout


@pytest.mark.parametrize("model", ["model3", "kf-us"])
def test_estimate_writes_the_documented_layout(sim_log, tmp_path, model):
    out = tmp_path / "res.h5"
    r = CliRunner().invoke(app, ["estimate", str(sim_log), "--model", model, "--out", str(out)])
    assert r.exit_code == 0, r.stderr
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "needlefuse-estimates" and f.attrs["model"] == model
        assert sorted(f["trials"]) == ["trial-000", "trial-001", "trial-002"]
        g = f["trials/trial-000"]
        assert g.attrs["trial"] == "t1" and g.attrs["tissue"] == "gelatin-194"
        n = g["time_s"].shape[0]
        assert g["depth_m"].shape == (n,) and g["tip_m"].shape == (n,)
        assert ("tip_sigma_m" in g) == (model == "kf-us")
        assert g["params"].shape[0] == n and g["params"].shape[1] == len(g.attrs["parameter_names"])
        z = g["final_shape/z_m"][...]
        u = g["final_shape/deflection_m"][...]
        assert z[0] == 0.0 and z[-1] == pytest.approx(0.19)
        assert np.isfinite(u).all() and u[0] == 0.0
        last = np.flatnonzero(np.isfinite(g["tip_m"][...]))[-1]
        assert u[-1] == pytest.approx(g["tip_m"][last], rel=1e-9)
        assert g["tip_m"].attrs["unit"] == "m"
    assert not list(tmp_path.glob("*.tmp"))
    before = out.read_bytes()
    r = CliRunner().invoke(app, ["estimate", str(sim_log), "--model", model, "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.stderr and out.read_bytes() == before
    r = CliRunner().invoke(app, ["estimate", str(sim_log), "--model", model, "--out", str(out), "--force"])
    assert r.exit_code == 0


def test_estimate_bad_input_leaves_no_output(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("x")
    out = tmp_path / "res.h5"
    r = CliRunner().invoke(app, ["estimate", str(bad), "--model", "model3", "--out", str(out)])
    assert r.exit_code == 3 and "bad.h5" in r.stderr and not out.exists()
    r = CliRunner().invoke(app, ["estimate", str(bad), "--model", "nope", "--out", str(out)])
    assert r.exit_code == 2


def test_plot_cli_writes_two_figures_per_tissue(sim_log, tmp_path):
    out = tmp_path / "figs"
    r = CliRunner().invoke(app, ["plot", str(sim_log), "--out", str(out), "--models", "model2,model3"])
    assert r.exit_code == 0, r.stderr
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["gelatin-194-final-shape.png", "gelatin-194-tip-path.png"]
