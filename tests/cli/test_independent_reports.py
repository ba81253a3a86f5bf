"""Tables I and II against an independent implementation of evaluation.md.

The reference below reads the HDF5 files with raw h5py and implements, from
``evaluation.md``, ``log-format-v1.md`` and the seed paper's eq. 11 / eq. 13
only (it shares no code with needlefuse):

* ``identify``: last reference shape snapshot per trial, depth at its time
  (ft depth linearly interpolated), linear least squares on eq. 11 for
  ``m = 0..max_order`` with and without the tip load, per-tissue mean and
  (population) standard deviation of the pooled absolute residuals in mm;
* the Table II t-tests: reference tip samples inside the ft time range, Model 3
  (eq. 13 inverted on ``[F_b, M_b]``, eq. 11 at ``z = L``) per ft sample,
  interpolation in time, then in depth, ``scipy.stats.ttest_ind`` with equal
  variances across the trials of a tissue.

needlefuse is only used to simulate the logs and to run the CLI.  One test
uses a log written here with raw h5py from the format spec, with a known load,
so that exact recovery is checked on a file needlefuse did not write.
"""

import dataclasses
import json
from math import prod
from pathlib import Path

import h5py
import numpy as np
import pytest
from _reference import MIN_DEPTH_M, read_needle, text, tip_models
from scipy import stats
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import ExperimentLog, InsertionProtocol, simulate_log, write_log

DEPTHS_MM = (30.0, 60.0, 90.0)


# ----------------------------------------------------------------------------
# independent reference implementation
# ----------------------------------------------------------------------------


def _read(path):
    """Needle constants and per-trial arrays straight from the HDF5 file."""
    with h5py.File(path, "r") as f:
        L, c, ei = read_needle(f)
        trials = []
        for name, g in f["trials"].items():
            tr = {"file": str(path), "name": name, "tissue": text(g.attrs["tissue"])}
            for key in ("ft/time_s", "ft/depth_m", "ft/wrench"):
                tr[key] = g[key][...]
            ref = g["reference"]
            for key in ("tip/time_s", "tip/deflection_m", "shape/time_s", "shape/z_m", "shape/deflection_m"):
                tr["ref/" + key] = ref[key][...] if key in ref else None
            trials.append(tr)
    return L, c, ei, trials


def _basis(z, b, L, ei, order, tip_load):
    """Columns of eq. 11: u(z) = A @ [q_0..q_m, (F_t)] for inserted length b."""
    z = np.asarray(z, dtype=float)
    a = L - b
    za = np.maximum(z - a, 0.0)
    cols = []
    for i in range(order + 1):
        d1 = b / (i + 1)  # d1 per unit q_i
        d2 = b**2 / ((i + 1) * (i + 2))  # d2 per unit q_i
        col = (za ** (i + 4) / (b**i * prod(i + j for j in range(1, 5)))
               - d1 / 6 * z**3 - 0.5 * (d2 - d1 * L) * z**2)
        cols.append(col / ei)
    if tip_load:
        cols.append(z**2 * (3 * L - z) / 6 / ei)
    return np.column_stack(cols)


def _ref_identify(paths, max_order):
    pooled, fits = {}, {}
    tissue_trials = {}
    for path in paths:
        L, _, ei, trials = _read(path)
        for tr in trials:
            ts = tr["ref/shape/time_s"]
            k = int(np.argmax(ts))
            t_snap = float(ts[k])
            z = np.atleast_1d(tr["ref/shape/z_m"][k])
            u = np.atleast_1d(tr["ref/shape/deflection_m"][k])
            ok = np.isfinite(z) & np.isfinite(u)
            z, u = z[ok], u[ok]
            b = float(np.interp(t_snap, tr["ft/time_s"], tr["ft/depth_m"]))
            tissue_trials.setdefault(tr["tissue"], set()).add((tr["file"], tr["name"]))
            for m in range(max_order + 1):
                for tip in (True, False):
                    A = _basis(z, b, L, ei, m, tip)
                    p, *_ = np.linalg.lstsq(A, u, rcond=None)
                    r = A @ p - u
                    scale = np.linalg.norm(A, axis=0)
                    cond = np.linalg.cond(A / scale)
                    pooled.setdefault((tr["tissue"], m, tip), []).append(np.abs(r) * 1e3)
                    fits[(tr["file"], tr["name"], m, tip)] = {
                        "tissue": tr["tissue"],
                        "depth_mm": b * 1e3,
                        "params": p,
                        "cond": cond,
                        "n_points": int(z.size),
                        "mae_mm": float(np.mean(np.abs(r)) * 1e3),
                    }
    rows = {}
    for (tissue, m, tip), res in pooled.items():
        allr = np.concatenate(res)
        rows[(tissue, m, tip)] = {
            "n_trials": len(tissue_trials[tissue]),
            "n_points": int(allr.size),
            "mae_mm": float(np.mean(allr)),
            "std_mm": float(np.std(allr)),
        }
    return rows, fits


def _ref_ttests(paths, depths_mm, model="model3"):
    per = {}  # (tissue, depth) -> ([measured], [estimated])
    for path in paths:
        L, c, ei, trials = _read(path)
        for tr in trials:
            t, b, w = tr["ft/time_s"], tr["ft/depth_m"], tr["ft/wrench"]
            ok = ~np.isnan(w).all(axis=1) & (b >= MIN_DEPTH_M)
            uhat = tip_models(w[ok, 1], w[ok, 3], b[ok], L, c, ei)[model]
            tref = tr["ref/tip/time_s"]
            uref = tr["ref/tip/deflection_m"]
            keep = (tref >= t[0]) & (tref <= t[-1])
            tj, uj = tref[keep], uref[keep]
            est_j = np.interp(tj, t[ok], uhat)
            dep_j = np.interp(tj, t, b)
            for d in depths_mm:
                dm = d / 1e3
                if not (dep_j.min() <= dm <= dep_j.max()):
                    continue  # never reached: left out for this trial
                meas = float(np.interp(dm, dep_j, uj))
                est = float(np.interp(dm, dep_j, est_j))
                lst = per.setdefault((tr["tissue"], d), ([], []))
                lst[0].append(meas)
                lst[1].append(est)
    out = {}
    for (tissue, d), (meas, est) in per.items():
        res = stats.ttest_ind(meas, est, equal_var=True)
        out[(tissue, d)] = {
            "n_trials": len(meas),
            "p_value": float(res.pvalue),
            "reject": bool(res.pvalue < 0.05),
            "measured_mean_mm": float(np.mean(meas) * 1e3),
            "estimated_mean_mm": float(np.mean(est) * 1e3),
        }
    return out


# ----------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------


def _close_mm(got, want):
    return abs(got - want) <= max(1e-3, 0.02 * abs(want))


def _run(args):
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (res.stdout, getattr(res, "stderr", ""), res.exception)
    return json.loads(res.stdout)


def _check_identify(paths, max_order=2):
    rep = _run(["identify", *map(str, paths), "--max-order", str(max_order), "--json"])
    assert rep["report"] == "needlefuse-identification" and rep["version"] == 1
    rows, fits = _ref_identify(paths, max_order)

    got = {(r["tissue"], r["order"], r["tip_load"]): r for r in rep["results"]}
    assert set(got) == set(rows)
    for key, want in rows.items():
        r = got[key]
        assert r["n_trials"] == want["n_trials"], key
        if "n_points" in r:
            assert r["n_points"] == want["n_points"], key
        assert _close_mm(r["mae_mm"], want["mae_mm"]), (key, r["mae_mm"], want["mae_mm"])
        assert _close_mm(r["std_mm"], want["std_mm"]), (key, r["std_mm"], want["std_mm"])

    gfits = {}
    for f in rep["fits"]:
        gfits[(str(f["file"]), f["trial"], f["order"], f["tip_load"])] = f
    # files may be reported as given or resolved: match on the resolved path
    gfits = {(str(Path(k[0]).resolve()), *k[1:]): v for k, v in gfits.items()}
    fits = {(str(Path(k[0]).resolve()), *k[1:]): v for k, v in fits.items()}
    assert set(gfits) == set(fits)
    n_strict = 0
    for key, want in fits.items():
        f = gfits[key]
        m, tip = key[2], key[3]
        assert f["tissue"] == want["tissue"]
        assert f["depth_mm"] == pytest.approx(want["depth_mm"], rel=1e-9, abs=1e-9), key
        params = f["params"]
        names = [f"q{i}_n_per_m" for i in range(m + 1)] + (["tip_n"] if tip else [])
        got_p = np.array([params[n] for n in names]) if isinstance(params, dict) else np.asarray(params)
        assert got_p.shape == want["params"].shape, key
        # rtol 1e-6 throughout; where the (column-scaled) design is
        # ill-conditioned, near-zero components get an absolute slack of
        # 1e-6 of the largest parameter instead of 1e-9
        big = np.abs(want["params"]).max()
        well = want["cond"] < 1e4
        n_strict += well
        np.testing.assert_allclose(
            got_p, want["params"], rtol=1e-6, atol=(1e-9 if well else 1e-6) * big, err_msg=str(key)
        )
        if "mae_mm" in f:
            assert _close_mm(f["mae_mm"], want["mae_mm"]), key
    assert n_strict >= len(fits) // 2  # most fits are checked at rtol 1e-6
    return rep, rows, fits


def _check_ttests(paths, depths_mm=DEPTHS_MM, model="model3"):
    rep = _run(
        ["evaluate", *map(str, paths), "--models", model, "--json",
         "--depths", ",".join(f"{d:g}" for d in depths_mm)]
    )
    assert rep["report"] == "needlefuse-evaluation" and rep["version"] == 1
    want = _ref_ttests(paths, depths_mm, model)
    got = {}
    for r in rep["ttests"]:
        assert r["model"] == model
        got[(r["tissue"], float(r["depth_mm"]))] = r
    assert set(got) == set(want)
    for key, w in want.items():
        r = got[key]
        assert r["n_trials"] == w["n_trials"], key
        assert abs(r["p_value"] - w["p_value"]) <= 0.005, (key, r["p_value"], w["p_value"])
        assert r["reject"] == w["reject"], (key, r["p_value"], w["p_value"])
        for extra in ("measured_mean_mm", "estimated_mean_mm"):
            if extra in r:
                assert r[extra] == pytest.approx(w[extra], rel=1e-6, abs=1e-9), (key, extra)
    return rep, want


# ----------------------------------------------------------------------------
# logs
# ----------------------------------------------------------------------------


def _renamed(log, prefix):
    return {f"{prefix}{i + 1}": dataclasses.replace(tr, name=f"{prefix}{i + 1}")
            for i, tr in enumerate(log.trials.values())}


@pytest.fixture(scope="module")
def sim_logs(tmp_path_factory):
    """File A: gelatin-160 x5 (t1..t5) + porcine-loin x2 (p1, p2), 100 mm.
    File B: porcine-loin x3 named t1..t3 (clashing with A's names), 100 mm.
    File C: porcine-loin x3 that only reach 85 mm."""
    d = tmp_path_factory.mktemp("indep")
    proto = InsertionProtocol(final_depth_m=0.10)
    gel = simulate_log("gelatin-160", n_trials=5, seed=11, protocol=proto)
    por = simulate_log("porcine-loin", n_trials=2, seed=12, protocol=proto)
    assert gel.needle == por.needle
    trials = dict(gel.trials)
    trials.update(_renamed(por, "p"))
    a = ExperimentLog(needle=gel.needle, trials=trials, needle_geometry=gel.needle_geometry)
    paths = {"A": d / "a.h5", "B": d / "b.h5", "C": d / "c.h5"}
    write_log(a, paths["A"])
    # seed 16 (simulator version 3): Model 2 rejected at 90 mm, see the t-test below
    write_log(simulate_log("porcine-loin", n_trials=3, seed=16, protocol=proto), paths["B"])
    short = InsertionProtocol(final_depth_m=0.085)
    write_log(simulate_log("porcine-loin", n_trials=3, seed=14, protocol=short), paths["C"])
    return paths


def test_identify_matches_independent_fit_one_file(sim_logs):
    _, rows, _ = _check_identify([sim_logs["A"]])
    assert rows[("gelatin-160", 0, True)]["n_trials"] == 5
    assert rows[("porcine-loin", 2, False)]["n_trials"] == 2


def test_identify_pools_tissues_over_files_keyed_by_file_and_name(sim_logs):
    _, rows, fits = _check_identify([sim_logs["A"], sim_logs["B"]], max_order=2)
    assert rows[("porcine-loin", 1, True)]["n_trials"] == 5
    assert len(fits) == (5 + 2 + 3) * 3 * 2


def test_ttests_match_independent_implementation(sim_logs):
    _, want = _check_ttests([sim_logs["A"], sim_logs["B"]])
    assert want[("gelatin-160", 30.0)]["n_trials"] == 5
    assert want[("porcine-loin", 90.0)]["n_trials"] == 5


def test_ttests_reject_decision_on_a_single_file(sim_logs):
    # file B alone, Model 2: porcine-loin at 90 mm rejects (p ~ 0.011), at
    # 60 mm not (p ~ 0.37), so both branches of the decision are compared
    _, want = _check_ttests([sim_logs["B"]], model="model2")
    assert want[("porcine-loin", 90.0)]["reject"]
    assert not want[("porcine-loin", 60.0)]["reject"]


def test_ttests_leave_out_depths_a_trial_never_reaches(sim_logs):
    _, want = _check_ttests([sim_logs["A"], sim_logs["C"]])
    # file C stops at 85 mm: only A's two porcine trials count at 90 mm
    assert want[("porcine-loin", 60.0)]["n_trials"] == 5
    assert want[("porcine-loin", 90.0)]["n_trials"] == 2


# ----------------------------------------------------------------------------
# hand-made log (raw h5py, from log-format-v1.md only)
# ----------------------------------------------------------------------------

L_HM, C_HM = 0.20, 0.03
E_HM, DO_HM, DI_HM = 200e9, 1.27e-3, 0.84e-3
EI_HM = E_HM * np.pi / 64 * (DO_HM**4 - DI_HM**4)

# (name, tissue, q (N/m, order m), F_t (N), last-snapshot time)
HAND_TRIALS = [
    ("alpha", "phantom-A", [2.0, -1.5], 0.10, 2.5),
    ("beta", "phantom-A", [-0.8, 3.0, -1.2], 0.05, 2.25),
    ("gamma", "phantom-B", [1.2], 0.0, 3.0),
]


def _u11(z, b, q, ft):
    p = np.r_[q, ft]
    return _basis(z, b, L_HM, EI_HM, len(q) - 1, True) @ p


def _write_hand_made(path):
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    depth = np.array([0.02, 0.05, 0.08, 0.11, 0.11])
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = "1.0"
        nd = f.create_group("needle")
        nd.attrs["length_m"] = L_HM
        nd.attrs["clamp_offset_m"] = C_HM
        nd.attrs["youngs_modulus_pa"] = E_HM
        nd.attrs["outer_diameter_m"] = DO_HM
        nd.attrs["inner_diameter_m"] = DI_HM
        trs = f.create_group("trials")
        for name, tissue, q, ftip, t_last in HAND_TRIALS:
            g = trs.create_group(name)
            g.attrs["tissue"] = tissue
            g.attrs["description"] = "hand-made from log-format-v1.md"
            # wrench consistent with the load at each depth (not used by identify)
            w = np.zeros((t.size, 6))
            for k, b in enumerate(depth):
                d1 = b * sum(qi / (i + 1) for i, qi in enumerate(q))
                d2 = b**2 * sum(qi / ((i + 1) * (i + 2)) for i, qi in enumerate(q))
                fb = d1 + ftip
                mb = -d1 * L_HM + d2 - ftip * L_HM
                w[k, 1] = fb
                w[k, 3] = mb - C_HM * fb
                w[k, 2] = -0.3
            w[1, :] = np.nan  # a dropped sample
            g.create_dataset("ft/time_s", data=t).attrs["unit"] = "s"
            g.create_dataset("ft/depth_m", data=depth)
            g.create_dataset("ft/wrench", data=w)
            ref = g.create_group("reference")
            ref.attrs["source"] = "simulation"
            tt = np.linspace(0.0, 4.0, 9)
            bt = np.interp(tt, t, depth)
            ref.create_dataset("tip/time_s", data=tt)
            ref.create_dataset("tip/deflection_m", data=[_u11([L_HM], b, q, ftip)[0] for b in bt])
            # three snapshots, NaN-padded to 14 points; the last one is the one to fit
            snap_t = np.array([0.5, 1.5, t_last])
            P = 14
            zz = np.full((3, P), np.nan)
            uu = np.full((3, P), np.nan)
            for s, ts in enumerate(snap_t):
                b = float(np.interp(ts, t, depth))
                n = [6, 9, 11][s]
                zs = np.linspace(0.02, L_HM, n)
                zz[s, :n] = zs
                uu[s, :n] = _u11(zs, b, q, ftip)
            # an extra NaN in the middle of the last snapshot's deflections
            uu[2, 3] = np.nan
            ref.create_dataset("shape/time_s", data=snap_t)
            ref.create_dataset("shape/z_m", data=zz)
            ref.create_dataset("shape/deflection_m", data=uu)


def test_identify_recovers_known_load_from_hand_made_log(tmp_path):
    path = tmp_path / "hand.h5"
    _write_hand_made(path)
    rep, rows, fits = _check_identify([path], max_order=2)

    depth_at = {"alpha": 95.0, "beta": 87.5, "gamma": 110.0}
    got = {(f["trial"], f["order"], f["tip_load"]): f for f in rep["fits"]}
    for name, tissue, q, ftip, _ in HAND_TRIALS:
        true_m = len(q) - 1
        for m in range(true_m, 3):
            f = got[(name, m, True)]
            assert f["tissue"] == tissue
            assert f["depth_mm"] == pytest.approx(depth_at[name], rel=1e-9)
            p = f["params"]
            want = list(q) + [0.0] * (m - true_m)
            for i, wq in enumerate(want):
                assert p[f"q{i}_n_per_m"] == pytest.approx(wq, rel=1e-6, abs=1e-6), (name, m, i)
            assert p["tip_n"] == pytest.approx(ftip, rel=1e-6, abs=1e-7), (name, m)
        if ftip == 0.0:  # gamma: the no-tip fit of its own order is exact too
            p = got[(name, true_m, False)]["params"]
            assert p["q0_n_per_m"] == pytest.approx(q[0], rel=1e-6)
    # exact model => zero residual for orders >= 2 with tip load
    for tissue in ("phantom-A", "phantom-B"):
        r = next(r for r in rep["results"] if (r["tissue"], r["order"], r["tip_load"]) == (tissue, 2, True))
        assert r["mae_mm"] < 1e-9 and r["std_mm"] < 1e-9
        assert r["n_trials"] == (2 if tissue == "phantom-A" else 1)
    # 11 points minus one NaN in each last snapshot of phantom-A
    assert rows[("phantom-A", 0, True)]["n_points"] == 10 + 10
