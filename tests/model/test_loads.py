"""The closed forms of eqs. 1-11 against independent truth.

Truth comes from textbook cantilever results (Gere & Timoshenko tables), a
numerical solution of ``EI u'''' = q`` (shooting with scipy's ``solve_ivp``), and eq. 13's
matrix written out literally.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from needlefuse.model import LoadModel, Needle, PointLoad, PolynomialLoad

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
L = NEEDLE.length_m
EI = NEEDLE.flexural_rigidity_nm2
Z = np.linspace(0.0, L, 41)


def test_uniform_load_over_whole_needle_matches_textbook():
    q = 2.5
    u = LoadModel.polynomial(0).shape_map(NEEDLE, L, Z) @ [q]
    textbook = q * Z**2 * (6 * L**2 - 4 * L * Z + Z**2) / (24 * EI)
    np.testing.assert_allclose(u, textbook, rtol=1e-12, atol=1e-15)
    assert u[-1] == pytest.approx(q * L**4 / (8 * EI), rel=1e-12)


def test_tip_load_matches_textbook():
    p = 0.3
    model = LoadModel((PointLoad("tip"),))
    u = model.shape_map(NEEDLE, 0.1, Z) @ [p]
    np.testing.assert_allclose(u, p * Z**2 * (3 * L - Z) / (6 * EI), rtol=1e-12)
    assert u[-1] == pytest.approx(p * L**3 / (3 * EI), rel=1e-12)
    theta = model.field_map("slope", NEEDLE, 0.1, L) @ [p]
    assert theta == pytest.approx(p * L**2 / (2 * EI), rel=1e-12)


def test_triangular_loads_match_textbook():
    w0 = 4.0
    m1 = LoadModel.polynomial(1)
    g = m1.tip_map(NEEDLE, L)
    # increasing from 0 at the clamp to w0 at the tip: 11 w0 L^4 / (120 EI)
    assert g @ [0.0, w0] == pytest.approx(11 * w0 * L**4 / (120 * EI), rel=1e-12)
    # decreasing from w0 at the clamp to 0 at the tip: w0 L^4 / (30 EI)
    assert g @ [w0, -w0] == pytest.approx(w0 * L**4 / (30 * EI), rel=1e-12)


def test_partial_uniform_load_matches_textbook():
    q, b = 1.5, 0.07
    a = L - b
    tip = LoadModel.polynomial(0).tip_map(NEEDLE, b) @ [q]
    assert tip == pytest.approx(q / (24 * EI) * (3 * L**4 - 4 * a**3 * L + a**4), rel=1e-12)


def test_centroid_point_load_matches_textbook_point_load():
    p_n, b = 0.2, 0.08
    pos = L - b / 2
    model = LoadModel((PointLoad("centroid"),))
    u = model.shape_map(NEEDLE, b, Z) @ [p_n]
    textbook = np.where(
        Z <= pos, p_n * Z**2 * (3 * pos - Z) / (6 * EI), p_n * pos**2 * (3 * Z - pos) / (6 * EI)
    )
    np.testing.assert_allclose(u, textbook, rtol=1e-12, atol=1e-16)


def test_eq13_matrix_literally():
    m3 = LoadModel.polynomial(1, tip_load=False)
    for b in (0.01, 0.069, 0.14, 0.19):
        c = np.array([[b, b / 2], [b * (-L + b / 2), b / 2 * (-L + b / 3)]])
        np.testing.assert_allclose(m3.base_map(NEEDLE, b), c, rtol=1e-14)


def _bvp_truth(q_func, tip_force, breakpoint):
    """Solve ``EI u'''' = q`` numerically by shooting, independent of the closed forms.

    u(0) = u'(0) = 0; the unknown u''(0), u'''(0) are fixed by EI u''(L) = 0 and
    EI u'''(L) = -F_t.  Integration is split at the entry point, where q jumps.
    Returns a callable z -> [u, u', u'', u'''].
    """

    def integrate(y0, with_load):
        def rhs(z, y):
            return [y[1], y[2], y[3], (q_func(z) / EI) if with_load else 0.0]

        pieces = []
        start = np.asarray(y0, float)
        for lo, hi in ((0.0, breakpoint), (breakpoint, L)):
            if hi - lo < 1e-12:
                continue
            s = solve_ivp(rhs, (lo, hi), start, rtol=1e-12, atol=1e-15, dense_output=True, method="DOP853")
            pieces.append((lo, hi, s.sol))
            start = s.y[:, -1]
        return pieces, start

    _, end_p = integrate([0, 0, 0, 0], True)
    _, end_a = integrate([0, 0, 1, 0], False)
    _, end_b = integrate([0, 0, 0, 1], False)
    a_mat = np.array([[end_a[2], end_b[2]], [end_a[3], end_b[3]]])
    rhs_v = np.array([0.0 - end_p[2], -tip_force / EI - end_p[3]])
    c2, c3 = np.linalg.solve(a_mat, rhs_v)
    pieces, _ = integrate([0, 0, c2, c3], True)

    def sol(z):
        z = np.atleast_1d(np.asarray(z, float))
        out = np.empty((4, z.size))
        for lo, hi, f in pieces:
            m = (z >= lo) & (z <= hi)
            if m.any():
                out[:, m] = f(z[m])
        return out

    return sol


@pytest.mark.parametrize("seed", range(6))
def test_random_polynomial_loads_match_numerical_beam_equation(seed):
    rng = np.random.default_rng(seed)
    order = int(rng.integers(0, 4))
    tip = bool(rng.integers(0, 2))
    b = float(rng.uniform(0.02, L))
    a = L - b
    model = LoadModel.polynomial(order, tip_load=tip)
    p = rng.normal(0, 5, model.n_params)
    if tip:
        p[-1] = rng.normal(0, 0.3)
    qs = p[: order + 1]

    def q_func(z):
        s = np.clip(z - a, 0, None)
        return np.where(z > a, sum(qi * (s / b) ** i for i, qi in enumerate(qs)), 0.0)

    sol = _bvp_truth(q_func, p[-1] if tip else 0.0, a)
    y = sol(Z)
    np.testing.assert_allclose(model.shape_map(NEEDLE, b, Z) @ p, y[0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(model.field_map("slope", NEEDLE, b, Z) @ p, y[1], rtol=1e-6, atol=1e-8)
    # paper conventions (eqs. 6, 8): -M = EI u'', -V = EI u'''
    np.testing.assert_allclose(
        model.field_map("moment", NEEDLE, b, Z) @ p, -EI * y[2], rtol=1e-6, atol=1e-8
    )
    inner = Z[(Z < a - 1e-3) | (Z > a + 1e-3)][:-1]
    np.testing.assert_allclose(
        model.field_map("shear", NEEDLE, b, inner) @ p, -EI * sol(inner)[3], rtol=1e-5, atol=1e-7
    )
    f_b, m_b = model.base_map(NEEDLE, b) @ p
    assert f_b == pytest.approx(-EI * sol(0.0)[3, 0], rel=1e-6, abs=1e-9)
    assert m_b == pytest.approx(-EI * sol(0.0)[2, 0], rel=1e-6, abs=1e-9)


def test_base_loads_are_total_load_and_minus_moment_about_clamp_tip():
    rng = np.random.default_rng(7)
    for order in range(4):
        model = LoadModel.polynomial(order, tip_load=True)
        b = rng.uniform(0.01, L)
        p = rng.normal(size=model.n_params)
        zz = np.linspace(L - b + 1e-12, L, 20001)
        q = model.load_density(p, NEEDLE, b, zz)
        total = np.trapezoid(q, zz) + p[-1]
        moment = np.trapezoid(q * zz, zz) + p[-1] * L
        f_b, m_b = model.base_map(NEEDLE, b) @ p
        assert f_b == pytest.approx(total, rel=1e-6)
        assert m_b == pytest.approx(-moment, rel=1e-6)


@pytest.mark.parametrize(
    "component",
    [PolynomialLoad(0), PolynomialLoad(1), PolynomialLoad(3), PointLoad("tip"), PointLoad("centroid")],
)
def test_boundary_conditions(component):
    model = LoadModel((component,))
    b = np.array([0.0, 0.01, 0.1, L])
    assert np.allclose(model.field_map("shear", NEEDLE, b, L), 0.0, atol=1e-15)
    assert np.allclose(model.field_map("moment", NEEDLE, b, L), 0.0, atol=1e-15)
    assert np.allclose(model.field_map("slope", NEEDLE, b, 0.0), 0.0, atol=1e-15)
    assert np.allclose(model.field_map("deflection", NEEDLE, b, 0.0), 0.0, atol=1e-15)


def test_derivative_chain_is_consistent():
    """theta = du/dz and -M = EI du^2/dz^2, checked by finite differences."""
    model = LoadModel.polynomial(2, tip_load=True)
    p = np.array([1.0, -2.0, 0.5, 0.1])
    zz = np.linspace(0, L, 20001)
    u = model.shape_map(NEEDLE, 0.12, zz) @ p
    th = model.field_map("slope", NEEDLE, 0.12, zz) @ p
    mo = model.field_map("moment", NEEDLE, 0.12, zz) @ p
    np.testing.assert_allclose(np.gradient(u, zz)[1:-1], th[1:-1], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.gradient(th, zz)[2:-2] * EI, -mo[2:-2], rtol=1e-4, atol=1e-7)


def test_zero_depth_gives_no_distributed_load_and_finite_maps():
    model = LoadModel.polynomial(2, tip_load=True)
    g = model.shape_map(NEEDLE, 0.0, Z)
    assert np.all(np.isfinite(g))
    assert np.allclose(g[:, :3], 0.0)


def test_maps_are_vectorised_over_depths():
    model = LoadModel.polynomial(1, tip_load=True)
    b = np.linspace(0.01, 0.14, 7)
    stacked = model.shape_map(NEEDLE, b, Z)
    assert stacked.shape == (7, Z.size, 3)
    for k, bk in enumerate(b):
        np.testing.assert_allclose(stacked[k], model.shape_map(NEEDLE, bk, Z), rtol=1e-15)
    per_sample = model.shape_map(NEEDLE, b, np.full((7, 1), 0.18))
    np.testing.assert_allclose(per_sample[:, 0], stacked[:, -1] * 0 + model.shape_map(NEEDLE, b, 0.18))
    assert model.base_map(NEEDLE, b).shape == (7, 2, 3)
    assert model.tip_map(NEEDLE, b).shape == (7, 3)


def test_invalid_models():
    with pytest.raises(ValueError, match="order"):
        LoadModel.polynomial(-1)
    with pytest.raises(ValueError, match="quantity"):
        LoadModel.polynomial(0).field_map("twist", NEEDLE, 0.1, Z)
    with pytest.raises(ValueError):
        PointLoad("middle")


@pytest.mark.parametrize(
    "model",
    [LoadModel.polynomial(3, tip_load=True), LoadModel((PointLoad("centroid"), PointLoad("tip")))],
)
def test_tip_map_is_the_shape_map_at_the_tip(model):
    b = np.linspace(0.0, L, 11)
    np.testing.assert_allclose(
        model.tip_map(NEEDLE, b),
        model.shape_map(NEEDLE, b, np.full((11, 1), L))[:, 0],
        rtol=1e-12,
        atol=1e-18,
    )
