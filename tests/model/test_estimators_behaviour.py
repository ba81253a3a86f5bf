"""``min_depth_m = 0`` is valid and used (issue 24, gap 7).

The constructor's message says ``min_depth_m`` must be within ``[0, L]``, but
0 was never constructed, so a bound changed to ``0 < min_depth_m`` went
unnoticed.  With 0, a sample shallower than the default ``MIN_DEPTH_M`` is
solved; a needle not inserted at all (b = 0) still gives NaN (eq. 13 is
singular there).  Expected values by hand: a pure tip load ``P`` gives
``F_b = P``, ``M_b = -P L`` and ``u(L) = P L^3 / (3 EI)``.
"""

import numpy as np
import pytest

from needlefuse.model import (
    MIN_DEPTH_M,
    ClosedFormEstimator,
    Needle,
    apply_template,
    base_loads,
    template_reaction,
)

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
L, EI = NEEDLE.length_m, NEEDLE.flexural_rigidity_nm2


def test_min_depth_zero_is_accepted_and_solves_shallow_samples():
    b = MIN_DEPTH_M / 4  # shallower than the default bound
    assert b > 0
    p = 0.05
    est0 = ClosedFormEstimator(NEEDLE, "model2", min_depth_m=0.0)
    assert est0.min_depth_m == 0.0
    e = est0.estimate([b, 0.0], [p, p], [-p * L, -p * L])
    assert e.params[0, 1] == pytest.approx(p, rel=1e-6)  # all of it is the tip load
    assert e.params[0, 0] == pytest.approx(0.0, abs=1e-6 * p / b)
    assert e.tip_m[0] == pytest.approx(p * L**3 / (3 * EI), rel=1e-6)
    assert np.isnan(e.tip_m[1])  # b = 0: nothing inserted, nothing to solve
    # the default bound leaves the same shallow sample unsolved
    default = ClosedFormEstimator(NEEDLE, "model2").estimate([b], [p], [-p * L])
    assert np.isnan(default.tip_m[0])


@pytest.mark.parametrize("bad", [-1e-9, L + 1e-9])
def test_min_depth_outside_0_L_is_refused(bad):
    with pytest.raises(ValueError, match="within"):
        ClosedFormEstimator(NEEDLE, "model2", min_depth_m=bad)


def test_min_depth_equal_to_L_is_accepted():
    est = ClosedFormEstimator(NEEDLE, "model2", min_depth_m=L)
    e = est.estimate([L, 0.1], [0.05, 0.05], [-0.05 * L, -0.05 * L])
    assert np.isfinite(e.tip_m[0]) and np.isnan(e.tip_m[1])


# -- survivors of the seeded sample (docs/testing.md) ---------------------------------------


def test_base_loads_take_one_row_or_any_stack_of_rows():
    """``(..., 6)``: a single wrench row as well as (N, 6) and deeper stacks
    (a tip force P: F_b = P, M_b = -P L)."""
    p, c = 0.3, NEEDLE.clamp_offset_m
    row = np.array([0.0, p, 0.0, -p * (L + c), 0.0, 0.0])
    fb, mb = base_loads(row, c)
    assert fb == pytest.approx(p) and mb == pytest.approx(-p * L)
    fb3, mb3 = base_loads(np.broadcast_to(row, (2, 3, 6)), c)
    assert fb3.shape == (2, 3) and np.allclose(mb3, -p * L)
    with pytest.raises(ValueError, match="6 columns"):
        base_loads(np.zeros((4, 5)), c)


def test_apply_template_to_a_one_plane_estimate_with_shapes():
    """A y-only estimate (no x plane) with shapes: the template adds its own point
    load bending R at z_g = L - b - gap to the tip and to the shape, the x plane
    stays absent (textbook cantilever, u(z) = R z^2 (3 z_g - z) / (6 EI) for z <= z_g)."""
    b, gap, r = 0.05, 0.02, 0.04
    zg = L - b - gap
    z = np.array([0.1, L])
    p = 0.05
    e = ClosedFormEstimator(NEEDLE, "model2").estimate([b], [p], [-p * L], z_m=z)
    assert e.shape_x_m is None and e.tip_x_m is None
    tpl = template_reaction(NEEDLE, [b], gap, [[0.0, r]])
    out = apply_template(e, NEEDLE, tpl, z)
    assert out.shape_x_m is None and out.tip_x_m is None
    tip_r = r * zg**2 * (3 * L - zg) / (6 * EI)
    assert out.tip_m[0] == pytest.approx(e.tip_m[0] + tip_r, rel=1e-12)
    np.testing.assert_allclose(out.shape_m[0], e.shape_m[0] + [r * 0.1**2 * (3 * zg - 0.1) / (6 * EI), tip_r],
                               rtol=1e-12)
