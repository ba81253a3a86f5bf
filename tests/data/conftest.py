"""Shared helpers of the simulator tests (tests/data/test_sim_*.py)."""

from __future__ import annotations

import numpy as np
import pytest

from needlefuse.data import paper_needle

L = paper_needle().length_m


def _check_streams(tr, ft_rate=1000.0):
    ft = tr.ft
    assert np.all(np.diff(ft.time_s) > 0)
    assert ft.time_s[0] == 0.0
    assert np.allclose(np.diff(ft.time_s), 1.0 / ft_rate)
    assert np.all((ft.depth_m >= 0) & (ft.depth_m <= L))
    assert np.all(np.diff(ft.depth_m) >= -1e-15)
    assert ft.wrench.shape == (len(ft), 6)
    fin = np.isfinite(ft.wrench)
    assert np.all(fin.all(axis=1) | (~fin).all(axis=1))       # rows all finite or all NaN
    assert (~ft.valid).mean() < 0.005
    us = tr.us
    assert np.all(np.diff(us.time_s) > 0)
    assert us.time_s[0] >= 0 and us.time_s[-1] <= ft.time_s[-1]
    assert np.all(us.available_time_s >= us.time_s)
    lat = us.available_time_s - us.time_s
    assert np.all((lat >= 0.05) & (lat <= 0.13))
    b_us = np.interp(us.time_s, ft.time_s, ft.depth_m)
    assert np.all(us.z_m > L - b_us) and np.all(us.z_m < L)
    assert np.all(L - us.z_m < 0.01)
    assert np.all(np.isfinite(us.deflection_m)) and np.all(us.sigma_m > 0)
    ref = tr.reference
    assert np.all(np.diff(ref.tip.time_s) > 0)
    assert ref.tip.time_s.shape == ref.tip.deflection_m.shape
    sh = ref.shape
    assert np.all(np.diff(sh.time_s) > 0)
    assert sh.time_s[-1] == pytest.approx(ft.time_s[-1], abs=1e-9)
    assert sh.z_m.shape == sh.deflection_m.shape == (sh.time_s.size, sh.z_m.shape[1])
    assert np.array_equal(np.isnan(sh.z_m), np.isnan(sh.deflection_m))
    for ts, zr in zip(sh.time_s, sh.z_m):
        zr = zr[~np.isnan(zr)]
        b = np.interp(ts, ft.time_s, ft.depth_m)
        assert zr.size >= 2
        assert np.all(zr > L - b) and np.all(zr <= L) and np.all(np.diff(zr) > 0)
        assert np.all(np.diff(zr) < 5.1e-3)


@pytest.fixture
def check_streams():
    """The log format's structural rules on a simulated trial's streams:
    ``check_streams(trial, ft_rate=1000.0)``."""
    return _check_streams
