"""evaluate / estimate on hand-written template logs (format 1.1, grid template).

The logs (tests/_template_logs.py) are built with plain h5py from independent
closed-form mechanics: per plane a linear distributed tissue load plus a tip force, the
template a point load at z_g = L - b - gap whose reaction keeps the needle in
the hole (u(z_g) = 0, from the beam integrals below), the base wrench from
statics, the reference tip the exact deflection.  Expected metrics come from
an independent implementation of the spec: the template force taken out of
the base loads by hand, the paper's closed forms of tests/_reference.py, the
template's own bending added (none of this imports needlefuse).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from _reference import MIN_DEPTH_M, read_needle, text, tip_models
from _rotation import L, mutate
from _template_logs import template_trial, write_template_log
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli.evaluation import VARIANTS, evaluate_logs
from needlefuse.data import read_log

MODELS = ("model1", "model2", "model3")


@pytest.fixture(scope="module")
def tlog(tmp_path_factory):
    d = tmp_path_factory.mktemp("tpl")
    trials = [
        template_trial("g1", "gelatin", seed=1),
        template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07),
        # gap 60 mm to depth 150 mm: z_g reaches 0 at b = 130 mm, the template stops acting
        template_trial("g3", "gelatin", seed=3, gap=0.06, final_depth=0.15,
                       dropped_template=(50, 550)),
    ]
    return write_template_log(d / "tpl.h5", trials)


def _independent(path, *, ignore_template=False):
    """Per (tissue, model): mae_mm, mae_x_mm, mae_3d_mm, n_samples, and per trial the tips."""
    pooled: dict = {}
    tips: dict = {}
    with h5py.File(path, "r") as f:
        L_, c, ei = read_needle(f)
        for name, tr in f["trials"].items():
            tissue = text(tr.attrs["tissue"])
            t, b, w = tr["ft/time_s"][...], tr["ft/depth_m"][...], tr["ft/wrench"][...]
            th = tr["ft/roll_rad"][...]
            fx = np.cos(th) * w[:, 0] - np.sin(th) * w[:, 1]
            fy = np.sin(th) * w[:, 0] + np.cos(th) * w[:, 1]
            mx = np.cos(th) * w[:, 3] - np.sin(th) * w[:, 4]
            my = np.sin(th) * w[:, 3] + np.cos(th) * w[:, 4]
            # per plane (F_b, M_b) of the spec
            loads = {"y": (fy, mx + c * fy), "x": (fx, -my + c * fx)}
            ok = ~np.isnan(w).all(axis=1) & (b >= MIN_DEPTH_M)
            tip_r = {"y": 0.0, "x": 0.0}
            if not ignore_template:
                zg = L_ - b - float(tr.attrs["template_gap_m"])
                act = zg > 0
                tf = tr["ft/template_force"][...]
                ok &= ~(act & np.isnan(tf).any(axis=1))
                for plane, col in (("y", 1), ("x", 0)):
                    r = np.where(act, np.nan_to_num(tf[:, col]), 0.0)
                    z = np.where(act, zg, 0.0)
                    fb, mb = loads[plane]
                    loads[plane] = (fb - r, mb + r * z)  # the tissue's own base loads
                    tip_r[plane] = r * z * z * (3 * L_ - z) / (6 * ei)
            est = {}
            for plane in ("y", "x"):
                fb, mb = loads[plane]
                m = tip_models(fb[ok], (mb - c * fb)[ok], b[ok], L_, c, ei)
                r_tip = tip_r[plane][ok] if np.ndim(tip_r[plane]) else 0.0
                est[plane] = {k: v + r_tip for k, v in m.items()}
            tips[name] = (ok, est)
            tref = tr["reference/tip/time_s"][...]
            keep = (tref >= t[0]) & (tref <= t[-1])
            for k in MODELS:
                ey = np.interp(tref[keep], t[ok], est["y"][k]) - tr["reference/tip/deflection_m"][...][keep]
                ex = np.interp(tref[keep], t[ok], est["x"][k]) - tr["reference/tip/deflection_x_m"][...][keep]
                pooled.setdefault((tissue, k), []).append((ey, ex))
    out = {}
    for key, parts in pooled.items():
        ey = np.concatenate([p[0] for p in parts]) * 1e3
        ex = np.concatenate([p[1] for p in parts]) * 1e3
        out[key] = {"mae_mm": np.mean(np.abs(ey)), "mae_x_mm": np.mean(np.abs(ex)),
                    "mae_3d_mm": np.mean(np.hypot(ex, ey)), "n_samples": ey.size}
    return out, tips


def _evaluate(path, models=MODELS):
    res = CliRunner().invoke(app, ["evaluate", str(path), "--models", ",".join(models), "--json"])
    assert res.exit_code == 0, res.stderr
    return {(r["tissue"], r["model"]): r for r in json.loads(res.stdout)["results"]}


def test_template_moves_toward_the_clamp_and_stops(tlog):
    """The fixture really exercises the template: big reactions, and a trial where it stops acting."""
    with h5py.File(tlog, "r") as f:
        tf = f["trials/g1/ft/template_force"][...]
        assert np.nanmax(np.abs(tf)) > 0.1
        b3 = f["trials/g3/ft/depth_m"][...]
        assert (L - b3 - 0.06 <= 0).sum() > 50 and (L - b3 - 0.06 > 0).sum() > 50


def test_closed_forms_match_an_independent_implementation(tlog):
    want, _ = _independent(tlog)
    rows = _evaluate(tlog)
    for key, ref in want.items():
        got = rows[key]
        assert got["status"] == "ok"
        assert got["n_samples"] == ref["n_samples"]
        for k in ("mae_mm", "mae_x_mm", "mae_3d_mm"):
            assert got[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-9), (key, k)
    # the comparison is not between two wrong numbers: read as a free cantilever
    # (template ignored) model3 is several times worse
    free, _ = _independent(tlog, ignore_template=True)
    m3 = rows[("gelatin", "model3")]
    assert m3["mae_mm"] < 0.3 and m3["mae_3d_mm"] < 0.45
    assert free[("gelatin", "model3")]["mae_3d_mm"] > 2 * m3["mae_3d_mm"]


def test_per_sample_tips_and_dropped_template_rows(tlog):
    """Every sample's tip (both planes) as the independent implementation; a
    dropped template row while z_g > 0 has no estimate."""
    _, tips = _independent(tlog)
    log = read_log(tlog)
    for name, (ok, est) in tips.items():
        trial = log.trials[name]
        for k in MODELS:
            e = VARIANTS[k].run(log.needle, trial)
            np.testing.assert_allclose(e.tip_m[ok], est["y"][k], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(e.tip_x_m[ok], est["x"][k], rtol=1e-9, atol=1e-12)
            assert np.isnan(e.tip_m[~ok]).all()
    g3 = log.trials["g3"]
    e = VARIANTS["model3"].run(log.needle, g3)
    act = L - g3.ft.depth_m - 0.06 > 0
    assert not act[550] and np.isfinite(e.tip_m[550])  # dropped where it no longer acts
    assert act[50] and np.isnan(e.tip_m[50])


def test_without_template_force_rows_are_unidentifiable(tlog, tmp_path):
    def strip(f):
        for tr in f["trials"].values():
            del tr["ft/template_force"]
    p = mutate(tlog, tmp_path / "unsensed.h5", strip)
    res = CliRunner().invoke(app, ["evaluate", str(p), "--models", "model1,model2,model3,kf,kf-us",
                                   "--json"])
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    rows = {r["model"]: r for r in doc["results"]}
    for m in ("model1", "model2", "model3", "kf"):
        r = rows[m]
        assert r["status"] == "unidentifiable", m
        assert "template" in r["reason"] and "ultrasound" in r["reason"]
        for k in ("mae_mm", "rmse_mm", "max_abs_mm", "n_samples", "mae_x_mm", "mae_3d_mm"):
            assert r[k] is None, (m, k)
    assert rows["kf"]["coverage_1sigma"] is None
    # kf-us: the template reaction is a filter state, resolved by ultrasound
    # beyond the template (tests/fusion/test_template.py checks its accuracy)
    assert rows["kf-us"]["status"] == "ok" and not rows["kf-us"].get("reason")
    assert rows["kf-us"]["mae_mm"] is not None and rows["kf-us"]["coverage_1sigma"] is not None
    # the human table: n/a and the reason, exit 0
    r = CliRunner().invoke(app, ["evaluate", str(p), "--models", "model3"], env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.stderr
    assert "n/a" in r.stdout and "template" in r.stdout


def test_a_template_that_never_reaches_the_free_needle_changes_nothing(tmp_path):
    """gap 0.2 m > L: z_g <= 0 throughout, so no force is needed and the rows are those
    of the same log without a template."""
    tr = template_trial("g1", "gelatin", seed=5, gap=0.2, dropped_template=())
    p = write_template_log(tmp_path / "far.h5", [tr], sensed=False)
    p0 = mutate(p, tmp_path / "none.h5", lambda f: f["trials/g1"].attrs.__delitem__("template_gap_m"))
    a = evaluate_logs([str(p)], ["model3", "kf"]).results
    b = evaluate_logs([str(p0)], ["model3", "kf"]).results
    for ra, rb in zip(a, b):
        assert ra["status"] == "ok" and ra["mae_mm"] == rb["mae_mm"]


# kf with the sensed template as a known load: tests/fusion/test_template.py
# (test_a_tight_sensed_force_is_the_known_load_of_the_closed_forms, and filterpy
# with the template rows)


def test_kf_no_worse_than_model3_and_kf_us_runs(tlog):
    rows = _evaluate(tlog, ("model3", "kf", "kf-us"))
    m3, kf, kfus = (rows[("gelatin", m)] for m in ("model3", "kf", "kf-us"))
    assert kf["status"] == "ok" and kfus["status"] == "ok"
    assert kf["mae_mm"] <= 1.05 * m3["mae_mm"]
    assert kfus["mae_mm"] < m3["mae_mm"]


def test_estimate_records_the_template(tlog, tmp_path):
    out = tmp_path / "est.h5"
    r = CliRunner().invoke(app, ["estimate", str(tlog), "-m", "model3", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    with h5py.File(tlog, "r") as f:
        tf = f["trials/g1/ft/template_force"][...]
        b = f["trials/g1/ft/depth_m"][...]
    with h5py.File(out, "r") as f:
        g = next(g for g in f["trials"].values() if text(g.attrs["trial"]) == "g1")
        assert text(g.attrs["status"]) == "ok"
        np.testing.assert_array_equal(g["template_force"][...], tf)
        assert text(g["template_force"].attrs["source"]) == "measured"
        zg = g["template_position_m"][...]
        np.testing.assert_allclose(zg, L - b - 0.02, rtol=1e-12)
        shape, z = g["final_shape/deflection_m"][...], g["final_shape/z_m"][...]
        zg_end = g["final_shape"].attrs["template_position_m"]
        last = int(np.flatnonzero(np.isfinite(g["tip_m"][...]))[-1])
        assert zg_end == pytest.approx(zg[last])
        assert shape[-1] == pytest.approx(g["tip_m"][last], rel=1e-9)
        # the physics of the log: the needle passes through the hole, u(z_g) ~ 0
        # (up to the estimate's error), while the tip is millimetres off the axis
        u_g = np.interp(zg_end, z, shape)
        assert abs(u_g) < 0.1e-3 and abs(shape[-1]) > 1e-3


def test_estimate_without_template_force(tlog, tmp_path):
    def strip(f):
        for tr in f["trials"].values():
            del tr["ft/template_force"]
    p = mutate(tlog, tmp_path / "unsensed.h5", strip)
    out = tmp_path / "est.h5"
    r = CliRunner().invoke(app, ["estimate", str(p), "-m", "model3", "-o", str(out)])
    assert r.exit_code == 0, r.stderr
    assert "unidentifiable" in r.stderr and r.stderr.count("\n") == 3  # one line per trial
    with h5py.File(out, "r") as f:
        for g in f["trials"].values():
            assert text(g.attrs["status"]) == "unidentifiable" and "template" in text(g.attrs["reason"])
            assert "tip_m" not in g and g["depth_m"].shape == (600,)
