"""The shared input bounds (model/_limits.py) in the batch filter, as online; and the small
robustness items around them (config nesting, the sigma scale, import cost)."""

import subprocess
import sys

import numpy as np
import pytest

from needlefuse.fusion import (
    VARIANT_CONFIGS,
    OnlineEstimator,
    config_from_toml,
    detection_predictions,
    run_filter,
)
from needlefuse.fusion import _sigmascale as SC
from needlefuse.model import (
    DEPTH_TOLERANCE_M,
    ROLL_MAX_ABS_RAD,
    US_SIGMA_MAX_M,
    DataError,
    ForceTorqueStream,
    ParameterError,
    UltrasoundStream,
)
from tests._synthetic import NEEDLE, feed_online, synthetic, synthetic3d

L = NEEDLE.length_m


def _us(us, **change):
    d = dict(us, **change)
    return UltrasoundStream(d["us_time_s"], d["us_z_m"], d["us_deflection_m"], d["us_sigma_m"],
                            d["us_available_time_s"])


def test_a_detection_sigma_beyond_the_bound_is_unused_by_the_batch_path_and_refused_online():
    t, depth, w, us, _ = synthetic(n=1500, seed=4)
    sig = us["us_sigma_m"].copy()
    bad = [3, 10]
    sig[bad] = [2 * US_SIGMA_MAX_M, 1e200]  # 1e200 squared overflows
    run = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), _us(us, us_sigma_m=sig),
                     config=VARIANT_CONFIGS["kf-us"])
    assert not run.estimate.us_used[bad].any() and np.isnan(run.estimate.us_nis[bad]).all()
    assert np.isfinite(run.estimate.tip_sigma_m[np.isfinite(run.estimate.tip_m)]).all()
    # online: refused (DataError); the others fed as usual give the batch estimates bit for bit
    est = OnlineEstimator(NEEDLE, "kf-us")
    with pytest.raises(DataError, match="US_SIGMA_MAX_M"):
        est.add_us(us["us_time_s"][3], us["us_z_m"][3], us["us_deflection_m"][3], sig[3])
    keep = np.ones(sig.size, dtype=bool)
    keep[bad] = False
    got = feed_online(est, t, depth, w, {k: v[keep] for k, v in us.items()})
    tips = np.array([e.tip_m for e in got])
    sigmas = np.array([e.tip_sigma_m for e in got])
    ok = np.isfinite(run.estimate.tip_m)
    np.testing.assert_array_equal(tips[ok], run.estimate.tip_m[ok])
    np.testing.assert_array_equal(sigmas[ok], run.estimate.tip_sigma_m[ok])
    # kf's consistency figure leaves them out alike
    pred = detection_predictions(NEEDLE, ForceTorqueStream(t, depth, w), _us(us, us_sigma_m=sig),
                                 config=VARIANT_CONFIGS["kf"])
    assert np.isnan(pred.nis()[bad]).all() and np.isfinite(pred.nis()[keep]).sum() > 10


def test_the_sigma_scale_ignores_a_non_finite_innovation_variance():
    """inf / inf was NaN: one absurd detection made the scale NaN for the rest of the run."""
    sc = SC.SigmaScale(4.0)
    row, x, p = np.array([1.0, 0.0]), np.zeros(2), np.eye(2) * 1e-8
    sc.add(0.0, 1e-4, 1e-8, row, x, p)
    before = sc.value()
    sc.add(0.01, 1e-4, np.inf, row, x, p)
    sc.add(0.02, 1e-4, 1e-8, row, x, np.full((2, 2), np.inf))
    assert sc.value() == before and np.isfinite(sc.value())


def test_a_roll_beyond_the_bound_is_a_data_error_in_the_batch_path():
    d = synthetic3d(n=600)
    roll = d["roll"].copy()
    roll[100] = 1.5 * ROLL_MAX_ABS_RAD
    with pytest.raises(DataError, match=r"roll_rad.*sample 100 is 15000\.0"):
        run_filter(NEEDLE, ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=roll))
    roll[100] = np.nan  # a dropped roll reading is not out of bounds
    run_filter(NEEDLE, ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=roll))


def test_a_depth_within_the_tolerance_is_the_needle_length_in_the_batch_path():
    t, depth, w, us, _ = synthetic(n=800, seed=5)
    depth = np.linspace(0.15, L, t.size)
    depth[-50:] = L
    over = depth.copy()
    over[-50:] = L + DEPTH_TOLERANCE_M
    assert (over[-50:] > L).all()
    z_over = np.full(us["us_z_m"].shape, L + DEPTH_TOLERANCE_M)
    z_l = np.full(us["us_z_m"].shape, L)
    a = run_filter(NEEDLE, ForceTorqueStream(t, over, w), _us(us, us_z_m=z_over))
    b = run_filter(NEEDLE, ForceTorqueStream(t, depth, w), _us(us, us_z_m=z_l))
    np.testing.assert_array_equal(a.estimate.tip_m, b.estimate.tip_m)
    np.testing.assert_array_equal(a.estimate.us_used, b.estimate.us_used)
    assert b.estimate.us_used.sum() > 5
    over[-1] = L + 1e-9
    with pytest.raises(DataError) as err:
        run_filter(NEEDLE, ForceTorqueStream(t, over, w))
    assert "np.float64" not in str(err.value) and "0.190000001" in str(err.value)


def test_batch_messages_show_plain_numbers():
    t = np.array([0.0, 1e-3, 1e-3])
    with pytest.raises(DataError) as err:
        run_filter(NEEDLE, ForceTorqueStream(t, np.full(3, 0.05), np.zeros((3, 6))))
    assert "np.float64" not in str(err.value) and "0.001 s" in str(err.value)


@pytest.mark.parametrize("text", [
    "x = " + "[" * 5000 + "]" * 5000,
    "x = " + "{a = " * 5000 + "1" + "}" * 5000,
    'format = "needlefuse-filter-config"\nversion = 1\nvariant = "kf"\n[tuning.' + ".".join(["a"] * 5000)
    + "]\n",
])
def test_a_config_nested_thousands_deep_is_a_parameter_error_not_a_recursion_error(text):
    with pytest.raises(ParameterError, match="nested"):
        config_from_toml(text, source="deep.toml")


def test_the_normal_mad_constant_is_scipys():
    from scipy.stats import norm

    from needlefuse.fusion import _filter

    assert _filter._NORMAL_MAD == float(norm.ppf(0.75))


def test_importing_the_fusion_layer_does_not_import_scipy_stats():
    code = "import sys, needlefuse.fusion; print(sorted(m for m in sys.modules if m.startswith('scipy.')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "scipy.stats" not in out and "scipy.linalg" not in out and "scipy.special" not in out
