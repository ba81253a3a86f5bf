"""evaluate / estimate / check on format-1.1 logs (roll with 180-degree flips, x data).

The logs are written by hand with h5py (tests/_rotation.py); the expected
metrics come from an independent implementation: the de-rotation written out
here and the paper's closed forms of tests/_reference.py (neither imports
needlefuse).
"""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest
from _reference import MIN_DEPTH_M, read_needle, text, tip_models
from _rotation import BAD_1_1, hand_trial, mutate, write_hand_log
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli.evaluation import VARIANTS, Variant, evaluate_logs
from needlefuse.model import UnidentifiableError

MODELS = ("model1", "model2", "model3")


@pytest.fixture(scope="module")
def log11(tmp_path_factory):
    d = tmp_path_factory.mktemp("d3")
    trials = [
        hand_trial("g1", "gelatin", seed=1, flips_m=(0.06,), roll0=0.4),
        hand_trial("g2", "gelatin", seed=2, flips_m=(0.045, 0.09), roll0=-1.0),
        hand_trial("p1", "porcine", seed=3, flips_m=(0.07,), roll0=2.0, x_scale=1.6),
        hand_trial("p2", "porcine", seed=4, flips_m=(), roll0=0.9),  # constant roll
    ]
    return write_hand_log(d / "rot.h5", trials)


def _independent(path):
    """Per (tissue, model): mae_mm, rmse_mm, max_abs_mm (y), mae_x_mm, mae_3d_mm."""
    pooled: dict = {}
    with h5py.File(path, "r") as f:
        L, c, ei = read_needle(f)
        for tr in f["trials"].values():
            tissue = text(tr.attrs["tissue"])
            t = tr["ft/time_s"][...]
            b = tr["ft/depth_m"][...]
            w = tr["ft/wrench"][...]
            th = tr["ft/roll_rad"][...] if "roll_rad" in tr["ft"] else np.zeros(t.size)
            # world = R(theta) sensor, for the force pair and the moment pair
            fx = np.cos(th) * w[:, 0] - np.sin(th) * w[:, 1]
            fy = np.sin(th) * w[:, 0] + np.cos(th) * w[:, 1]
            mx = np.cos(th) * w[:, 3] - np.sin(th) * w[:, 4]
            my = np.sin(th) * w[:, 3] + np.cos(th) * w[:, 4]
            tref = tr["reference/tip/time_s"][...]
            uy = tr["reference/tip/deflection_m"][...]
            ux = tr["reference/tip/deflection_x_m"][...]
            keep = (tref >= t[0]) & (tref <= t[-1])
            ok = ~np.isnan(w).all(axis=1) & (b >= MIN_DEPTH_M)
            est_y = tip_models(fy[ok], mx[ok], b[ok], L, c, ei)
            # plane x: F_b = Fx, M_b = -My + c Fx, i.e. the y formulas with (Fx, -My)
            est_x = tip_models(fx[ok], -my[ok], b[ok], L, c, ei)
            for m in MODELS:
                ey = np.interp(tref[keep], t[ok], est_y[m]) - uy[keep]
                ex = np.interp(tref[keep], t[ok], est_x[m]) - ux[keep]
                pooled.setdefault((tissue, m), []).append((ey, ex))
    out = {}
    for k, parts in pooled.items():
        ey = np.concatenate([p[0] for p in parts]) * 1e3
        ex = np.concatenate([p[1] for p in parts]) * 1e3
        out[k] = {
            "mae_mm": np.mean(np.abs(ey)), "rmse_mm": np.sqrt(np.mean(ey**2)),
            "max_abs_mm": np.max(np.abs(ey)), "mae_x_mm": np.mean(np.abs(ex)),
            "mae_3d_mm": np.mean(np.sqrt(ex**2 + ey**2)), "n_samples": ey.size,
        }
    return out


def _evaluate_json(path, models=MODELS, *extra):
    res = CliRunner().invoke(app, ["evaluate", str(path), "--models", ",".join(models), "--json", *extra])
    assert res.exit_code == 0, res.stderr
    return json.loads(res.stdout), res.stderr


def test_closed_forms_match_an_independent_implementation(log11):
    ref = _independent(log11)
    doc, _ = _evaluate_json(log11)
    rows = {(r["tissue"], r["model"]): r for r in doc["results"]}
    assert set(rows) == set(ref)
    for key, want in ref.items():
        got = rows[key]
        assert got["status"] == "ok"
        assert got["n_samples"] == want["n_samples"]
        for k in ("mae_mm", "rmse_mm", "max_abs_mm", "mae_x_mm", "mae_3d_mm"):
            assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-9), (key, k)
    # the estimates are good in both planes, so the comparison is not between two wrong numbers
    for key, r in rows.items():
        assert r["mae_3d_mm"] < 0.5, key
        assert r["mae_3d_mm"] >= max(r["mae_mm"], r["mae_x_mm"]) - 1e-12


def test_ignoring_the_roll_is_far_off(log11, tmp_path):
    """The same log read as if the needle never turned: y errors of millimetres."""
    def strip(f):
        for tr in f["trials"].values():
            del tr["ft/roll_rad"]
    p = mutate(log11, tmp_path / "noroll.h5", strip)
    doc, _ = _evaluate_json(p, ("model3",))
    good, _ = _evaluate_json(log11, ("model3",))
    for bad_row, ok_row in zip(doc["results"], good["results"]):
        assert bad_row["mae_mm"] > 2.5 * ok_row["mae_mm"] and bad_row["mae_mm"] > 0.5, (bad_row, ok_row)


def test_human_table_has_x_and_3d_columns_only_for_x_data(log11):
    r = CliRunner().invoke(app, ["evaluate", str(log11), "--models", "model3"], env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.stderr
    assert "MAE x" in r.stdout and "MAE 3D" in r.stdout
    r0 = CliRunner().invoke(app, ["evaluate", "tests/pins/fixture-v1.0.h5", "--models", "model3"],
                            env={"COLUMNS": "250"})
    assert r0.exit_code == 0, r0.stderr
    assert "MAE x" not in r0.stdout and "3D" not in r0.stdout


@pytest.mark.slow
def test_1_0_rows_have_status_ok_and_no_x_keys():
    doc, _ = _evaluate_json("tests/pins/fixture-v1.0.h5", ("model2", "kf"))
    for r in doc["results"]:
        assert r["status"] == "ok" and "mae_x_mm" not in r and "mae_3d_mm" not in r


@pytest.mark.slow
def test_filters_use_world_frame_loads(log11, tmp_path):
    """The filters de-rotate: kf on the rolled log estimates what it estimates on
    the same loads already in the world frame, and every filter row has x metrics.

    (kf-us is not compared: its tip load turns with the bevel and its biases with
    the sensor, so a log whose roll was removed is a different insertion for it.)"""
    def to_world(f):
        for tr in f["trials"].values():
            w = tr["ft/wrench"][...]
            th = tr["ft/roll_rad"][...]
            out = w.copy()
            out[:, 0] = np.cos(th) * w[:, 0] - np.sin(th) * w[:, 1]
            out[:, 1] = np.sin(th) * w[:, 0] + np.cos(th) * w[:, 1]
            out[:, 3] = np.cos(th) * w[:, 3] - np.sin(th) * w[:, 4]
            out[:, 4] = np.sin(th) * w[:, 3] + np.cos(th) * w[:, 4]
            tr["ft/wrench"][...] = out
            del tr["ft/roll_rad"]
    world = mutate(log11, tmp_path / "world.h5", to_world)
    rolled, err = _evaluate_json(log11, ("model3", "kf", "kf-us"))
    plain, _ = _evaluate_json(world, ("model3", "kf", "kf-us"))
    for a, b in zip(rolled["results"], plain["results"]):
        assert (a["tissue"], a["model"]) == (b["tissue"], b["model"])
        # model3: exact; kf: the F/T noise is measured from sensor-frame samples,
        # whose first differences change a little where the roll changes (the flip)
        rel = {"model3": 1e-9, "kf": 1e-4}.get(a["model"])
        if rel is not None:
            for key in ("mae_mm", "mae_x_mm", "mae_3d_mm"):
                assert a[key] == pytest.approx(b[key], rel=rel), (a["model"], key)
    assert all("mae_x_mm" in r and "mae_3d_mm" in r for r in rolled["results"])
    assert not any("gave no x-plane estimate" in w for w in rolled["warnings"])


@pytest.mark.slow  # three filter variants twice over every trial, then evaluate: ~25 s quiet
def test_filters_take_the_rolled_sensor_frame_data(log11):
    """The kf variants hand the sensor-frame wrench and the roll to the two-plane
    filter (which de-rotates itself: biases and noise stay in the sensor frame) and
    add nothing: the variant is run_filter bit for bit.  Both planes are estimated,
    so the rows carry x and 3D metrics, and the filters beat the closed form in 3D."""
    from needlefuse.data import read_log
    from needlefuse.fusion import VARIANT_CONFIGS, run_filter

    log = read_log(log11)
    for name, base, smooth in (("kf", "kf", False), ("kf-us", "kf-us", False),
                               ("kf-us-smoothed", "kf-us", True)):
        cfg = VARIANT_CONFIGS[base]
        for trial in log.trials.values():
            us = trial.us if cfg.use_ultrasound else None
            want = run_filter(log.needle, trial.ft, us, config=cfg, smooth=smooth, planes=2).estimate
            got = VARIANTS[name].run(log.needle, trial)
            np.testing.assert_array_equal(got.tip_m, want.tip_m)
            np.testing.assert_array_equal(got.tip_x_m, want.tip_x_m)
            np.testing.assert_array_equal(got.tip_sigma_m, want.tip_sigma_m)
    doc, err = _evaluate_json(log11, ("model3", "kf", "kf-us"))
    rows = {(r["tissue"], r["model"]): r for r in doc["results"]}
    for tissue in ("gelatin", "porcine"):
        m3 = rows[(tissue, "model3")]
        for m in ("kf", "kf-us"):
            r = rows[(tissue, m)]
            assert r["status"] == "ok" and r["mae_3d_mm"] < m3["mae_3d_mm"], (tissue, m)
    assert not any("gave no x-plane estimate" in w for w in doc["warnings"])


def test_unidentifiable_row(log11, monkeypatch):
    """A variant that cannot estimate a trial: a status row with null metrics and a reason."""
    def refuse(needle, trial, config=None):
        if trial.tissue == "porcine":
            raise UnidentifiableError("the template sits between clamp and tissue:\nF/T alone cannot tell")
        return VARIANTS["model3"].run(needle, trial)

    monkeypatch.setitem(VARIANTS, "fake", Variant("fake", "refuses porcine", refuse))
    report = evaluate_logs([str(log11)], ["model3", "fake"])
    rows = {(r["tissue"], r["model"]): r for r in report.results}
    bad = rows[("porcine", "fake")]
    assert bad["status"] == "unidentifiable"
    assert bad["reason"] == "the template sits between clamp and tissue: F/T alone cannot tell"
    assert bad["n_trials"] == 2
    for k in ("mae_mm", "rmse_mm", "max_abs_mm", "n_samples", "mae_x_mm", "mae_3d_mm"):
        assert bad[k] is None, k
    assert rows[("gelatin", "fake")]["status"] == "ok"
    assert rows[("gelatin", "fake")]["mae_mm"] == rows[("gelatin", "model3")]["mae_mm"]
    assert not [t for t in report.ttests if t["model"] == "fake" and t["tissue"] == "porcine"]
    assert any("unidentifiable" in w for w in report.warnings)
    # the human table says n/a with the reason, and the command exits 0
    from rich.console import Console

    from needlefuse.cli._render import evaluation_tables

    con = Console(width=250, record=True)
    for t in evaluation_tables(report):
        con.print(t)
    out = con.export_text()
    assert "n/a" in out and "F/T alone cannot tell" in out


@pytest.mark.slow
def test_check_summary_and_rejections(log11, tmp_path):
    r = CliRunner().invoke(app, ["check", str(log11)])
    assert r.exit_code == 0, r.stderr
    assert "format 1.1" in r.stdout and "roll in 4 trials" in r.stdout and "x data in 4 trials" in r.stdout
    r0 = CliRunner().invoke(app, ["check", "tests/pins/fixture-v1.0.h5"])
    assert r0.exit_code == 0 and "roll" not in r0.stdout
    for name, fn, obj, _words in BAD_1_1:
        src = write_hand_log(tmp_path / "one.h5", [hand_trial("t1", "gel", seed=1)])
        p = mutate(src, tmp_path / f"{name}.h5", fn)
        before = hashlib.sha256(p.read_bytes()).hexdigest()
        for cmd in (["check", str(p)], ["evaluate", str(p), "--models", "model3"]):
            res = CliRunner().invoke(app, cmd)
            assert res.exit_code == 3, (name, cmd, res.stdout, res.stderr)
            lines = res.stderr.strip().splitlines()
            assert len(lines) == 1 and obj in lines[0] and str(p) in lines[0], (name, lines)
            assert "Traceback" not in res.stderr
        assert hashlib.sha256(p.read_bytes()).hexdigest() == before


def test_estimate_writes_the_x_plane(log11, tmp_path):
    out = tmp_path / "est.h5"
    r = CliRunner().invoke(app, ["estimate", str(log11), "--model", "model2", "--out", str(out)])
    assert r.exit_code == 0, r.stderr
    with h5py.File(log11, "r") as f:
        L, c, ei = read_needle(f)
        tr = f["trials/g2"]
        w, th, b = tr["ft/wrench"][...], tr["ft/roll_rad"][...], tr["ft/depth_m"][...]
    fx = np.cos(th) * w[:, 0] - np.sin(th) * w[:, 1]
    my = np.sin(th) * w[:, 3] + np.cos(th) * w[:, 4]
    want = tip_models(fx, -my, b, L, c, ei)["model2"]
    with h5py.File(out, "r") as f:
        g = next(g for g in f["trials"].values() if text(g.attrs["trial"]) == "g2")
        tip_x = g["tip_x_m"][...]
        assert g["params_x"].shape == (len(b), 2)
        shape_x = g["final_shape/deflection_x_m"][...]
        assert np.isfinite(shape_x).all()
        # the x shape ends at the x tip of the last sample
        last = int(np.flatnonzero(np.isfinite(tip_x))[-1])
        assert shape_x[-1] == pytest.approx(tip_x[last], rel=1e-9)
    ok = np.isfinite(tip_x)
    np.testing.assert_allclose(tip_x[ok], want[ok], rtol=1e-9, atol=1e-12)
    # a 1.0 log: the results file of before (no x datasets)
    out0 = tmp_path / "est0.h5"
    r = CliRunner().invoke(app, ["estimate", "tests/pins/fixture-v1.0.h5", "-m", "model2", "-o", str(out0)])
    assert r.exit_code == 0, r.stderr
    with h5py.File(out0, "r") as f:
        names = []
        f.visit(names.append)
    assert not [n for n in names if "_x_" in n or n.endswith("_x")]


@pytest.mark.slow
def test_simulated_flips_kf_us_beats_model3():
    """On the simulator (version 3: a bevel tip force the tissue takes up behind the
    tip, which reverses at each flip), two flips: kf-us stays far below Model 3 in 3D,
    with an honest sigma against truth.  With version 2's roll noise it diverged after
    the second flip (1.2-1.4 mm against Model 3's 1.0-1.2) and covered 0.36-0.41."""
    from needlefuse.cli.evaluation import evaluate_logs
    from needlefuse.data import RollSchedule, SensorModel, simulate_log

    log = simulate_log("gelatin-194", n_trials=3, seed=7, sensors=SensorModel(camera_sigma_m=0.0),
                       roll=RollSchedule(flips_m=(0.070, 0.105)))
    rows = {r["model"]: r for r in evaluate_logs([log], ["model3", "kf-us"]).results}
    assert rows["kf-us"]["mae_3d_mm"] < 0.3 * rows["model3"]["mae_3d_mm"]
    assert 0.55 <= rows["kf-us"]["coverage_1sigma"] <= 0.80
