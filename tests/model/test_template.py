"""The grid template as a point load at z_g = L - b - gap (log format 1.1).

Truth: textbook cantilever formulas written out here (a point load P at p
gives u(z) = P z^2 (3p - z) / (6 EI) for z <= p and P p^2 (3z - p) / (6 EI)
beyond; a uniform load q on (a, L] gives the tip q (3L^4 - 4 a^3 L + a^4) /
(24 EI)), the base wrench from statics (sum of forces, moments r x F about the
sensor centre), and linear algebra on the maps (rank, null space).
"""

import numpy as np
import pytest

from needlefuse.model import (
    PAPER_MODELS,
    ClosedFormEstimator,
    ForceTorqueStream,
    Needle,
    UnidentifiableError,
    point_load_response,
    template_position_m,
    template_reaction,
    world_base_loads,
)

L, C, EI = 0.19, 0.05275, 0.0207
NEEDLE = Needle(length_m=L, clamp_offset_m=C, flexural_rigidity_nm2=EI)


def _point_u(P, p, z):
    """Textbook cantilever deflection at z for a point load P at p."""
    z = np.asarray(z, dtype=float)
    return np.where(z <= p, P * z**2 * (3 * p - z), P * p**2 * (3 * z - p)) / (6 * EI)


def _wrench(forces_y, forces_x=()):
    """World-frame wrench (roll 0) of lateral point forces [(P, z)], statics about
    the sensor centre at z = -c: M = r x F with r = (0, 0, z + c)."""
    w = np.zeros(6)
    for P, z in forces_y:
        w[1] += P
        w[3] += -(z + C) * P  # (r x F)_x = -r_z F_y
    for P, z in forces_x:
        w[0] += P
        w[4] += (z + C) * P  # (r x F)_y = r_z F_x
    return w


def test_template_position():
    zg = template_position_m(L, [0.05, 0.10, 0.17, 0.2, np.nan], 0.02)
    assert zg[0] == pytest.approx(0.12) and zg[1] == pytest.approx(0.07)
    assert np.isnan(zg[2:]).all()  # z_g = 0 exactly, behind the clamp, NaN depth: not acting
    assert template_position_m(L, 0.1, 0.0) == pytest.approx(0.09)  # gap 0: hole at the entry point


@pytest.mark.parametrize("name", list(PAPER_MODELS))
def test_template_force_alone_is_its_own_bending(name):
    """No tissue load, only the template force: both planes' tips and shapes are
    the textbook point load at z_g, the tissue loads come out zero."""
    b, gap, ry, rx = np.array([0.04, 0.08]), 0.02, np.array([-0.2, 0.15]), np.array([0.07, -0.3])
    zg = L - b - gap
    w = np.stack([_wrench([(ry[i], zg[i])], [(rx[i], zg[i])]) for i in range(2)])
    z = np.linspace(0.0, L, 9)
    est = ClosedFormEstimator(NEEDLE, name).estimate_wrench(
        b, w, z, template_gap_m=gap, template_force=np.stack([rx, ry], axis=1))
    np.testing.assert_allclose(est.params, 0.0, atol=1e-9)
    np.testing.assert_allclose(est.params_x, 0.0, atol=1e-9)
    np.testing.assert_allclose(est.tip_m, ry * zg**2 * (3 * L - zg) / (6 * EI), rtol=1e-9)
    np.testing.assert_allclose(est.tip_x_m, rx * zg**2 * (3 * L - zg) / (6 * EI), rtol=1e-9)
    for i in range(2):
        np.testing.assert_allclose(est.shape_m[i], _point_u(ry[i], zg[i], z), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(est.shape_x_m[i], _point_u(rx[i], zg[i], z), rtol=1e-9, atol=1e-15)
        # shape_at adds the template too
        np.testing.assert_allclose(est.shape_at(NEEDLE, i, z), _point_u(ry[i], zg[i], z),
                                   rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(est.shape_at(NEEDLE, i, z, "x"), _point_u(rx[i], zg[i], z),
                                   rtol=1e-9, atol=1e-15)


def test_tissue_loads_plus_template_superpose():
    """A tip force (exact for models 1, 2) or a uniform load (exact for model 3) plus
    the template force: the estimate is the sum of the two textbook deflections."""
    b, gap, P, R = 0.09, 0.03, 0.25, -0.18
    a, zg = L - b, L - b - gap
    w_tip = _wrench([(P, L), (R, zg)])
    tpl = np.array([[0.0, R]])
    for name in ("model1", "model2"):
        e = ClosedFormEstimator(NEEDLE, name).estimate_wrench(
            [b], w_tip[None], template_gap_m=gap, template_force=tpl)
        assert e.tip_m[0] == pytest.approx(P * L**3 / (3 * EI) + _point_u(R, zg, L), rel=1e-9)
    q = 2.0  # N/m on (a, L]: resultant q b at a + b/2
    w_q = _wrench([(q * b, a + b / 2), (R, zg)])
    e = ClosedFormEstimator(NEEDLE, "model3").estimate_wrench(
        [b], w_q[None], template_gap_m=gap, template_force=tpl)
    uniform_tip = q * (3 * L**4 - 4 * a**3 * L + a**4) / (24 * EI)
    assert e.tip_m[0] == pytest.approx(uniform_tip + _point_u(R, zg, L), rel=1e-9)
    np.testing.assert_allclose(e.params[0], [q, 0.0], atol=1e-9)
    # ignoring the template (reading it as a free cantilever) is far off
    free = ClosedFormEstimator(NEEDLE, "model3").estimate_wrench([b], w_q[None])
    assert abs(free.tip_m[0] - e.tip_m[0]) > 1e-4


def test_rolled_sensor_and_template():
    """The template force is in W; the wrench in the rolled sensor frame."""
    b, gap, th = 0.07, 0.02, 1.1
    zg = L - b - gap
    ry, rx, P = -0.1, 0.05, 0.2
    ww = _wrench([(P, L), (ry, zg)], [(rx, zg)])
    ct, st = np.cos(th), np.sin(th)
    ws = ww.copy()  # sensor = R(theta)^T world
    ws[0], ws[1] = ct * ww[0] + st * ww[1], -st * ww[0] + ct * ww[1]
    ws[3], ws[4] = ct * ww[3] + st * ww[4], -st * ww[3] + ct * ww[4]
    e = ClosedFormEstimator(NEEDLE, "model2").estimate_wrench(
        [b], ws[None], roll_rad=[th], template_gap_m=gap, template_force=[[rx, ry]])
    assert e.tip_m[0] == pytest.approx(P * L**3 / (3 * EI) + _point_u(ry, zg, L), rel=1e-9)
    assert e.tip_x_m[0] == pytest.approx(_point_u(rx, zg, L), rel=1e-9)


@pytest.mark.parametrize("name", list(PAPER_MODELS))
def test_unsensed_template_refuses(name):
    est = ClosedFormEstimator(NEEDLE, name)
    b = np.linspace(0.01, 0.15, 20)
    w = np.tile(_wrench([(0.1, L)]), (20, 1))
    with pytest.raises(UnidentifiableError, match="template"):
        est.estimate_wrench(b, w, template_gap_m=0.02)
    ft = ForceTorqueStream(time_s=np.arange(20.0), depth_m=b, wrench=w)
    with pytest.raises(UnidentifiableError, match="ultrasound"):
        est.estimate_stream(ft, template_gap_m=0.02)
    # a template that never reaches the free needle (z_g <= 0 throughout) changes nothing
    far = est.estimate_stream(ft, template_gap_m=0.2)
    plain = est.estimate_stream(ft, template_gap_m=None)
    np.testing.assert_array_equal(far.tip_m, plain.tip_m)
    assert far.template is None


def test_dropped_template_rows_and_the_end_of_the_template():
    """A NaN template row gives no estimate while z_g > 0; once z_g <= 0 the
    template force (measured or not) is not a load on the free needle."""
    gap = 0.06
    b = np.array([0.05, 0.08, 0.12, 0.14, 0.16])  # z_g = 0.08, 0.05, 0.01, <0, <0
    P = 0.1
    w = np.tile(_wrench([(P, L)]), (5, 1))
    tpl = np.zeros((5, 2))
    tpl[1] = np.nan
    tpl[4] = np.nan  # template no longer acts there: irrelevant
    tpl[3] = [0.5, 0.5]  # likewise: not a load on the needle
    e = ClosedFormEstimator(NEEDLE, "model2").estimate_wrench(
        b, w, template_gap_m=gap, template_force=tpl)
    assert np.isnan(e.tip_m[1]) and np.isnan(e.tip_x_m[1])
    keep = [0, 2, 3, 4]
    np.testing.assert_allclose(e.tip_m[keep], P * L**3 / (3 * EI), rtol=1e-9)
    np.testing.assert_allclose(e.tip_x_m[keep], 0.0, atol=1e-12)


def test_tissue_wrench_gives_the_tissue_base_loads():
    rng = np.random.default_rng(3)
    b = rng.uniform(0.01, 0.16, 50)
    w = rng.normal(0, 0.1, (50, 6))
    f = rng.normal(0, 0.2, (50, 2))
    f[7] = np.nan
    tpl = template_reaction(NEEDLE, b, 0.02, f)
    want = tpl.tissue_base_loads(*world_base_loads(w, None, C))
    tw = tpl.tissue_wrench(w, C)
    got = world_base_loads(tw, None, C)
    for g, x in zip(got, want):
        np.testing.assert_allclose(g, x, rtol=1e-12, atol=1e-15)
    acting = np.isfinite(tpl.position_m)
    assert np.isnan(tw[7]).all() == bool(acting[7])


def _into_sensor(w, theta):
    """World-frame wrench rows into a sensor rolled by theta (R(theta)^T, by hand)."""
    ct, st = np.cos(theta), np.sin(theta)
    out = np.array(w, dtype=float)
    for a, b in ((0, 1), (3, 4)):  # [Fx, Fy] and [Mx, My] turn alike; Fz, Mz stay
        out[:, a] = ct * w[:, a] + st * w[:, b]
        out[:, b] = -st * w[:, a] + ct * w[:, b]
    return out


def test_tissue_wrench_in_a_rolled_sensor_frame_is_the_rolled_world_one():
    # taking the template out commutes with the roll: rows read by a sensor rolled by theta
    # give the world-frame result turned by R(theta)^T (every component, per row)
    rng = np.random.default_rng(4)
    n = 40
    b = rng.uniform(0.01, 0.16, n)
    w = rng.normal(0, 0.1, (n, 6))
    f = rng.normal(0, 0.2, (n, 2))
    theta = rng.uniform(-np.pi, np.pi, n)
    tpl = template_reaction(NEEDLE, b, 0.02, f)
    assert np.isfinite(tpl.position_m).sum() > n // 2  # the template acts on most rows
    got = tpl.tissue_wrench(_into_sensor(w, theta), C, roll_rad=theta)
    want = _into_sensor(tpl.tissue_wrench(w, C), theta)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    # a quarter turn by hand: the sensor's x axis is the world's y axis
    q = tpl.tissue_wrench(_into_sensor(w, np.full(n, np.pi / 2)), C, roll_rad=np.full(n, np.pi / 2))
    world = tpl.tissue_wrench(w, C)
    np.testing.assert_allclose(q[:, [0, 1, 3, 4]], np.column_stack(
        [world[:, 1], -world[:, 0], world[:, 4], -world[:, 3]]), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("name", list(PAPER_MODELS))
def test_rank_and_null_space_of_tissue_plus_template(name):
    """(p, R) -> (F_b, M_b) has rank 2 with a one-dimensional null space: the
    base wrench cannot separate the template reaction from the tissue loads.
    The hole constraint u(z_g) = 0 depends on (F_b, M_b) only (the segment
    [0, z_g] carries no load), so it adds nothing: along the null direction
    the base loads and the whole shape on [0, z_g] stay put, the tip moves."""
    model = PAPER_MODELS[name]
    rng = np.random.default_rng(0)
    for b in (0.02, 0.06, 0.11, 0.15):
        zg = L - b - 0.02
        H = model.base_map(NEEDLE, b)  # 2 x 2
        A = np.column_stack([H, [1.0, -zg]])  # template column: F_b += R, M_b -= R z_g
        s = np.linalg.svd(A, compute_uv=False)
        assert s[1] / s[0] > 1e-6  # rank 2 ...
        _, _, vt = np.linalg.svd(A)
        n = vt[-1]  # ... and a one-dimensional null space, spanned by n
        np.testing.assert_allclose(A @ n, 0.0, atol=1e-12)
        # R takes part in it (H alone is regular, so it must)
        assert np.linalg.matrix_rank(H) == 2 and abs(n[2]) > 1e-6
        n = n * (0.1 / n[2])  # scaled to a 0.1 N change of the template reaction

        def shape(theta, z, b=b, zg=zg):
            g = model.shape_map(NEEDLE, b, z)
            return g @ theta[:2] + theta[2] * point_load_response("deflection", zg, z) / EI

        theta = np.concatenate([rng.normal(0, 1.0, 2), rng.normal(0, 0.2, 1)])
        z_before = np.linspace(0.0, zg, 7)
        for t in (-0.3, 0.7):
            other = theta + t * n
            np.testing.assert_allclose(A @ other, A @ theta, atol=1e-12)
            np.testing.assert_allclose(shape(other, z_before), shape(theta, z_before),
                                       rtol=1e-9, atol=1e-12)
            # ... but not the tip: >= 10 um for a 0.03 N change of R
            assert abs(shape(other, np.array([L]))[0] - shape(theta, np.array([L]))[0]) > 1e-5
        # u(z_g) from the base loads alone: EI u(z_g) = -(M_b z_g^2 / 2 + F_b z_g^3 / 6)
        fb, mb = A @ theta
        assert shape(theta, np.array([zg]))[0] == pytest.approx(
            -(mb * zg**2 / 2 + fb * zg**3 / 6) / EI, rel=1e-9)
        # the stacked system (base wrench + hole constraint as a row) still has rank 2
        g_hole = np.concatenate([model.shape_map(NEEDLE, b, zg),
                                 [point_load_response("deflection", zg, zg) / EI]])
        assert np.linalg.matrix_rank(np.vstack([A, g_hole]), tol=1e-9 * np.abs(A).max()) == 2
