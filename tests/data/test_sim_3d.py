"""Tests of the simulator's 3D mode with needle roll (needlefuse.data, issue 10).

Expected values come from independent sources: the planar simulation
(a separate code path: one plane, one load vector) rotated by hand, the
cantilever formulas ``P L^3 / (3 EI)`` and ``P z^2 (3L - z) / (6 EI)``, the
log format's de-rotation (log-format-v1 "Format 1.1", written out again here),
a direct quadrature of the spring loads, and hand-computed roll ramps.

The physics tests use the simulator's plain-array result (``_simulate``), so
they do not depend on the format-1.1 stream types; the tests of the typed
trial and of the ``simulate`` command skip until those types are present.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _reference import spring_k

from needlefuse.data import ForceTorqueStream, paper_needle
from needlefuse.data._sim_insertion import (
    DEFAULT_ROLL_OFFSET_RAD,
    InsertionProtocol,
    RollSchedule,
    _simulate,
    simulate_log,
    simulate_trial,
)
from needlefuse.data._sim_sensors import SensorModel
from needlefuse.data._sim_tissue import TissueLayer, TissuePreset
from needlefuse.model import ParameterError

NEEDLE = paper_needle()
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2
SHORT = InsertionProtocol(final_depth_m=0.06)
HAS_11_TYPES = "roll_rad" in {f.name for f in dataclasses.fields(ForceTorqueStream)}
needs_11 = pytest.mark.skipif(not HAS_11_TYPES, reason="format-1.1 stream types not merged yet")


def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(3000 + i)


def _de_rotate(wrench: np.ndarray, roll: np.ndarray) -> dict[str, np.ndarray]:
    """Both planes' base loads from a sensor-frame wrench, as log-format-v1 "Format 1.1" states them."""
    c, s = np.cos(roll), np.sin(roll)
    fx_w = c * wrench[:, 0] - s * wrench[:, 1]
    fy_w = s * wrench[:, 0] + c * wrench[:, 1]
    mx_w = c * wrench[:, 3] - s * wrench[:, 4]
    my_w = s * wrench[:, 3] + c * wrench[:, 4]
    return {"Fb_y": fy_w, "Mb_y": mx_w + C * fy_w, "Fb_x": fx_w, "Mb_x": -my_w + C * fx_w}


# -- the roll schedule ------------------------------------------------------------------


def test_roll_follows_a_cosine_ramp_centred_on_each_flip():
    r = RollSchedule(offset_rad=0.1, flips_m=(0.07, 0.09), flip_duration_s=0.2)
    # 0.2 s at 5 mm/s: each flip spans 1 mm of depth, centred on its depth
    b = np.array([0.0, 0.0695, 0.07, 0.07025, 0.0705, 0.08, 0.0905, 0.14])
    expected = 0.1 + np.array([0.0, 0.0, math.pi / 2, math.pi * (1 + math.sqrt(0.5)) / 2,
                               math.pi, math.pi, 2 * math.pi, 2 * math.pi])
    np.testing.assert_allclose(r.roll_rad(b, speed_m_per_s=0.005), expected, rtol=0, atol=1e-12)
    assert RollSchedule().offset_rad == pytest.approx(math.radians(4.0))
    assert DEFAULT_ROLL_OFFSET_RAD == RollSchedule().offset_rad


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(flips_m=(0.08, 0.07)), "increasing"),
        (dict(flips_m=(0.07, 0.07)), "increasing"),
        (dict(flips_m=(-0.01,)), "flips_m"),
        (dict(flips_m="abc"), "flips_m"),
        (dict(offset_rad=math.inf), "finite"),
        (dict(offset_rad=math.nan), "offset_rad"),
        (dict(flip_duration_s=0.0), "flip_duration_s"),
    ],
)
def test_bad_roll_schedules_are_parameter_errors(kwargs, words):
    with pytest.raises(ParameterError, match=words):
        RollSchedule(**kwargs)


@pytest.mark.parametrize(
    "flips, words",
    [
        ((0.0105,), "within"),   # before the logged insertion (10 mm pre-inserted) plus half a flip
        ((0.0595,), "within"),   # after the final depth less half a flip
        ((0.03, 0.031), "overlap"),
    ],
)
def test_flips_outside_the_logged_insertion_are_parameter_errors(flips, words):
    with pytest.raises(ParameterError, match=words):
        _simulate("gelatin-160", rng=_rng(), protocol=SHORT, roll=RollSchedule(flips_m=flips))


# -- constant roll = the planar simulation rotated ------------------------------------------


@pytest.mark.parametrize("tissue, theta", [("gelatin-194", 0.6), ("porcine-loin", -2.3)])
def test_a_constant_roll_is_the_planar_simulation_rotated(tissue, theta):
    roll = RollSchedule(offset_rad=theta)
    d = np.array([-math.sin(theta), math.cos(theta)])  # the bevel's world direction
    # full sensor noise: the F/T errors are in the sensor frame, so the logged
    # (sensor-frame) wrench must be the planar one, noise, drift and drops included
    planar = _simulate(tissue, rng=_rng(1), protocol=SHORT)
    rolled = _simulate(tissue, rng=_rng(1), protocol=SHORT, roll=roll)
    wp, wr = planar.ft["wrench"], rolled.ft["wrench"]
    assert np.array_equal(np.isnan(wp), np.isnan(wr))
    ok = ~np.isnan(wp)
    np.testing.assert_allclose(wr[ok], wp[ok], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rolled.ft["roll_rad"], theta)
    assert "roll_rad" not in planar.ft

    tp, tr = planar.truth, rolled.truth
    scale = np.abs(tp.grid_dofs[..., 0]).max()
    for j, dofs in enumerate((tr.grid_dofs_x, tr.grid_dofs)):
        np.testing.assert_allclose(dofs, d[j] * tp.grid_dofs, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(tr.path_x_m, d[0] * tp.path_m, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(tr.path_m, d[1] * tp.path_m, rtol=0, atol=1e-9 * scale)
    # the spec's de-rotation of the noise-free sensor wrench gives the rotated planar base loads
    loads = _de_rotate(tr.wrench, tr.roll_rad)
    fs = np.abs(tp.base_force_n).max()
    np.testing.assert_allclose(loads["Fb_y"], d[1] * tp.base_force_n, atol=1e-9 * fs)
    np.testing.assert_allclose(loads["Fb_x"], d[0] * tp.base_force_n, atol=1e-9 * fs)
    np.testing.assert_allclose(loads["Mb_y"], d[1] * tp.base_moment_nm, atol=1e-9 * fs * L)
    np.testing.assert_allclose(loads["Mb_x"], d[0] * tp.base_moment_nm, atol=1e-9 * fs * L)

    # noise-free sensors: ultrasound and camera see the rotated planar needle
    quiet = SensorModel.noiseless()
    planar = _simulate(tissue, rng=_rng(2), protocol=SHORT, sensors=quiet)
    rolled = _simulate(tissue, rng=_rng(2), protocol=SHORT, sensors=quiet, roll=roll)
    np.testing.assert_array_equal(rolled.us["z_m"], planar.us["z_m"])
    for key_r, j in (("deflection_x_m", 0), ("deflection_m", 1)):
        np.testing.assert_allclose(rolled.us[key_r], d[j] * planar.us["deflection_m"],
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(rolled.ref["tip"][key_r], d[j] * planar.ref["tip"]["deflection_m"],
                                   atol=1e-9 * scale)
        got, want = rolled.ref["shape"][key_r], d[j] * planar.ref["shape"]["deflection_m"]
        assert np.array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=1e-9 * scale)


# -- a tip load only: the cantilever formula in the turning bevel's direction -----------------


def _tip_force_only_tissue(modulus_pa: float = 45e3) -> TissuePreset:
    # no springs, a homogeneous layer without variation: only the bevel force acts
    return TissuePreset(
        name="air", layers=(TissueLayer("uniform", modulus_pa),), stiffness_ratio=0.0,
        bevel_force_per_pa=4e-6, bevel_cut_angle_rad=0.0, bevel_variation=0.0,
        pre_insertion_m=0.01)


def test_a_tip_load_only_bends_the_needle_towards_the_turning_bevel():
    p = 4e-6 * 45e3
    delta = p * L**3 / (3 * EI)
    roll = RollSchedule(offset_rad=0.3, flips_m=(0.025, 0.045), flip_duration_s=0.4)
    sim = _simulate(_tip_force_only_tissue(), rng=_rng(4), protocol=SHORT,
                    sensors=SensorModel.noiseless(), roll=roll)
    tr = sim.truth
    # at every FE solve, flips included: tip at delta (-sin, cos)(theta)
    th = tr.grid_roll_rad
    inside = tr.grid_depth_m > 0
    np.testing.assert_allclose(tr.grid_dofs_x[inside, -1, 0], -delta * np.sin(th[inside]),
                               rtol=0, atol=1e-7 * delta)
    np.testing.assert_allclose(tr.grid_dofs[inside, -1, 0], delta * np.cos(th[inside]),
                               rtol=0, atol=1e-7 * delta)
    assert th[-1] == pytest.approx(0.3 + 2 * math.pi)
    # the sensor turns with the bevel: its wrench is that of the planar cantilever
    # (Fy_S = P, Mx_S = -P (L + c)) at every roll; between FE solves during a flip the
    # world loads are interpolated, hence the looser bound there
    w, roll_t = sim.ft["wrench"], sim.ft["roll_rad"]
    np.testing.assert_array_equal(roll_t, roll.roll_rad(sim.ft["depth_m"], speed_m_per_s=0.005))
    flipping = np.zeros(roll_t.size, bool)
    for f in roll.flips_m:
        flipping |= np.abs(sim.ft["depth_m"] - f) < 0.001 + 1e-9
    for rows, tol in ((~flipping, 1e-7), (flipping, 1e-3)):
        np.testing.assert_allclose(w[rows, 1], p, rtol=0, atol=tol * p)
        np.testing.assert_allclose(w[rows, 3], -p * (L + C), rtol=0, atol=tol * p * L)
        np.testing.assert_allclose(w[rows][:, [0, 4]], 0.0, rtol=0, atol=tol * p * L)
        loads = _de_rotate(w[rows], roll_t[rows])
        s, c = np.sin(roll_t[rows]), np.cos(roll_t[rows])
        np.testing.assert_allclose(loads["Fb_x"], -p * s, atol=tol * p)
        np.testing.assert_allclose(loads["Mb_x"], p * L * s, atol=tol * p * L)
        np.testing.assert_allclose(loads["Fb_y"], p * c, atol=tol * p)
        np.testing.assert_allclose(loads["Mb_y"], -p * L * c, atol=tol * p * L)
    # the transverse ultrasound image sees both coordinates of the cantilever shape
    z = sim.us["z_m"]
    b_us = np.interp(sim.us["time_s"], sim.ft["time_s"], sim.ft["depth_m"])
    th_us = roll.roll_rad(b_us, speed_m_per_s=0.005)
    u = p * z**2 * (3 * L - z) / (6 * EI)
    far = np.all(np.abs(b_us[:, None] - np.array(roll.flips_m)) > 0.001, axis=1)
    np.testing.assert_allclose(sim.us["deflection_x_m"][far], -u[far] * np.sin(th_us[far]),
                               atol=1e-7 * delta)
    np.testing.assert_allclose(sim.us["deflection_m"][far], u[far] * np.cos(th_us[far]),
                               atol=1e-7 * delta)
    # and the stereo camera the tip
    tip = sim.ref["tip"]
    b_c = np.interp(tip["time_s"], sim.ft["time_s"], sim.ft["depth_m"])
    th_c = roll.roll_rad(b_c, speed_m_per_s=0.005)
    np.testing.assert_allclose(np.hypot(tip["deflection_x_m"], tip["deflection_m"]), delta, rtol=2e-4)
    far = np.all(np.abs(b_c[:, None] - np.array(roll.flips_m)) > 0.001, axis=1)
    np.testing.assert_allclose(tip["deflection_x_m"][far], -delta * np.sin(th_c[far]), atol=1e-7 * delta)


# -- equilibrium of both planes, in the middle of a flip ----------------------------------------


def test_both_planes_balance_the_spring_and_bevel_loads_during_a_flip():
    roll = RollSchedule(offset_rad=0.0, flips_m=(0.04,))
    sim = _simulate("porcine-loin", rng=_rng(5), protocol=SHORT,
                    sensors=SensorModel.noiseless(), roll=roll)
    tr = sim.truth
    j_mid = int(np.argmin(np.abs(tr.grid_depth_m - 0.04)))
    assert abs(tr.grid_roll_rad[j_mid] - math.pi / 2) < 0.3     # the bevel points about -x
    for j in (j_mid, tr.grid_depth_m.size - 1):
        b = tr.grid_depth_m[j]
        a = L - b
        z = np.linspace(a, L, 40001)
        s = z - a
        k = spring_k(tr, b, s)
        p = float(tr.tissue.bevel_force_n(b))
        direction = (-math.sin(tr.grid_roll_rad[j]), math.cos(tr.grid_roll_rad[j]))
        planes = ((tr.deflection_x, tr.path_x, tr.grid_base_force_x_n, tr.grid_base_moment_x_nm),
                  (tr.deflection, tr.path, tr.grid_base_force_n, tr.grid_base_moment_nm))
        # the load scale of both planes (the presets have no lateral tip force)
        scale = max(p, max(np.trapezoid(np.abs(k * (d(b, z) - pa(s))), z) for d, pa, _, _ in planes))
        for (defl, path, vb, mb), dj in zip(planes, direction):
            q = -k * (defl(b, z) - path(s))
            total = np.trapezoid(q, z) + p * dj
            moment = np.trapezoid(q * z, z) + p * dj * L
            assert vb[j] == pytest.approx(total, abs=3e-4 * scale)
            assert mb[j] == pytest.approx(-moment, abs=3e-4 * scale * L)


# -- flips steer; no flips still leave the plane -----------------------------------------------


def _mean_curvature(s: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    """Mean of y'' over [lo, hi] from the path's slope change (finite differences)."""
    slope = np.gradient(y, s)
    return float((np.interp(hi, s, slope) - np.interp(lo, s, slope)) / (hi - lo))


def test_a_flip_reverses_the_curvature_and_no_flip_still_leaves_the_plane():
    quiet = SensorModel.noiseless(include_us=False, include_reference=False)
    flipped = _simulate("gelatin-160", rng=_rng(6), sensors=quiet,
                        roll=RollSchedule(flips_m=(0.070, 0.105))).truth
    straight = _simulate("gelatin-160", rng=_rng(6), sensors=quiet, roll=RollSchedule()).truth
    s, y = flipped.path_depth_m, flipped.path_m
    slope = np.gradient(y, s)
    phi = flipped.tissue.bevel_cut_angle_rad
    # each flip turns the cut from +phi to -phi about the tip tangent (and, in
    # simulator version 3, the bevel's lateral tip force from +y to -y): the
    # path's slope drops by 2 phi or more across the first flip and rises across
    # the second, and between the flips the path bends far less than without
    before, between, after = (float(np.interp(d, s, slope)) for d in (0.066, 0.090, 0.115))
    assert before > 0 and after > 0 and between < 0.5 * before
    assert 1.5 * phi < before - float(np.interp(0.074, s, slope)) < 4.0 * phi
    assert after - float(np.interp(0.100, s, slope)) > 1.5 * phi
    # same tissue, same needle without flips: the path keeps rising, and it is
    # the flipped one's until the first flip
    s2, y2 = straight.path_depth_m, straight.path_m
    assert _mean_curvature(s2, y2, 0.078, 0.103) > 0
    assert _mean_curvature(s, y, 0.078, 0.103) < 0.5 * _mean_curvature(s2, y2, 0.078, 0.103)
    assert np.interp(0.103, s2, y2) > np.interp(0.072, s2, y2)
    np.testing.assert_allclose(np.interp(0.06, s, y), np.interp(0.06, s2, y2), rtol=1e-9)
    assert flipped.tip_deflection_m[-1] < 0.8 * straight.tip_deflection_m[-1]
    # the 4-degree bevel misalignment puts tan(4 deg) of the y deflection into x
    # (0.3-1.2 mm for the 4-16 mm deflections of the presets)
    x_end = straight.tip_deflection_x_m[-1]
    assert -1.2e-3 < x_end < -0.15e-3
    assert x_end / straight.tip_deflection_m[-1] == pytest.approx(-math.tan(DEFAULT_ROLL_OFFSET_RAD),
                                                                  rel=1e-6)
    assert np.all(np.abs(flipped.tip_deflection_x_m) < 1.5e-3)


# -- sensors in 3D -------------------------------------------------------------------------------


def test_x_measurements_have_the_documented_errors_and_y_data_do_not_depend_on_the_mode():
    s = SensorModel()
    prot = InsertionProtocol(final_depth_m=0.10)
    roll = RollSchedule(offset_rad=0.0, flips_m=(0.05,))
    sim = _simulate("gelatin-160", rng=_rng(7), protocol=prot, sensors=s, roll=roll)
    tr = sim.truth
    us = sim.us
    b = np.interp(us["time_s"], sim.ft["time_s"], sim.ft["depth_m"])
    err_x = us["deflection_x_m"] - tr.deflection_x(b, us["z_m"])
    err_y = us["deflection_m"] - tr.deflection(b, us["z_m"])
    for err in (err_x, err_y):
        out = np.abs(err) > 1.2e-3
        assert 0.0 < out.mean() < 0.08
        assert np.std(err[~out]) == pytest.approx(np.hypot(s.us_sigma_m, s.us_pixel_m / math.sqrt(12)),
                                                  rel=0.15)
    # an outlier is a wrong blob: off in both coordinates
    assert np.array_equal(np.abs(err_x) > 1.2e-3, np.abs(err_y) > 1.2e-3)
    tip = sim.ref["tip"]
    bc = np.interp(tip["time_s"], sim.ft["time_s"], sim.ft["depth_m"])
    ex = tip["deflection_x_m"] - np.interp(bc, tr.depth_m, tr.tip_deflection_x_m)
    assert np.std(ex) == pytest.approx(s.camera_sigma_m, rel=0.15)
    sh = sim.ref["shape"]
    assert sh["deflection_x_m"].shape == sh["deflection_m"].shape
    assert np.array_equal(np.isnan(sh["deflection_x_m"]), np.isnan(sh["z_m"]))
    # x is drawn after y: at roll 0 and without flips the y data are the planar ones
    flat = _simulate("gelatin-160", rng=_rng(8), protocol=SHORT, roll=RollSchedule(offset_rad=0.0))
    planar = _simulate("gelatin-160", rng=_rng(8), protocol=SHORT)
    np.testing.assert_array_equal(flat.us["time_s"], planar.us["time_s"])
    np.testing.assert_allclose(flat.us["deflection_m"], planar.us["deflection_m"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(flat.ref["tip"]["deflection_m"], planar.ref["tip"]["deflection_m"],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(flat.truth.tip_deflection_x_m, 0.0, atol=1e-15)


def test_a_fraction_of_detections_can_miss_x():
    roll = RollSchedule()
    full = _simulate("gelatin-194", rng=_rng(10), protocol=SHORT, roll=roll).us
    some = _simulate("gelatin-194", rng=_rng(10), protocol=SHORT, roll=roll,
                     sensors=SensorModel(us_x_missing_fraction=0.25)).us
    missing = np.isnan(some["deflection_x_m"])
    assert 0.15 < missing.mean() < 0.35 and not np.isnan(full["deflection_x_m"]).any()
    np.testing.assert_array_equal(some["deflection_x_m"][~missing], full["deflection_x_m"][~missing])
    np.testing.assert_array_equal(some["deflection_m"], full["deflection_m"])
    with pytest.raises(ParameterError, match="us_x_missing_fraction"):
        SensorModel(us_x_missing_fraction=1.5)


def test_a_planar_truth_has_no_x_plane():
    _, truth = simulate_trial("gelatin-160", rng=_rng(9), name="t", protocol=SHORT, return_truth=True)
    assert not truth.three_d and truth.roll_rad is None and truth.grid_dofs_x is None
    with pytest.raises(ParameterError, match="planar"):
        truth.deflection_x(0.03, L)


# -- typed trials, logs and the command line (need the format-1.1 types) --------------------------


@needs_11
def test_a_rolled_log_is_a_format_1_1_log_with_roll_and_x_data(tmp_path):
    from needlefuse.data import read_log, write_log

    roll = RollSchedule(flips_m=(0.03,))
    log = simulate_log("gelatin-194", n_trials=2, seed=3, protocol=SHORT, roll=roll)
    assert log.format_version == "1.1"
    t1 = log.trials["t1"]
    assert t1.ft.roll_rad.shape == t1.ft.time_s.shape
    assert t1.ft.roll_rad[0] == pytest.approx(DEFAULT_ROLL_OFFSET_RAD)
    assert t1.ft.roll_rad[-1] == pytest.approx(DEFAULT_ROLL_OFFSET_RAD + math.pi)
    assert t1.us.deflection_x_m.shape == t1.us.deflection_m.shape
    assert t1.reference.tip.deflection_x_m.shape == t1.reference.tip.deflection_m.shape
    assert t1.reference.shape.deflection_x_m.shape == t1.reference.shape.deflection_m.shape
    assert "flips at 30 mm" in t1.description
    path = tmp_path / "rolled.h5"
    write_log(log, path)
    back = read_log(path)
    assert back.format_version == "1.1"
    np.testing.assert_array_equal(back.trials["t1"].ft.roll_rad, t1.ft.roll_rad)
    np.testing.assert_array_equal(back.trials["t2"].us.deflection_x_m, log.trials["t2"].us.deflection_x_m)
    # without a roll schedule the log stays 1.0
    assert simulate_log("gelatin-194", n_trials=1, seed=3, protocol=SHORT).format_version == "1.0"


@needs_11
def test_simulate_command_in_3d(tmp_path):
    from typer.testing import CliRunner

    from needlefuse.cli import app
    from needlefuse.data import read_log

    out = tmp_path / "sim"
    res = CliRunner().invoke(app, ["simulate", str(out), "-t", "gelatin-160", "--trials", "1",
                                   "--final-depth-mm", "60", "--flip-at", "40", "--roll-offset-deg", "10"])
    assert res.exit_code == 0, res.output
    t1 = read_log(out / "gelatin-160.h5").trials["t1"]
    assert t1.ft.roll_rad[0] == pytest.approx(math.radians(10))
    assert t1.ft.roll_rad[-1] == pytest.approx(math.radians(10) + math.pi)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--flip-at", "5"], "--flip-at: a flip at 5 mm"),
        (["--flip-at", "30", "--flip-at", "30"], "given twice"),
        (["--flip-at", "30", "--flip-at", "31"], "overlap"),
        (["--roll-offset-deg", "inf"], "--roll-offset-deg"),
        (["--flip-at", "30", "--flip-duration-s", "0"], "--flip-duration-s"),
    ],
)
def test_simulate_command_rejects_bad_roll_options_before_writing(tmp_path, args, words):
    from typer.testing import CliRunner

    from needlefuse.cli import app

    out = tmp_path / "sim"
    res = CliRunner().invoke(app, ["simulate", str(out), "-t", "gelatin-160", "--trials", "1",
                                   "--final-depth-mm", "60", *args])
    assert res.exit_code == 2
    assert words in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()


@needs_11
def test_the_rotation_benchmark_rolls_the_planar_benchmark_s_tissues():
    from needlefuse.data import simulate_benchmark, simulate_rotation_benchmark

    kw = dict(seed=4, tissues=["porcine-loin"], n_trials=2, protocol=SHORT)
    rolled = simulate_rotation_benchmark(flips_m=(0.03,), **kw)["porcine-loin"]
    planar = simulate_benchmark(**kw)["porcine-loin"]
    assert rolled.format_version == "1.1" and planar.format_version == "1.0"
    for name in ("t1", "t2"):
        r, p = rolled.trials[name], planar.trials[name]
        # same tissue location (layer depths, bevel) as the planar trial of that seed
        assert r.description.startswith(p.description + "; 3D: roll offset 4.00 deg")
        assert r.ft.roll_rad[-1] == pytest.approx(DEFAULT_ROLL_OFFSET_RAD + math.pi)
        assert r.ft.roll_rad.min() == pytest.approx(DEFAULT_ROLL_OFFSET_RAD)
