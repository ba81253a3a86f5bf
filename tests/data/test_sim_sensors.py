"""Tests of the simulated sensors (needlefuse.data._sim_sensors).

Every expected value comes from an independent source: textbook beam
formulas, an independent BVP solve, a direct quadrature of the spring loads,
or the log format's conventions -- never from numbers printed by the code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlefuse.data._sim_beam import paper_needle
from needlefuse.data._sim_insertion import InsertionProtocol, simulate_trial
from needlefuse.data._sim_sensors import SensorModel
from needlefuse.model import ParameterError

L = paper_needle().length_m
SHORT = InsertionProtocol(final_depth_m=0.04)



def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(1000 + i)


def test_sensor_rates_are_configurable(check_streams):
    sensors = SensorModel(us_rate_hz=2.0, camera_rate_hz=5.0, ft_rate_hz=500.0, shape_interval_s=None)
    tr = simulate_trial("gelatin-160", rng=_rng(), name="t1", protocol=SHORT, sensors=sensors)
    dur = tr.ft.time_s[-1]
    assert np.allclose(np.diff(tr.ft.time_s), 1 / 500)
    assert abs(len(tr.us) - 2.0 * dur) <= 2
    assert np.all(np.diff(tr.us.time_s) > 0.4)
    assert tr.reference.shape.time_s.size == 1
    check_streams(tr, ft_rate=500.0)


def test_sensor_errors_have_the_documented_size():
    s = SensorModel()
    prot = InsertionProtocol(final_depth_m=0.10)
    trial, truth = simulate_trial("gelatin-160", rng=_rng(21), name="t1", protocol=prot,
                                  sensors=s, return_truth=True)
    v = trial.ft.valid
    res = trial.ft.wrench[v] - truth.wrench[v]
    t = trial.ft.time_s[v]
    # white noise from sample-to-sample differences; drift starts at 0
    sig = np.std(np.diff(res, axis=0), axis=0) / math.sqrt(2)
    assert sig[1] == pytest.approx(s.ft_noise_force_n, rel=0.1)
    assert sig[3] == pytest.approx(s.ft_noise_moment_nm, rel=0.1)
    first = t < 0.2
    assert abs(res[first, 1].mean()) < 5 * s.ft_noise_force_n / math.sqrt(first.sum()) + 2e-3
    assert abs(res[:, 1]).max() < 10 * s.ft_noise_force_n + 10 * s.ft_drift_force_n
    # ultrasound: noise of sigma_m plus ~3 % outliers of 1.5-5 mm
    us = trial.us
    b = np.interp(us.time_s, trial.ft.time_s, trial.ft.depth_m)
    err = us.deflection_m - truth.deflection(b, us.z_m)
    out = np.abs(err) > 1.2e-3
    assert 0.0 < out.mean() < 0.08
    assert np.all(np.abs(err[out]) < 5.5e-3)
    assert np.std(err[~out]) == pytest.approx(s.us_sigma_m, rel=0.25)
    assert np.all(us.sigma_m == s.us_sigma_m)
    # camera tip reference
    bc = np.interp(trial.reference.tip.time_s, trial.ft.time_s, trial.ft.depth_m)
    cam_err = trial.reference.tip.deflection_m - truth.deflection(bc, L)
    assert np.std(cam_err) == pytest.approx(s.camera_sigma_m, rel=0.25)


@pytest.mark.parametrize("field, value", [
    ("ft_rate_hz", 0.0), ("camera_rate_hz", -15.0), ("us_rate_hz", -1.0),
    ("ft_noise_force_n", -0.007), ("us_sigma_m", float("nan")), ("us_latency_s", -0.09),
    ("ft_drop_fraction", 1.5), ("us_outlier_fraction", -0.1), ("shape_spacing_m", 0.0),
    ("shape_interval_s", -1.0), ("ft_drift_horizon_s", 0.0),
])
def test_bad_sensor_settings_are_parameter_errors(field, value):
    with pytest.raises(ParameterError, match=rf"^{field} must be in .*, got ") as err:
        SensorModel(**{field: value})
    assert "\n" not in str(err.value)


def test_outlier_range_must_be_ordered_and_non_negative():
    with pytest.raises(ParameterError, match=r"us_outlier_range_m\[1\]"):
        SensorModel(us_outlier_range_m=(5e-3, 1.5e-3))
    with pytest.raises(ParameterError, match=r"us_outlier_range_m\[0\]"):
        SensorModel(us_outlier_range_m=(-1e-3, 1.5e-3))


def test_edge_settings_stay_allowed():
    """Zero errors, no ultrasound and only the final shape are legitimate settings."""
    s = SensorModel.noiseless(us_rate_hz=0.0, shape_interval_s=0.0)
    tr = simulate_trial("gelatin-160", rng=_rng(), name="t1", protocol=SHORT, sensors=s)
    assert tr.us is None
    assert tr.reference.shape.time_s.size == 1
    assert SensorModel(shape_interval_s=None).shape_interval_s is None
