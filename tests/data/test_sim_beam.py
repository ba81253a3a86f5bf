"""Tests of the simulator's needle preset and beam FE model (needlefuse.data._sim_beam).

Every expected value comes from an independent source: textbook beam
formulas, an independent BVP solve, a direct quadrature of the spring loads,
or the log format's conventions -- never from numbers printed by the code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlefuse.data._sim_beam import PAPER_NEEDLE_GEOMETRY, BeamFE, Foundation, paper_needle
from needlefuse.model import ParameterError

NEEDLE = paper_needle()
L, C, EI = NEEDLE.length_m, NEEDLE.clamp_offset_m, NEEDLE.flexural_rigidity_nm2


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


# -- parameters ----------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, name", [
    ({"element_length_m": 0.0}, "element_length_m"),
    ({"element_length_m": -2e-3}, "element_length_m"),
    ({"quadrature_step_m": 0.0}, "quadrature_step_m"),
])
def test_bad_discretisation_is_a_parameter_error(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        BeamFE(NEEDLE, **kwargs)
