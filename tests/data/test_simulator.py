"""Tests of the finite-element insertion simulator (needlefuse.data._simulator).

Every expected value comes from an independent source: textbook beam
formulas, an independent BVP solve, a direct quadrature of the spring loads,
or the log format's conventions -- never from numbers printed by the code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlefuse.data._simulator import (
    PAPER_NEEDLE_GEOMETRY,
    TISSUES,
    BeamFE,
    Foundation,
    InsertionProtocol,
    SensorModel,
    TissueLayer,
    TissuePreset,
    paper_needle,
    simulate_benchmark,
    simulate_log,
    simulate_trial,
)
from needlefuse.model import Needle

NEEDLE = paper_needle()
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2
SHORT = InsertionProtocol(final_depth_m=0.04)


def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(1000 + i)


# -- needle preset --------------------------------------------------------------


def test_paper_needle_matches_the_paper():
    assert L == pytest.approx(0.19)
    assert C == pytest.approx(0.05275)
    od, idm = 1.27e-3, 0.838e-3
    assert PAPER_NEEDLE_GEOMETRY == {
        "youngs_modulus_pa": 200e9, "outer_diameter_m": od, "inner_diameter_m": idm}
    assert EI == pytest.approx(200e9 * math.pi * (od**4 - idm**4) / 64, rel=1e-12)


# -- the beam alone vs textbook ---------------------------------------------------


@pytest.mark.parametrize("h", [2e-3, 5e-3])
def test_fe_tip_force_is_textbook_cantilever(h):
    p = 0.05
    sol = BeamFE(NEEDLE, h).solve(tip_force_n=p)
    z = np.linspace(0, L, 37)
    np.testing.assert_allclose(sol.deflection(z), p * z**2 * (3 * L - z) / (6 * EI), rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(sol.slope(z), p * z * (2 * L - z) / (2 * EI), rtol=1e-7, atol=1e-15)
    assert sol.tip_deflection_m == pytest.approx(p * L**3 / (3 * EI), rel=1e-7)
    assert sol.base_force_n == pytest.approx(p, rel=1e-7)
    assert sol.base_moment_nm == pytest.approx(-p * L, rel=1e-7)


def test_fe_uniform_load_is_textbook_cantilever():
    q = 0.8
    sol = BeamFE(NEEDLE).solve(distributed_load=q)
    z = np.linspace(0, L, 29)
    exact = q * z**2 * (6 * L**2 - 4 * L * z + z**2) / (24 * EI)
    # Hermite cubics with consistent loads are nodally exact; between nodes O(h^4)
    np.testing.assert_allclose(sol.deflection(NEEDLE.length_m), q * L**4 / (8 * EI), rtol=1e-7)
    np.testing.assert_allclose(sol.deflection(z), exact, rtol=1e-6, atol=1e-12)
    assert sol.base_force_n == pytest.approx(q * L, rel=1e-7)
    assert sol.base_moment_nm == pytest.approx(-q * L**2 / 2, rel=1e-7)


def test_fe_springs_anchored_on_the_exact_shape_carry_no_load():
    """Springs anchored on the exact tip-load deflection are unstretched, so the
    solution is the spring-free one, whatever k and an entry inside an element."""
    p = 0.03
    exact = lambda z: p * z**2 * (3 * L - z) / (6 * EI)  # noqa: E731
    a = 0.0513  # not a node
    fnd = Foundation(a, lambda s: 9e4 * (1 + 0.5 * np.sin(40 * s)), lambda s: exact(s + a))
    sol = BeamFE(NEEDLE).solve(tip_force_n=p, foundation=fnd)
    z = np.linspace(0, L, 41)
    np.testing.assert_allclose(sol.deflection(z), exact(z), rtol=1e-8, atol=1e-13)
    assert sol.base_force_n == pytest.approx(p, rel=1e-8)
    assert sol.base_moment_nm == pytest.approx(-p * L, rel=1e-8)


@pytest.mark.parametrize("a", [0.0, 0.0513, 0.10012])
def test_fe_partial_winkler_foundation_matches_closed_form(a):
    """Springs k on z > a pulled toward y0: EI u'''' = 0 outside the tissue,
    EI u'''' + k u = k y0 inside; solved independently as a cubic on [0, a]
    and y0 + sum_j d_j exp(r_j (z - a)) (r_j**4 = -k / EI) on [a, L], matched
    in u, u', u'', u''' at the entry.  The entry is inside an element for
    a = 51.3 mm and 100.12 mm."""
    k, y0 = 5e4, 1e-3
    beta = (k / (4 * EI)) ** 0.25
    r = beta * np.array([1 + 1j, 1 - 1j, -1 + 1j, -1 - 1j])
    ea, el = np.exp(r * 0.0), np.exp(r * (L - a))
    cubic = lambda z, n: np.array([  # noqa: E731
        [1, z, z**2, z**3], [0, 1, 2 * z, 3 * z**2], [0, 0, 2, 6 * z], [0, 0, 0, 6]][n], dtype=complex)
    rows, rhs = [cubic(0.0, 0).tolist() + [0] * 4, cubic(0.0, 1).tolist() + [0] * 4], [0, 0]
    for n in range(4):
        rows.append(cubic(a, n).tolist() + (-(r**n) * ea).tolist())
        rhs.append(y0 if n == 0 else 0)
    for n in (2, 3):
        rows.append([0] * 4 + (r**n * el).tolist())
        rhs.append(0)
    coef = np.linalg.solve(np.array(rows, dtype=complex), np.array(rhs, dtype=complex))
    c, d = coef[:4], coef[4:]

    def exact(z, n=0):
        z = np.atleast_1d(z).astype(float)
        out = np.array([cubic(zz, n) @ c for zz in z])
        inside = z > a
        out[inside] = (y0 if n == 0 else 0) + (np.exp(np.outer(z[inside] - a, r)) * r**n) @ d
        assert np.allclose(out.imag, 0, atol=1e-9 * max(1.0, np.abs(out).max()))
        return out.real

    fnd = Foundation(a, lambda s: np.full_like(s, k), lambda s: np.full_like(s, y0))
    sol = BeamFE(NEEDLE, 1e-3).solve(foundation=fnd)
    z = np.linspace(0, L, 77)
    np.testing.assert_allclose(sol.deflection(z), exact(z), rtol=0, atol=1e-6 * y0)
    # V(0) = -EI u'''(0), M(0) = -EI u''(0) (the paper's eqs. 6, 8)
    assert sol.base_force_n == pytest.approx(-EI * exact(0.0, 3)[0], rel=1e-5)
    assert sol.base_moment_nm == pytest.approx(-EI * exact(0.0, 2)[0], rel=1e-5)
    # ... and V(0) is the total spring load k * integral (y0 - u) over the tissue
    zz = np.linspace(a, L, 200001)
    assert sol.base_force_n == pytest.approx(np.trapezoid(k * (y0 - sol.deflection(zz)), zz), rel=1e-6)


# -- wrench convention --------------------------------------------------------------


def _tip_force_only_tissue(e=45e3, coef=4e-6) -> TissuePreset:
    return TissuePreset(
        name="air-with-bevel", layers=(TissueLayer("uniform", e),), stiffness_ratio=0.0,
        bevel_force_per_pa=coef, bevel_cut_angle_rad=0.0, bevel_variation=0.0,
        pre_insertion_m=0.01)


def test_wrench_convention_with_only_a_tip_force():
    tissue = _tip_force_only_tissue()
    p = 4e-6 * 45e3  # bevel force, N
    trial, truth = simulate_trial(tissue, rng=_rng(), name="x", protocol=SHORT,
                                  sensors=SensorModel.noiseless(), return_truth=True)
    w = trial.ft.wrench
    assert np.isfinite(w).all()
    np.testing.assert_allclose(w[:, 1], p, rtol=1e-7)                    # Fy = P
    np.testing.assert_allclose(w[:, 3], -p * (L + C), rtol=1e-7)         # Mx = -P (L + c)
    assert np.all(w[:, [0, 4, 5]] == 0.0)
    assert np.all(w[:, 2] < 0)                                          # axial: needle pushes back
    np.testing.assert_allclose(truth.tip_deflection_m, p * L**3 / (3 * EI), rtol=1e-7)
    np.testing.assert_allclose(trial.reference.tip.deflection_m, p * L**3 / (3 * EI), rtol=1e-7)
    # the log format's recipe gives back the in-plane base loads
    fb, mb = w[:, 1], w[:, 3] + C * w[:, 1]
    np.testing.assert_allclose(fb, p, rtol=1e-7)
    np.testing.assert_allclose(mb, -p * L, rtol=1e-7)
    # ultrasound sees the cantilever shape at z_m
    z = trial.us.z_m
    np.testing.assert_allclose(trial.us.deflection_m, p * z**2 * (3 * L - z) / (6 * EI), rtol=1e-7)


# -- equilibrium in tissue ------------------------------------------------------------


@pytest.mark.parametrize("tissue", ["gelatin-194", "porcine-loin"])
def test_base_loads_balance_the_spring_and_bevel_loads(tissue):
    prot = InsertionProtocol(final_depth_m=0.05)
    trial, truth = simulate_trial(tissue, rng=_rng(3), name="x", protocol=prot,
                                  sensors=SensorModel.noiseless(), return_truth=True)
    for j in (truth.grid_depth_m.size // 2, truth.grid_depth_m.size - 1):
        b = truth.grid_depth_m[j]
        a = L - b
        z = np.linspace(a, L, 40001)
        s = z - a
        u = truth.deflection(b, z)
        q = -truth.tissue.stiffness_n_per_m2(s) * (u - truth.path(s))
        p = float(truth.tissue.bevel_force_n(b))
        assert p == pytest.approx(truth.grid_bevel_force_n[j])
        total = np.trapezoid(q, z) + p
        moment = np.trapezoid(q * z, z) + p * L
        scale = abs(p)
        assert truth.grid_base_force_n[j] == pytest.approx(total, abs=2e-4 * scale)
        assert truth.grid_base_moment_nm[j] == pytest.approx(-moment, abs=2e-4 * scale * L)
        # springs actually work against the bevel (the needle is not in air)
        assert np.trapezoid(np.abs(q), z) > 0.2 * p
    # the noise-free wrench follows the log format from V(0), M(0)
    np.testing.assert_allclose(truth.wrench[:, 1], truth.base_force_n)
    np.testing.assert_allclose(truth.wrench[:, 3], truth.base_moment_nm - C * truth.base_force_n)
    np.testing.assert_allclose(trial.ft.wrench[:, [1, 3]], truth.wrench[:, [1, 3]])


def test_needle_follows_the_cut_path():
    trial, truth = simulate_trial("gelatin-160", rng=_rng(4), name="x",
                                  protocol=InsertionProtocol(final_depth_m=0.08), return_truth=True)
    b = truth.final_depth_m
    s = np.linspace(0.0, b, 200)
    u = truth.deflection(b, L - b + s)
    y = truth.path(s)
    assert y[-1] > 0.5e-3                         # the bevel steers toward +y
    assert np.max(np.abs(u - y)) < 0.2 * np.max(np.abs(y))


# -- presets and realism ----------------------------------------------------------------


def test_tissue_names_and_unknown_tissue():
    assert list(TISSUES) == ["gelatin-160", "gelatin-194", "porcine-loin"]
    with pytest.raises(ValueError, match="gelatin-160.*gelatin-194.*porcine-loin"):
        simulate_log("liver")
    with pytest.raises(ValueError, match="known tissues"):
        simulate_trial("agar", rng=_rng(), name="t1")
    assert TISSUES["gelatin-160"].pre_insertion_m == pytest.approx(0.010)
    assert TISSUES["porcine-loin"].pre_insertion_m == pytest.approx(0.015)


@pytest.mark.parametrize("tissue", list(TISSUES))
def test_full_insertion_deflects_a_few_mm(tissue):
    sensors = SensorModel(include_us=False, include_reference=False)
    trial, truth = simulate_trial(tissue, rng=_rng(7), name="t1", sensors=sensors, return_truth=True)
    assert truth.depth_m[-1] == pytest.approx(0.14)
    tip = truth.tip_deflection_m[-1]
    assert 3e-3 < tip < 7e-3
    assert 0.05 < abs(truth.base_force_n[-1]) < 0.5
    assert abs(truth.base_moment_nm[-1]) < 0.01                     # |M_b| < 10 mN m
    # deflection grows with depth
    assert truth.tip_deflection_m[trial.ft.depth_m < 0.05].max() < tip / 2
    # axial force of the order of 1-3 N while cutting
    moving = (truth.depth_m > 0.13) & (truth.depth_m < 0.1399)
    assert 1.0 < -truth.wrench[moving, 2].mean() < 3.0
    # the duration is rest + 26 s (25 s porcine) + rest
    pre = TISSUES[tissue].pre_insertion_m
    assert trial.ft.time_s[-1] == pytest.approx(1.0 + (0.14 - pre) / 0.005, abs=1e-3)
    assert trial.ft.depth_m[0] == pytest.approx(pre)


def test_porcine_is_layered_and_gelatin_homogeneous():
    rng = _rng(11)
    por = TISSUES["porcine-loin"].realize(rng)
    s = np.linspace(0, 0.14, 1401)
    e = por.youngs_modulus_pa(s)
    assert len(por.boundaries_m) >= 3
    first = por.boundaries_m[0]
    gel_layer = e[s < first - 2e-3]
    deep = e[s > por.boundaries_m[2] + 2e-3]
    assert abs(gel_layer.mean() - 40e3) < 0.15 * 40e3
    assert np.std(gel_layer) / gel_layer.mean() < 0.08
    assert np.std(deep) / deep.mean() > 0.08           # muscle is inhomogeneous
    # a stiffness jump at the fascia interface
    near = e[(s > first - 1e-3) & (s < first + 4e-3)]
    assert near.max() > 1.5 * gel_layer.mean()
    # layer depths differ between trial locations
    other = TISSUES["porcine-loin"].realize(_rng(12))
    assert other.boundaries_m[0] != pytest.approx(por.boundaries_m[0], abs=1e-4)
    for name, e0 in (("gelatin-160", 45e3), ("gelatin-194", 60e3)):
        gel = TISSUES[name].realize(rng).youngs_modulus_pa(s)
        assert abs(gel.mean() - e0) < 0.1 * e0
        assert 0.002 < np.std(gel) / gel.mean() < 0.1
    # spring stiffness from the modulus
    k = TISSUES["gelatin-160"].stiffness_ratio
    assert 1.5 <= k <= 3.0


# -- determinism and the log format ------------------------------------------------------


def _arrays(log):
    out = []
    for tr in log.trials.values():
        out += [tr.ft.time_s, tr.ft.depth_m, tr.ft.wrench, tr.us.time_s, tr.us.z_m,
                tr.us.deflection_m, tr.us.available_time_s, tr.reference.tip.deflection_m,
                tr.reference.shape.deflection_m]
    return out


def test_deterministic_per_seed_and_different_across_seeds_and_trials():
    a = simulate_log("gelatin-160", n_trials=2, seed=5, protocol=SHORT)
    b = simulate_log("gelatin-160", n_trials=2, seed=5, protocol=SHORT)
    c = simulate_log("gelatin-160", n_trials=2, seed=6, protocol=SHORT)
    for x, y in zip(_arrays(a), _arrays(b)):
        assert np.array_equal(x, y, equal_nan=True)
    wa, wc = a.trials["t1"].ft.wrench, c.trials["t1"].ft.wrench
    assert not np.array_equal(wa, wc, equal_nan=True)
    w1, w2 = a.trials["t1"].ft.wrench, a.trials["t2"].ft.wrench
    assert not np.allclose(np.nan_to_num(w1), np.nan_to_num(w2))
    # another tissue with the same seed is an independent stream
    d = simulate_log("gelatin-194", n_trials=1, seed=5, protocol=SHORT)
    assert not np.allclose(d.trials["t1"].us.time_s[:5], a.trials["t1"].us.time_s[:5])


def test_log_structure():
    log = simulate_log("porcine-loin", n_trials=2, seed=0, protocol=InsertionProtocol(final_depth_m=0.05))
    assert list(log.trials) == ["t1", "t2"]
    assert log.needle == paper_needle()
    assert log.needle_geometry == PAPER_NEEDLE_GEOMETRY
    assert isinstance(log.needle, Needle)
    for tr in log.trials.values():
        assert tr.tissue == "porcine-loin"
        assert tr.reference.source == "simulated-camera"
        _check_streams(tr)


def _check_streams(tr, ft_rate=1000.0):
    ft = tr.ft
    assert np.all(np.diff(ft.time_s) > 0)
    assert ft.time_s[0] == 0.0
    assert np.allclose(np.diff(ft.time_s), 1.0 / ft_rate)
    assert np.all((ft.depth_m >= 0) & (ft.depth_m <= L))
    assert np.all(np.diff(ft.depth_m) >= -1e-15)
    assert ft.wrench.shape == (len(ft), 6)
    fin = np.isfinite(ft.wrench)
    assert np.all(fin.all(axis=1) | (~fin).all(axis=1))       # rows all finite or all NaN
    assert (~ft.valid).mean() < 0.005
    us = tr.us
    assert np.all(np.diff(us.time_s) > 0)
    assert us.time_s[0] >= 0 and us.time_s[-1] <= ft.time_s[-1]
    assert np.all(us.available_time_s >= us.time_s)
    lat = us.available_time_s - us.time_s
    assert np.all((lat >= 0.05) & (lat <= 0.13))
    b_us = np.interp(us.time_s, ft.time_s, ft.depth_m)
    assert np.all(us.z_m > L - b_us) and np.all(us.z_m < L)
    assert np.all(L - us.z_m < 0.01)
    assert np.all(np.isfinite(us.deflection_m)) and np.all(us.sigma_m > 0)
    ref = tr.reference
    assert np.all(np.diff(ref.tip.time_s) > 0)
    assert ref.tip.time_s.shape == ref.tip.deflection_m.shape
    sh = ref.shape
    assert np.all(np.diff(sh.time_s) > 0)
    assert sh.time_s[-1] == pytest.approx(ft.time_s[-1], abs=1e-9)
    assert sh.z_m.shape == sh.deflection_m.shape == (sh.time_s.size, sh.z_m.shape[1])
    assert np.array_equal(np.isnan(sh.z_m), np.isnan(sh.deflection_m))
    for ts, zr in zip(sh.time_s, sh.z_m):
        zr = zr[~np.isnan(zr)]
        b = np.interp(ts, ft.time_s, ft.depth_m)
        assert zr.size >= 2
        assert np.all(zr > L - b) and np.all(zr <= L) and np.all(np.diff(zr) > 0)
        assert np.all(np.diff(zr) < 5.1e-3)


def test_sensor_rates_are_configurable():
    sensors = SensorModel(us_rate_hz=2.0, camera_rate_hz=5.0, ft_rate_hz=500.0, shape_interval_s=None)
    tr = simulate_trial("gelatin-160", rng=_rng(), name="t1", protocol=SHORT, sensors=sensors)
    dur = tr.ft.time_s[-1]
    assert np.allclose(np.diff(tr.ft.time_s), 1 / 500)
    assert abs(len(tr.us) - 2.0 * dur) <= 2
    assert np.all(np.diff(tr.us.time_s) > 0.4)
    assert tr.reference.shape.time_s.size == 1
    _check_streams(tr, ft_rate=500.0)


def test_sensor_errors_have_the_documented_size():
    s = SensorModel()
    prot = InsertionProtocol(final_depth_m=0.10)
    trial, truth = simulate_trial("gelatin-160", rng=_rng(21), name="t1", protocol=prot,
                                  sensors=s, return_truth=True)
    v = trial.ft.valid
    res = trial.ft.wrench[v] - truth.wrench[v]
    t = trial.ft.time_s[v]
    # white noise from sample-to-sample differences; drift starts at 0
    sig = np.std(np.diff(res, axis=0), axis=0) / math.sqrt(2)
    assert sig[1] == pytest.approx(s.ft_noise_force_n, rel=0.1)
    assert sig[3] == pytest.approx(s.ft_noise_moment_nm, rel=0.1)
    first = t < 0.2
    assert abs(res[first, 1].mean()) < 5 * s.ft_noise_force_n / math.sqrt(first.sum()) + 2e-3
    assert abs(res[:, 1]).max() < 10 * s.ft_noise_force_n + 10 * s.ft_drift_force_n
    # ultrasound: noise of sigma_m plus ~3 % outliers of 1.5-5 mm
    us = trial.us
    b = np.interp(us.time_s, trial.ft.time_s, trial.ft.depth_m)
    err = us.deflection_m - truth.deflection(b, us.z_m)
    out = np.abs(err) > 1.2e-3
    assert 0.0 < out.mean() < 0.08
    assert np.all(np.abs(err[out]) < 5.5e-3)
    assert np.std(err[~out]) == pytest.approx(s.us_sigma_m, rel=0.25)
    assert np.all(us.sigma_m == s.us_sigma_m)
    # camera tip reference
    bc = np.interp(trial.reference.tip.time_s, trial.ft.time_s, trial.ft.depth_m)
    cam_err = trial.reference.tip.deflection_m - truth.deflection(bc, L)
    assert np.std(cam_err) == pytest.approx(s.camera_sigma_m, rel=0.25)


def test_benchmark_progress_and_equivalence_with_simulate_log():
    calls = []
    logs = simulate_benchmark(seed=2, tissues=["gelatin-194", "porcine-loin"], n_trials=1,
                              protocol=SHORT, progress=lambda d, t: calls.append((d, t)))
    assert list(logs) == ["gelatin-194", "porcine-loin"]
    assert calls == [(1, 2), (2, 2)]
    single = simulate_log("porcine-loin", n_trials=1, seed=2, protocol=SHORT)
    for x, y in zip(_arrays(logs["porcine-loin"]), _arrays(single)):
        assert np.array_equal(x, y, equal_nan=True)
    with pytest.raises(ValueError, match="known tissues"):
        simulate_benchmark(tissues=["nope"], protocol=SHORT)


def test_physics_is_not_the_estimators_polynomial_model():
    """The closed-form estimators are close on noise-free data but not exact."""
    from needlefuse.model import ClosedFormEstimator

    trial, truth = simulate_trial("gelatin-160", rng=_rng(8), name="t1",
                                  sensors=SensorModel(include_us=False, include_reference=False),
                                  return_truth=True)
    est = ClosedFormEstimator(NEEDLE, "model3").estimate(
        truth.depth_m, truth.base_force_n, truth.base_moment_nm)
    err = np.abs(est.tip_m - truth.tip_deflection_m)[truth.depth_m > 0.05]
    assert 1e-5 < err.max() < 2e-3


# -- optional: the file format reader (written in parallel) ----------------------------


def _write_h5(log, path):
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = "1.0"
        nd = f.create_group("needle")
        nd.attrs["length_m"] = log.needle.length_m
        nd.attrs["clamp_offset_m"] = log.needle.clamp_offset_m
        nd.attrs["flexural_rigidity_nm2"] = log.needle.flexural_rigidity_nm2
        for k, v in (log.needle_geometry or {}).items():
            nd.attrs[k] = v
        for name, tr in log.trials.items():
            g = f.create_group(f"trials/{name}")
            g.attrs["tissue"] = tr.tissue
            g.attrs["description"] = tr.description
            g["ft/time_s"] = tr.ft.time_s
            g["ft/depth_m"] = tr.ft.depth_m
            g["ft/wrench"] = tr.ft.wrench
            for k in ("time_s", "z_m", "deflection_m", "sigma_m", "available_time_s"):
                g[f"us/{k}"] = getattr(tr.us, k)
            r = g.create_group("reference")
            r.attrs["source"] = tr.reference.source
            r["tip/time_s"] = tr.reference.tip.time_s
            r["tip/deflection_m"] = tr.reference.tip.deflection_m
            r["shape/time_s"] = tr.reference.shape.time_s
            r["shape/z_m"] = tr.reference.shape.z_m
            r["shape/deflection_m"] = tr.reference.shape.deflection_m


def test_simulated_log_is_accepted_by_the_reader(tmp_path):
    fmt = pytest.importorskip("needlefuse.data._logformat")
    read_log = getattr(fmt, "read_log", None)
    if read_log is None:
        pytest.skip("needlefuse.data._logformat.read_log not available yet")
    log = simulate_log("gelatin-194", n_trials=2, seed=0, protocol=SHORT)
    paths = [tmp_path / "spec-written.h5"]
    _write_h5(log, paths[0])                         # written from the spec alone
    write_log = getattr(fmt, "write_log", None)
    if write_log is not None:                        # and by the project's writer
        paths.append(tmp_path / "writer.h5")
        write_log(log, paths[1])
    for path in paths:
        back = read_log(path)
        assert list(back.trials) == ["t1", "t2"]
        assert back.needle.flexural_rigidity_nm2 == pytest.approx(EI, rel=1e-12)
        for name in ("t1", "t2"):
            a, b = back.trials[name], log.trials[name]
            np.testing.assert_array_equal(a.ft.wrench, b.ft.wrench)
            np.testing.assert_array_equal(a.us.z_m, b.us.z_m)
            np.testing.assert_array_equal(a.us.available_time_s, b.us.available_time_s)
            np.testing.assert_array_equal(a.reference.shape.deflection_m,
                                          b.reference.shape.deflection_m)
