"""World frame and de-rotation of the sensor-frame wrench (log format 1.1).

Truth here is the spec's worked example and the cross product r x F written
out in the test, not needlefuse's own formulas.
"""

import numpy as np
import pytest

from needlefuse.model import (
    ClosedFormEstimator,
    Needle,
    base_loads,
    world_base_loads,
    world_wrench,
)

L, C = 0.19, 0.05275
NEEDLE = Needle(length_m=L, clamp_offset_m=C, flexural_rigidity_nm2=0.0207)


def _sensor_reading(force_w, z_from_clamp, theta):
    """What the sensor reads for a lateral force ``force_w = (Fx, Fy)`` in W
    acting at ``z`` (from the clamp tip) with the needle rolled by theta:
    the moment about the sensor centre is r x F with r = (0, 0, z + c) in W,
    both vectors then expressed in the sensor frame (rotated by -theta)."""
    r = np.array([0.0, 0.0, z_from_clamp + C])
    f = np.array([force_w[0], force_w[1], 0.0])
    m = np.cross(r, f)
    ct, st = np.cos(theta), np.sin(theta)
    to_sensor = np.array([[ct, st], [-st, ct]])  # R(theta)^T
    fs = to_sensor @ f[:2]
    ms = to_sensor @ m[:2]
    return np.array([fs[0], fs[1], 0.0, ms[0], ms[1], 0.0])


def test_spec_worked_example():
    P = 0.37
    w = np.array([[P, 0.0, 0.0, 0.0, P * (L + C), 0.0]])  # the spec's numbers, theta = pi/2
    # the hand-written reading agrees with the spec's
    np.testing.assert_allclose(_sensor_reading((0.0, P), L, np.pi / 2), w[0], atol=1e-15)
    fb_y, mb_y, fb_x, mb_x = world_base_loads(w, np.array([np.pi / 2]), C)
    assert fb_y[0] == pytest.approx(P, abs=1e-15)
    assert mb_y[0] == pytest.approx(-P * L, abs=1e-15)
    assert abs(fb_x[0]) < 1e-15 and abs(mb_x[0]) < 1e-15
    # and the closed form reads a pure tip load P L^3 / 3EI in y, nothing in x
    e = ClosedFormEstimator(NEEDLE, "model2").estimate_wrench([0.1], w, roll_rad=[np.pi / 2])
    assert e.tip_m[0] == pytest.approx(P * L**3 / (3 * NEEDLE.flexural_rigidity_nm2), rel=1e-12)
    assert abs(e.tip_x_m[0]) < 1e-15
    np.testing.assert_allclose(e.params[0], [0.0, P], atol=1e-12)
    np.testing.assert_allclose(e.params_x[0], [0.0, 0.0], atol=1e-12)


def test_x_plane_sign_tip_force():
    """A tip force P along +x_W at roll 0: F_b = P, M_b = -P L in plane x (deflection +x)."""
    P = 0.2
    w = _sensor_reading((P, 0.0), L, 0.0)[None, :]
    assert w[0, 4] == pytest.approx(P * (L + C))  # My = +P (L + c) by r x F
    fb_y, mb_y, fb_x, mb_x = world_base_loads(w, None, C)
    assert fb_x[0] == pytest.approx(P) and mb_x[0] == pytest.approx(-P * L)
    assert fb_y[0] == 0.0 and mb_y[0] == 0.0


@pytest.mark.parametrize("theta", [0.3, -1.2, np.pi, 2.5 * np.pi])
def test_point_loads_any_roll(theta):
    """Two point loads in W at any roll: each plane gets its own total force and moment."""
    fa, za = (0.11, -0.07), 0.12
    fb, zb = (-0.03, 0.25), 0.17
    w = (_sensor_reading(fa, za, theta) + _sensor_reading(fb, zb, theta))[None, :]
    fb_y, mb_y, fb_x, mb_x = world_base_loads(w, np.array([theta]), C)
    assert fb_y[0] == pytest.approx(fa[1] + fb[1], abs=1e-14)
    assert mb_y[0] == pytest.approx(-(fa[1] * za + fb[1] * zb), abs=1e-14)
    assert fb_x[0] == pytest.approx(fa[0] + fb[0], abs=1e-14)
    assert mb_x[0] == pytest.approx(-(fa[0] * za + fb[0] * zb), abs=1e-14)


def test_constant_roll_gives_unrolled_estimates():
    """A wrench rolled by a constant angle gives the world-frame loads (and
    estimates) of the unrolled wrench."""
    rng = np.random.default_rng(3)
    n = 400
    world = rng.normal(scale=[0.1, 0.1, 0.5, 0.02, 0.02, 0.001], size=(n, 6))
    world[7] = np.nan  # a dropped row stays dropped
    depth = np.linspace(0.0, 0.15, n)
    for theta in (0.7, np.pi, -2.0):
        ct, st = np.cos(theta), np.sin(theta)
        sensor = world.copy()
        sensor[:, 0] = ct * world[:, 0] + st * world[:, 1]
        sensor[:, 1] = -st * world[:, 0] + ct * world[:, 1]
        sensor[:, 3] = ct * world[:, 3] + st * world[:, 4]
        sensor[:, 4] = -st * world[:, 3] + ct * world[:, 4]
        rolled = world_base_loads(sensor, np.full(n, theta), C)
        plain = world_base_loads(world, None, C)
        for a, b in zip(rolled, plain):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)
        np.testing.assert_allclose(world_wrench(sensor, np.full(n, theta)), world, atol=1e-14)
        for model in ("model1", "model2", "model3"):
            est = ClosedFormEstimator(NEEDLE, model)
            r = est.estimate_wrench(depth, sensor, roll_rad=np.full(n, theta))
            p = est.estimate_wrench(depth, world)
            np.testing.assert_allclose(r.tip_m, p.tip_m, rtol=1e-9, atol=1e-13)
            np.testing.assert_allclose(r.tip_x_m, p.tip_x_m, rtol=1e-9, atol=1e-13)
            assert np.isnan(r.tip_m[7]) and np.isnan(r.tip_x_m[7])


def test_roll_none_is_bit_identical_to_base_loads():
    rng = np.random.default_rng(5)
    w = rng.normal(size=(50, 6))
    w[3] = np.nan
    fb_y, mb_y, _, _ = world_base_loads(w, None, C)
    f, m = base_loads(w, C)
    assert np.array_equal(fb_y, f, equal_nan=True) and np.array_equal(mb_y, m, equal_nan=True)
    depth = np.linspace(0.01, 0.1, 50)
    est = ClosedFormEstimator(NEEDLE, "model3")
    a = est.estimate_wrench(depth, w)
    b = est.estimate(depth, f, m)
    assert np.array_equal(a.tip_m, b.tip_m, equal_nan=True)
    assert np.array_equal(a.params, b.params, equal_nan=True)


def test_flip_schedule_and_shape_x():
    """A 180-degree flip mid-insertion: the world-frame estimate does not flip."""
    P = 0.05
    n = 20
    theta = np.where(np.arange(n) < 10, 0.0, np.pi)
    w = np.stack([_sensor_reading((0.3 * P, P), L, t) for t in theta])
    est = ClosedFormEstimator(NEEDLE, "model2").estimate_wrench(
        np.full(n, 0.08), w, z_m=np.array([L]), roll_rad=theta)
    tip = P * L**3 / (3 * NEEDLE.flexural_rigidity_nm2)
    np.testing.assert_allclose(est.tip_m, tip, rtol=1e-10)
    np.testing.assert_allclose(est.tip_x_m, 0.3 * tip, rtol=1e-10)
    np.testing.assert_allclose(est.shape_x_m[:, 0], est.tip_x_m, rtol=1e-12)
    assert est.shape_at(NEEDLE, 3, np.array([L]), plane="x")[0] == pytest.approx(0.3 * tip, rel=1e-10)
