"""Tests of the simulated insertion and its entry points (needlefuse.data._sim_insertion).

Every expected value comes from an independent source: textbook beam
formulas, an independent BVP solve, a direct quadrature of the spring loads,
or the log format's conventions -- never from numbers printed by the code.
"""

from __future__ import annotations

import numpy as np
import pytest
from _reference import spring_k

from needlefuse.data._sim_beam import PAPER_NEEDLE_GEOMETRY, paper_needle
from needlefuse.data._sim_insertion import (
    InsertionProtocol,
    simulate_benchmark,
    simulate_log,
    simulate_trial,
)
from needlefuse.data._sim_sensors import SensorModel
from needlefuse.data._sim_tissue import TISSUES, TissueLayer, TissuePreset
from needlefuse.model import Needle, ParameterError

NEEDLE = paper_needle()
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2
SHORT = InsertionProtocol(final_depth_m=0.04)



def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(1000 + i)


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


@pytest.mark.parametrize("tissue", ["gelatin-194", "porcine-loin", "stiff-phantom", "layered-phantom"])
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
        q = -spring_k(truth, b, s) * (u - truth.path(s))
        p = float(truth.tissue.bevel_force_n(b))
        assert p == pytest.approx(truth.grid_bevel_force_n[j])
        total = np.trapezoid(q, z) + p
        moment = np.trapezoid(q * z, z) + p * L
        scale = max(abs(p), np.trapezoid(np.abs(q), z))  # the presets have no lateral tip force
        assert truth.grid_base_force_n[j] == pytest.approx(total, abs=2e-4 * scale)
        assert truth.grid_base_moment_nm[j] == pytest.approx(-moment, abs=2e-4 * scale * L)
        # springs actually carry load (the needle is not in air)
        assert np.trapezoid(np.abs(q), z) > 0.2 * p and np.trapezoid(np.abs(q), z) > 0.01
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
    # the soft foundation (k ~ 0.3 E) lets the shaft lag the path, by a third at most
    assert np.max(np.abs(u - y)) < 0.35 * np.max(np.abs(y))


# -- realism ----------------------------------------------------------------------------


@pytest.mark.parametrize("tissue", list(TISSUES))
def test_full_insertion_deflects_a_few_mm(tissue):
    sensors = SensorModel(include_us=False, include_reference=False)
    trial, truth = simulate_trial(tissue, rng=_rng(7), name="t1", sensors=sensors, return_truth=True)
    assert truth.depth_m[-1] == pytest.approx(0.14)
    tip = truth.tip_deflection_m[-1]
    # the paper's Fig. 3 loads give ~6.7 mm at 140 mm; simulator version 3 trades
    # deflection (14-16 mm) for the paper's Table I (docs/simulator.md, "Calibration,
    # version 3"); an 18G needle bending more than 20 mm over 140 mm would not be one
    assert 4e-3 < tip < 20e-3
    assert 0.05 < abs(truth.base_force_n[-1]) < 0.5
    assert abs(truth.base_moment_nm[-1]) < 0.03                     # |M_b| < 30 mN m (v3: 14-17)
    # deflection grows with depth
    assert truth.tip_deflection_m[trial.ft.depth_m < 0.05].max() < tip / 2
    # axial force of the order of 1-3 N while cutting
    moving = (truth.depth_m > 0.13) & (truth.depth_m < 0.1399)
    assert 1.0 < -truth.wrench[moving, 2].mean() < 3.0
    # the duration is rest + 26 s (25 s porcine) + rest
    pre = TISSUES[tissue].pre_insertion_m
    assert trial.ft.time_s[-1] == pytest.approx(1.0 + (0.14 - pre) / 0.005, abs=1e-3)
    assert trial.ft.depth_m[0] == pytest.approx(pre)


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


def test_log_structure(check_streams):
    log = simulate_log("porcine-loin", n_trials=2, seed=0, protocol=InsertionProtocol(final_depth_m=0.05))
    assert list(log.trials) == ["t1", "t2"]
    assert log.needle == paper_needle()
    assert log.needle_geometry == PAPER_NEEDLE_GEOMETRY
    assert isinstance(log.needle, Needle)
    for tr in log.trials.values():
        assert tr.tissue == "porcine-loin"
        assert tr.reference.source == "simulated-camera"
        check_streams(tr)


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


# -- parameters ----------------------------------------------------------------------------


def _one_line(err) -> str:
    text = str(err.value)
    assert "\n" not in text
    return text


def test_final_depth_beyond_the_needle_is_a_parameter_error():
    too_deep = InsertionProtocol(final_depth_m=0.5)            # constructs: the needle is not known yet
    for call in (lambda: simulate_log("gelatin-160", n_trials=1, protocol=too_deep),
                 lambda: simulate_trial("gelatin-160", rng=_rng(), name="t1", protocol=too_deep),
                 lambda: simulate_benchmark(n_trials=1, protocol=too_deep)):
        with pytest.raises(ParameterError) as err:
            call()
        # names the parameter and the allowed range: pre-insertion (10 mm) to L (190 mm)
        assert _one_line(err) == ("final_depth_m must be in [0.01, 0.19] m, got 0.5 "
                                  "(from the pre-insertion depth to the needle length)")
    # the reach is the needle's, not a fixed number
    long_needle = Needle(length_m=0.6, clamp_offset_m=C, flexural_rigidity_nm2=EI)
    prot = InsertionProtocol(final_depth_m=0.5, depth_step_m=0.01, element_length_m=0.02)
    tr = simulate_trial("gelatin-160", rng=_rng(), name="t1", protocol=prot, needle=long_needle,
                        sensors=SensorModel(include_us=False, include_reference=False))
    assert tr.ft.depth_m[-1] == pytest.approx(0.5)


def test_final_depth_short_of_the_pre_insertion_is_a_parameter_error():
    with pytest.raises(ParameterError, match=r"final_depth_m must be in \[0.015, 0.19\] m, got 0.012"):
        simulate_log("porcine-loin", n_trials=1, protocol=InsertionProtocol(final_depth_m=0.012))
    with pytest.raises(ParameterError, match=r"pre_insertion_m must be in \(0, 0.19\] m, got 0.3"):
        simulate_log("gelatin-160", n_trials=1,
                     protocol=InsertionProtocol(final_depth_m=0.1, pre_insertion_m=0.3))


@pytest.mark.parametrize("field, value, interval", [
    ("speed_m_per_s", -0.005, "(0, inf) m/s"),
    ("speed_m_per_s", 0.0, "(0, inf) m/s"),
    ("final_depth_m", -0.1, "(0, inf) m"),
    ("final_depth_m", float("nan"), "(0, inf) m"),
    ("rest_before_s", -0.5, "[0, inf) s"),
    ("rest_after_s", -0.5, "[0, inf) s"),
    ("pre_insertion_m", 0.0, "(0, inf) m"),
    ("depth_step_m", 0.0, "(0, inf) m"),
    ("element_length_m", -0.002, "(0, inf) m"),
])
def test_bad_protocol_is_a_parameter_error_at_construction(field, value, interval):
    with pytest.raises(ParameterError) as err:
        InsertionProtocol(**{field: value})
    assert _one_line(err) == f"{field} must be in {interval}, got {value!r}"


@pytest.mark.parametrize("n_trials", [0, -1, 2.5, True, None, "3", float("nan")])
def test_bad_trial_count_is_a_parameter_error(n_trials):
    with pytest.raises(ParameterError, match="n_trials must be an integer >= 1"):
        simulate_log("gelatin-160", n_trials=n_trials, protocol=SHORT)
    with pytest.raises(ParameterError, match="n_trials must be an integer >= 1"):
        simulate_benchmark(n_trials=n_trials, protocol=SHORT)


def test_custom_presets_go_through_simulate_trial_only():
    custom = TissuePreset(name="gelatin-160", layers=(TissueLayer("uniform", 45e3),))
    with pytest.raises(ParameterError, match="simulate_log takes a tissue name"):
        simulate_log(custom, n_trials=1, protocol=SHORT)
    with pytest.raises(ParameterError, match="unknown tissue 'custom'"):
        simulate_benchmark(tissues=[TissuePreset(name="custom", layers=custom.layers)], protocol=SHORT)
    assert simulate_trial(custom, rng=_rng(), name="t1", protocol=SHORT).tissue == "gelatin-160"
