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

from needlefuse.model import MIN_DEPTH_M, ClosedFormEstimator, Needle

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
