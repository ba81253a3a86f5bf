"""The block-wise, in-place RTS smoother against the whole-array one (which
tests/fusion/test_filter.py proves equal to filterpy's rts_smoother)."""

import numpy as np
import pytest

from needlefuse.fusion import _kernels as K


@pytest.mark.parametrize("block", [1, 7, 4096, 10**6])
def test_the_block_smoother_is_bitwise_the_whole_array_smoother(block):
    rng = np.random.default_rng(block)
    n_s, n = 3001, 5
    xs = rng.normal(size=(n_s, n))
    a = rng.normal(size=(n_s, n, n))
    ps = np.einsum("kij,klj->kil", a, a) + np.eye(n)
    qs = rng.uniform(0.0, 1e-3, (n_s, n))
    sx, sp = K.rts_identity(xs, ps, qs)
    x2, p2 = xs.copy(), ps.copy()
    K.rts_identity_inplace(x2, p2, qs, block)
    np.testing.assert_array_equal(x2, sx)
    np.testing.assert_array_equal(p2, sp)
    assert not np.array_equal(sx, xs)  # (it smoothed something)
