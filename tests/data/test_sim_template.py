"""Tests of the simulator's grid template (needlefuse.data, issue 11).

Expected values come from independent sources: the textbook propped
cantilever (a cantilever on an elastic support, superposition of
``P z^2 (3L - z) / (6 EI)`` and ``z^3 / (3 EI)``; the fixed-pinned beam under
a uniform load, ``R = 3 q L / 8``), a direct quadrature of the spring loads
along the simulated needle (equilibrium), the clearance geometry and the
log format's conventions (log-format-v1, "Format 1.1", "Template").
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _reference import spring_k

from needlefuse.data import (
    GridTemplate,
    InsertionProtocol,
    RollSchedule,
    SensorModel,
    paper_needle,
    read_log,
    simulate_benchmark,
    simulate_log,
    simulate_template_benchmark,
    simulate_trial,
    write_log,
)
from needlefuse.data._sim_beam import BeamFE
from needlefuse.data._sim_template import solve_with_template
from needlefuse.model import ParameterError

NEEDLE = paper_needle()
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2
SHORT = InsertionProtocol(final_depth_m=0.06)


def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(5000 + i)


# -- static cases against the textbook propped cantilever -----------------------------


def _u_at(fe, st, z, plane):
    """u(z) of a solved plane, interpolated independently of the template code."""
    from needlefuse.data._sim_beam import eval_field

    return float(eval_field(fe.nodes_m, st.dofs[..., plane], np.array(z), slope=False))


def _static(template: GridTemplate, z_g: float, tip, loads=None, planes=1):
    fe = BeamFE(NEEDLE)
    ke = np.zeros((fe.n_elements, 4, 4))
    if loads is None:
        loads = np.zeros((fe.n_elements, 4, planes))
    return fe, solve_with_template(fe, ke, loads, tip, z_g, template)


@pytest.mark.parametrize("a", [0.100, 0.0333, 0.001])  # on a node, inside an element, in element 0
def test_a_tip_load_on_a_cantilever_propped_by_the_template(a):
    P, k = 0.2, 1.0e6
    fe, st = _static(GridTemplate(stiffness_n_per_m=k, clearance_m=0.0), a, [P])
    # cantilever on an elastic support at a: the tip load alone deflects a by d_p,
    # a unit force at a deflects it by f_aa; the spring force R = -k u(a)
    d_p = P * a**2 * (3 * L - a) / (6 * EI)
    f_aa = a**3 / (3 * EI)
    u_a = d_p / (1 + k * f_aa)
    R = -k * u_a
    u_tip = P * L**3 / (3 * EI) + R * a**2 * (3 * L - a) / (6 * EI)
    # a point spring inside an element is not exact in Hermite FE (the shear jumps there)
    rel = 1e-7 if a == 0.100 else 5e-3
    assert st.contact
    assert st.template_force_n[0] == pytest.approx(R, rel=rel)
    assert st.dofs[-1, 0, 0] == pytest.approx(u_tip, rel=rel, abs=1e-12)
    # the clamp balances the tip load and the FE's own template force exactly
    Rfe = st.template_force_n[0]
    assert st.base_force_n[0] == pytest.approx(P + Rfe, rel=1e-7, abs=1e-9)
    assert st.base_moment_nm[0] == pytest.approx(-(P * L + Rfe * a), rel=1e-7, abs=1e-9)
    if a >= 0.03:
        # and it is (nearly) the rigid prop of the textbook: R = -P (3L - a) / (2a)
        assert st.template_force_n[0] == pytest.approx(-P * (3 * L - a) / (2 * a), rel=2e-3)


def test_a_uniform_load_on_a_fixed_pinned_beam():
    q, k = 10.0, 1.0e9
    fe = BeamFE(NEEDLE)
    loads = fe._load_terms(q)[..., None]
    _, st = _static(GridTemplate(stiffness_n_per_m=k, clearance_m=0.0), L, [0.0], loads=loads)
    # elastic prop at the tip: R = -k d_q / (1 + k f_LL), d_q = q L^4 / (8 EI)
    R = -k * (q * L**4 / (8 * EI)) / (1 + k * L**3 / (3 * EI))
    assert st.template_force_n[0] == pytest.approx(R, rel=1e-7)
    assert R == pytest.approx(-3 * q * L / 8, rel=1e-4)  # the rigid textbook case
    assert st.base_force_n[0] == pytest.approx(q * L + R, rel=1e-7)
    # clamp moment of the fixed-pinned beam: q L^2 / 8 (hogging), here -(q L^2/2 + R L)
    assert st.base_moment_nm[0] == pytest.approx(-(q * L**2 / 2 + R * L), rel=1e-7)
    assert -st.base_moment_nm[0] == pytest.approx(q * L**2 / 8, rel=1e-3)
    assert abs(st.dofs[-1, 0, 0]) < 1e-9


def test_the_clearance_lets_a_small_load_pass_and_stops_a_large_one():
    a, k, delta = 0.100, 1.0e6, 25e-6
    tpl = GridTemplate(stiffness_n_per_m=k, clearance_m=delta)
    f_aa = a**3 / (3 * EI)
    per_newton = a**2 * (3 * L - a) / (6 * EI)  # u(a) per newton at the tip, free cantilever
    small = 0.5 * delta / per_newton
    fe, st = _static(tpl, a, [small])
    plain = fe.solve(tip_force_n=small)
    assert not st.contact and st.template_force_n[0] == 0.0
    np.testing.assert_allclose(st.dofs[..., 0], plain.dofs, rtol=1e-7, atol=1e-15)
    assert st.base_force_n[0] == pytest.approx(small, rel=1e-7)
    big = 0.2
    _, st = _static(tpl, a, [big])
    d_p = big * per_newton
    # u(a) = (d_p + k f_aa delta) / (1 + k f_aa): at the wall, R = -k (u(a) - delta)
    u_a = (d_p + k * f_aa * delta) / (1 + k * f_aa)
    assert st.contact
    u_fe = _u_at(fe, st, a, 0)
    assert u_fe == pytest.approx(u_a, rel=1e-7)
    assert st.template_force_n[0] == pytest.approx(-k * (u_a - delta), rel=1e-7)
    # the opposite load meets the opposite wall
    _, st2 = _static(tpl, a, [-big])
    assert st2.template_force_n[0] == pytest.approx(-st.template_force_n[0], rel=1e-12)


@pytest.mark.parametrize("phi_deg", [0.0, 30.0, 135.0, 260.0])
def test_the_hole_is_round_in_3d(phi_deg):
    a, k, delta, P = 0.100, 1.0e6, 25e-6, 0.2
    phi = math.radians(phi_deg)
    n = np.array([math.cos(phi), math.sin(phi)])
    fe, st = _static(GridTemplate(stiffness_n_per_m=k, clearance_m=delta), a, P * n, planes=2)
    f_aa = a**3 / (3 * EI)
    d_p = P * a**2 * (3 * L - a) / (6 * EI)
    u_mag = (d_p + k * f_aa * delta) / (1 + k * f_aa)
    u = np.array([_u_at(fe, st, a, j) for j in range(2)])
    np.testing.assert_allclose(u, u_mag * n, rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(st.template_force_n, -k * (u_mag - delta) * n, rtol=1e-7, atol=1e-12)
    # the tip: cantilever plus the template force at a
    tip = P * n * L**3 / (3 * EI) + st.template_force_n * a**2 * (3 * L - a) / (6 * EI)
    np.testing.assert_allclose(st.dofs[-1, 0, :], tip, rtol=1e-7, atol=1e-15)


def test_behind_the_clamp_the_template_does_nothing():
    fe, st = _static(GridTemplate(clearance_m=0.0), 0.0, [0.2])
    assert not st.contact and st.template_force_n[0] == 0.0
    assert st.dofs[-1, 0, 0] == pytest.approx(0.2 * L**3 / (3 * EI), rel=1e-7)


# -- the simulated insertion ------------------------------------------------------------


def _tissue_loads(truth, j: int, plane: str):
    """Spring and bevel loads on the needle at grid step j, by direct quadrature."""
    b = truth.grid_depth_m[j]
    a = L - b
    z = np.linspace(a, L, 40001)
    s = z - a
    if plane == "y":
        u, path, p = truth.deflection(b, z), truth.path(s), truth.grid_bevel_force_n[j]
    else:
        u, path, p = truth.deflection_x(b, z), truth.path_x(s), truth.grid_bevel_force_x_n[j]
    q = -spring_k(truth, b, s) * (u - path)
    load = np.trapezoid(np.abs(q), z) + abs(p)  # the size of the loads, for tolerances
    return np.trapezoid(q, z) + p, np.trapezoid(q * z, z) + p * L, load


@pytest.mark.parametrize("roll", [None, RollSchedule(flips_m=(0.04,))], ids=["planar", "3d"])
def test_base_loads_are_tissue_loads_plus_the_template_force(roll):
    tpl = GridTemplate()
    _, truth = simulate_trial("gelatin-160", rng=_rng(1), name="x", protocol=SHORT, roll=roll,
                              template=tpl, sensors=SensorModel.noiseless(), return_truth=True)
    planes = ["y"] if roll is None else ["x", "y"]
    g = truth.grid_depth_m.size
    seen_force = False
    for j in (g // 4, g // 2, g - 1):
        z_g = truth.grid_template_z_m[j]
        assert z_g == pytest.approx(L - truth.grid_depth_m[j] - 0.020, abs=1e-15)
        loads = {plane: _tissue_loads(truth, j, plane) for plane in planes}
        scale = max(v[2] for v in loads.values())  # both planes' (x is small before the flip)
        for plane in planes:
            col = 1 if plane == "y" else 0
            R = truth.grid_template_force_n[j, col]
            seen_force |= abs(R) > 1e-3
            vb = truth.grid_base_force_n if plane == "y" else truth.grid_base_force_x_n
            mb = truth.grid_base_moment_nm if plane == "y" else truth.grid_base_moment_x_nm
            total, moment, _ = loads[plane]
            assert vb[j] == pytest.approx(total + R, abs=2e-4 * scale)
            assert mb[j] == pytest.approx(-(moment + R * z_g), abs=2e-4 * scale * L)
    assert seen_force  # the template actually carries load in this test
    if roll is None:
        assert np.all(truth.grid_template_force_n[:, 0] == 0.0)


def test_the_needle_stays_in_the_hole():
    tpl = GridTemplate()
    _, truth = simulate_trial("gelatin-194", rng=_rng(2), name="x", template=tpl,
                              protocol=InsertionProtocol(final_depth_m=0.10),
                              sensors=SensorModel.noiseless(), return_truth=True)
    b = truth.grid_depth_m
    z_g = truth.grid_template_z_m
    u = truth.deflection(b, z_g)
    R = truth.grid_template_force_n[:, 1]
    bound = tpl.clearance_m + np.abs(R) / tpl.stiffness_n_per_m
    assert np.all(np.abs(u) <= bound + 1e-12)
    touching = np.abs(R) > 0
    assert touching.sum() > 20 and (~touching).sum() > 5  # both states occur (free at first)
    np.testing.assert_allclose(np.abs(u[touching]), bound[touching], rtol=1e-6)
    # the template pushes back against the wall it is pressed on
    assert np.all(np.sign(R[touching]) == -np.sign(u[touching]))
    # without the template the needle would leave the hole: it does hold it
    _, free = simulate_trial("gelatin-194", rng=_rng(2), name="x",
                             protocol=InsertionProtocol(final_depth_m=0.10),
                             sensors=SensorModel.noiseless(), return_truth=True)
    assert np.max(np.abs(free.deflection(b, z_g))) > 5 * tpl.clearance_m


def test_no_template_force_once_the_template_is_behind_the_clamp():
    # gap 60 mm: z_g = 190 - b - 60 mm <= 0 from b = 130 mm on
    tpl = GridTemplate(gap_m=0.060, clearance_m=0.0)
    trial, truth = simulate_trial("gelatin-160", rng=_rng(3), name="x", template=tpl,
                                  return_truth=True)
    after = truth.grid_template_z_m <= 0
    before = truth.grid_template_z_m > 0.005
    assert after.sum() > 10
    assert np.all(truth.grid_template_force_n[after] == 0.0)
    assert np.max(np.abs(truth.grid_template_force_n[before, 1])) > 0.01
    late = truth.depth_m >= 0.1301
    assert np.max(np.abs(truth.template_force_n[late])) < 1e-6
    # (a template that would never reach the needle is refused:
    # test_a_gap_the_needle_never_reaches_is_refused)


def test_the_sensed_force_has_the_documented_noise_and_sensing_changes_nothing_else():
    sensed, truth = simulate_trial("gelatin-160", rng=_rng(4), name="x", protocol=SHORT,
                                   template=GridTemplate(sensed=True), return_truth=True)
    blind = simulate_trial("gelatin-160", rng=_rng(4), name="x", protocol=SHORT,
                           template=GridTemplate(sensed=False))
    assert blind.ft.template_force is None and blind.template_gap_m == 0.02
    np.testing.assert_array_equal(sensed.ft.wrench, blind.ft.wrench)
    np.testing.assert_array_equal(sensed.us.deflection_m, blind.us.deflection_m)
    np.testing.assert_array_equal(sensed.reference.tip.deflection_m, blind.reference.tip.deflection_m)
    f = sensed.ft.template_force
    assert f.shape == (len(sensed.ft), 2)
    rows = np.isnan(f).all(axis=1)
    assert not np.isnan(f[~rows]).any() and rows.sum() < 0.005 * f.shape[0]
    err = f[~rows] - truth.template_force_n[~rows]
    s = SensorModel()
    # white noise dominates sample-to-sample differences; the drift stays within a few sigma
    white = np.std(np.diff(err, axis=0), axis=0) / math.sqrt(2)
    np.testing.assert_allclose(white, s.template_noise_n, rtol=0.05)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * s.template_drift_n)
    # the base wrench includes the template's reaction: Fy = V(0) = tissue + template
    np.testing.assert_allclose(truth.wrench[:, 1], truth.base_force_n)
    assert np.max(np.abs(truth.template_force_n[:, 1])) > 0.02


def test_a_template_log_is_format_1_1_and_round_trips(tmp_path):
    log = simulate_log("gelatin-160", n_trials=2, seed=5, protocol=SHORT, template=GridTemplate())
    assert log.format_version == "1.1"
    path = tmp_path / "tpl.h5"
    write_log(log, path)
    back = read_log(path)
    t1, b1 = log.trials["t1"], back.trials["t1"]
    assert b1.template_gap_m == pytest.approx(0.02)
    np.testing.assert_array_equal(b1.ft.template_force, t1.ft.template_force)
    assert "grid template 20 mm" in t1.description
    # the helper is simulate_benchmark with the template preset
    bench = simulate_template_benchmark(5, ["gelatin-160"], 2, protocol=SHORT)
    np.testing.assert_array_equal(bench["gelatin-160"].trials["t2"].ft.template_force,
                                  log.trials["t2"].ft.template_force)
    plain = simulate_benchmark(seed=5, tissues=["gelatin-160"], n_trials=1, protocol=SHORT)
    assert plain["gelatin-160"].format_version == "1.0"
    assert plain["gelatin-160"].trials["t1"].template_gap_m is None


@pytest.mark.parametrize("kwargs", [{"gap_m": -0.001}, {"gap_m": math.nan}, {"gap_m": math.inf},
                                    {"stiffness_n_per_m": 0.0}, {"clearance_m": -1e-6}])
def test_bad_templates_are_parameter_errors(kwargs):
    with pytest.raises(ParameterError, match=next(iter(kwargs))):
        GridTemplate(**kwargs)


def test_simulate_command_with_a_template(tmp_path):
    from typer.testing import CliRunner

    from needlefuse.cli import app

    run = CliRunner().invoke
    base = ["simulate", "-t", "gelatin-160", "--trials", "1", "--final-depth-mm", "40"]
    res = run(app, [base[0], str(tmp_path / "a"), *base[1:], "--template-gap", "20"])
    assert res.exit_code == 0, res.output
    t = read_log(tmp_path / "a" / "gelatin-160.h5").trials["t1"]
    assert t.template_gap_m == pytest.approx(0.02) and t.ft.template_force.shape == (len(t.ft), 2)
    res = run(app, [base[0], str(tmp_path / "b"), *base[1:], "--template-gap", "15",
                    "--no-template-sensed", "--3d"])
    assert res.exit_code == 0, res.output
    t = read_log(tmp_path / "b" / "gelatin-160.h5").trials["t1"]
    assert t.template_gap_m == pytest.approx(0.015) and t.ft.template_force is None
    assert t.ft.roll_rad is not None
    for bad, words in ((["--template-gap", "-5"], "--template-gap"),
                       (["--no-template-sensed"], "needs --template-gap")):
        out = tmp_path / "c"
        res = run(app, [base[0], str(out), *base[1:], *bad])
        assert res.exit_code == 2 and words in res.stderr, res.output
        assert not out.exists()


def test_a_gap_the_needle_never_reaches_is_refused():
    """The template sits on the needle between clamp and tissue: a gap as long as the
    outside part at the start (190 - 10 mm for gelatin-160) would never touch it."""
    from needlefuse.data import InsertionProtocol, simulate_trial
    from needlefuse.model import ParameterError

    proto = InsertionProtocol(final_depth_m=0.02)
    for gap in (0.180, 0.185, 1e6):
        with pytest.raises(ParameterError, match=r"template gap_m must be in \[0, 0.18\) m"):
            simulate_trial("gelatin-160", rng=np.random.default_rng(0), name="t1", protocol=proto,
                           template=GridTemplate(gap_m=gap))
    simulate_trial("gelatin-160", rng=np.random.default_rng(0), name="t1", protocol=proto,
                   template=GridTemplate(gap_m=0.179))
