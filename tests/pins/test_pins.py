"""Every variant's results equal the pinned ones to 1e-9 relative.

See ``make_pins.py``: a regression pin for refactorings, on a committed
format-1.0 log (which must give the same numbers forever) and on the
built-in benchmark of the current simulator version.
"""

from __future__ import annotations

import numpy as np
import pytest
from make_pins import HERE, compute, fixture_log_path
from pins_api import benchmark_logs_read

from needlefuse.data import read_log

RTOL = 1e-9


def _compare(pinned, got):
    assert sorted(pinned.files) == sorted(got)
    for key in pinned.files:
        want = pinned[key]
        have = got[key]
        assert have.shape == want.shape, key
        scale = np.nanmax(np.abs(want)) if np.isfinite(want).any() else 0.0
        np.testing.assert_allclose(have, want, rtol=RTOL, atol=RTOL * scale, equal_nan=True,
                                   err_msg=key)


def test_fixture_log_results_are_pinned():
    pinned = np.load(HERE / "pins-fixture.npz")
    _compare(pinned, compute([read_log(fixture_log_path())]))


@pytest.mark.slow
def test_builtin_benchmark_results_are_pinned():
    pinned = np.load(HERE / "pins-benchmark.npz")
    _compare(pinned, compute(benchmark_logs_read()))
