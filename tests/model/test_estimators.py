"""The paper's closed-form estimators (eq. 13 and Model 1) against hand-derived cases."""

import numpy as np
import pytest

from needlefuse.model import (
    MIN_DEPTH_M,
    ClosedFormEstimator,
    LoadModel,
    Needle,
    UnidentifiableError,
    base_loads,
)

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2


def test_wrench_worked_example_of_the_log_format():
    """A tip force P: Fy = P, Mx = -P (L + c) -> F_b = P, M_b = -P L, tip P L^3 / 3EI."""
    p = 0.25
    wrench = np.array([[0.0, p, 1.0, -p * (L + C), 0.0, 0.0]])
    f_b, m_b = base_loads(wrench, C)
    assert f_b[0] == pytest.approx(p)
    assert m_b[0] == pytest.approx(-p * L)
    for name in ("model1", "model2"):
        e = ClosedFormEstimator(NEEDLE, name).estimate_wrench([0.1], wrench)
        assert e.params[0, 1] == pytest.approx(p, rel=1e-9)  # all of it is the tip load
        assert e.params[0, 0] == pytest.approx(0.0, abs=1e-9)
        assert e.tip_m[0] == pytest.approx(p * L**3 / (3 * EI), rel=1e-9)


def test_model3_inverts_eq13_by_hand():
    b, q0, q1 = 0.1, -3.0, 8.0
    c = np.array([[b, b / 2], [b * (-L + b / 2), b / 2 * (-L + b / 3)]])
    f_b, m_b = c @ [q0, q1]
    e = ClosedFormEstimator(NEEDLE, "model3").estimate([b], [f_b], [m_b])
    np.testing.assert_allclose(e.params[0], [q0, q1], rtol=1e-9)
    a = L - b
    # tip deflection by superposition of textbook cases: partial uniform load
    # q0 on (a, L] plus a triangular load rising from 0 at a to q1 at L.
    uniform = q0 / (24 * EI) * (3 * L**4 - 4 * a**3 * L + a**4)
    # triangular: integrate the point-load influence P dz at position s
    s = np.linspace(a, L, 200001)
    w = q1 * (s - a) / b
    influence = s**2 * (3 * L - s) / (6 * EI)
    triangular = np.trapezoid(w * influence, s)
    assert e.tip_m[0] == pytest.approx(uniform + triangular, rel=1e-7)


def test_model1_reduced_point_load_by_hand():
    """Model 1: F_q at the centroid a + b/2 plus F_t at the tip, solved by hand."""
    b, fq, ft = 0.09, -0.4, 0.3
    pos = L - b / 2
    f_b = fq + ft
    m_b = -(fq * pos + ft * L)
    e = ClosedFormEstimator(NEEDLE, "model1").estimate([b], [f_b], [m_b])
    np.testing.assert_allclose(e.params[0], [fq, ft], rtol=1e-9)
    tip = fq * pos**2 * (3 * L - pos) / (6 * EI) + ft * L**3 / (3 * EI)
    assert e.tip_m[0] == pytest.approx(tip, rel=1e-9)


@pytest.mark.parametrize("name", ["model1", "model2", "model3"])
def test_round_trip_and_shape_over_many_samples(name):
    rng = np.random.default_rng(1)
    est = ClosedFormEstimator(NEEDLE, name)
    b = rng.uniform(0.01, 0.14, 500)
    p = rng.normal(0, 1, (500, 2))
    fm = np.einsum("nij,nj->ni", est.load_model.base_map(NEEDLE, b), p)
    z = np.linspace(0, L, 9)
    e = est.estimate(b, fm[:, 0], fm[:, 1], z_m=z)
    np.testing.assert_allclose(e.params, p, rtol=1e-7, atol=1e-9)
    assert e.shape_m.shape == (500, 9)
    np.testing.assert_allclose(e.shape_m[:, -1], e.tip_m, rtol=1e-12)
    direct = np.einsum("nzk,nk->nz", est.load_model.shape_map(NEEDLE, b, z), p)
    np.testing.assert_allclose(e.shape_m, direct, rtol=1e-7, atol=1e-12)


def test_shallow_and_dropped_samples_are_nan_not_garbage():
    est = ClosedFormEstimator(NEEDLE, "model3")
    e = est.estimate([0.0, MIN_DEPTH_M / 2, 0.05, 0.05], [0.1, 0.1, 0.1, np.nan], [-0.01] * 3 + [np.nan])
    assert np.isnan(e.tip_m[:2]).all() and np.isnan(e.params[:2]).all()
    assert np.isfinite(e.tip_m[2])
    assert np.isnan(e.tip_m[3])


def test_more_than_two_parameters_is_refused():
    with pytest.raises(UnidentifiableError, match="3 parameters.*only 2 equations"):
        ClosedFormEstimator(NEEDLE, LoadModel.polynomial(1, tip_load=True))
    with pytest.raises(ValueError, match="unknown paper model"):
        ClosedFormEstimator(NEEDLE, "model9")


def test_wrench_needs_six_columns():
    with pytest.raises(ValueError, match="6 columns"):
        base_loads(np.zeros((3, 5)), C)
