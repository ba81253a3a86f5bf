"""Batch memory: the stored pre-detection states are a ring over the replay window, not
N x n x n; the results are bit for bit those of keeping every step."""

import numpy as np
import pytest

from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig, run_filter
from needlefuse.fusion._filter import execute, filter_trace, prepare, replay_window, report
from needlefuse.model import ForceTorqueStream, UltrasoundStream
from tests._synthetic import NEEDLE, synthetic, synthetic3d


def test_the_replay_window_holds_history_s_of_samples_and_one_step_more():
    t = np.arange(10000) * 1e-3
    # a detection up to 0.5 s late rolls back to the step before its acquisition: 500 + 1 + margin
    assert 501 < replay_window(t, 0.5) <= 505
    assert replay_window(t[:3], 0.5) == 3 and replay_window(t[:0], 0.5) == 1


@pytest.mark.parametrize(("planes", "smooth"), [
    (1, False),
    pytest.param(1, True, marks=pytest.mark.slow),  # (slow without the JIT: CI's NUMBA_DISABLE_JIT run)
    pytest.param(2, False, marks=pytest.mark.slow),
    pytest.param(2, True, marks=pytest.mark.slow),
])
def test_a_ring_of_stored_states_gives_the_results_of_storing_every_step(planes, smooth):
    cfg = FilterConfig(history_s=0.3)  # a short window: the ring really wraps (N samples)
    n = 3000 if (planes, smooth) == (1, False) else 6000
    if planes == 2:
        d = synthetic3d(n=n, latency=0.2)
        u = d["us"]
        ft = ForceTorqueStream(d["t"], d["depth"], d["w"], roll_rad=d["roll"])
        us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"],
                              u["us_available_time_s"], deflection_x_m=u["us_deflection_x_m"])
    else:
        t, depth, w, u, _ = synthetic(n=n, latency=0.2)
        ua = u["us_available_time_s"].copy()
        ua[::5] += 0.25  # some too late for the window: dropped alike
        ft = ForceTorqueStream(t, depth, w)
        us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"], ua)
    assert replay_window(np.asarray(ft.time_s), cfg.history_s) < len(ft) / 5  # the ring wraps
    for variant_cfg in (cfg, VARIANT_CONFIGS["kf-us"].with_(history_s=0.3)):
        ring = run_filter(NEEDLE, ft, us, config=variant_cfg, smooth=smooth)
        prep = prepare(NEEDLE, ft, us, config=variant_cfg, smooth=smooth)
        full = report(execute(prep, every_step=True), ft)
        for name in ("tip_m", "tip_sigma_m", "us_nis", "us_used", "state"):
            np.testing.assert_array_equal(getattr(ring.estimate, name), getattr(full.estimate, name))
        np.testing.assert_array_equal(ring.sigma_scale, full.sigma_scale)
        assert np.isfinite(ring.estimate.us_nis).sum() > 25


def test_each_detections_snapshot_is_the_final_stored_state_of_its_step():
    """What the variance scale and the predictions read (the snapshot columns) is what they
    read before the ring: the pre-detection state stored for the step, after every replay."""
    from needlefuse.fusion import _kernels as K
    from needlefuse.fusion._filter import pre_state

    t, depth, w, u, _ = synthetic(n=2000, latency=0.15)
    us = UltrasoundStream(u["us_time_s"], u["us_z_m"], u["us_deflection_m"], u["us_sigma_m"],
                          u["us_available_time_s"])
    _, trace = filter_trace(NEEDLE, ForceTorqueStream(t, depth, w), us, every_step=True)
    df, di, work = trace.prep.dets.f, trace.prep.dets.i, trace.work
    n = work.x.size
    attached = np.flatnonzero(di[:, K.I_STATE] == K.DET_ATTACHED)
    assert attached.size > 25
    for j in attached:
        step = di[j, K.I_SLOT] - 1
        x, p = pre_state(df, j, n)
        np.testing.assert_array_equal(x, work.pre_x[step])
        np.testing.assert_array_equal(p, work.pre_p[step])


@pytest.mark.parametrize("two", [False, True])
def test_the_sample_rows_do_not_depend_on_where_packing_stops(two):
    """The batch path packs the whole trial (``_step.pack_samples``, pausing once where
    the noise window fills); packing one sample per call, as online, with the same
    packer state gives the same rows: no boundary (a span across one, the noise
    window ending at one) changes anything."""
    from needlefuse.fusion import _filter as F
    from needlefuse.fusion import _step as S

    rng = np.random.default_rng(3)
    n = 1000
    t, b, w = np.arange(n) * 1e-3, np.linspace(0.0, 0.15, n), rng.normal(size=(n, 6)) * 0.01
    w[[0, 3, 7, 500, 999]] = np.nan
    roll = rng.normal(size=n) if two else None
    tf = (rng.normal(size=(n, 2)),) if two else None
    cfg = FilterConfig(noise_window=16)
    whole = F._ft_samples(t, b, w, cfg, roll, tf)
    pk, nb = S.new_packer(cfg, two)
    sf, flags = np.zeros_like(whole.f), np.zeros_like(whole.flags)
    rr = roll if two else np.zeros(n)
    tpl = tf[0] if two else np.zeros((n, 2))
    for k in range(n):  # one sample per call, the packer's state carried over
        S.pack_samples(sf[k:k + 1], flags[k:k + 1], pk, nb, t[k:k + 1], b[k:k + 1], w[k:k + 1], rr[k:k + 1],
                       tpl[k:k + 1] if two else np.zeros((0, 2)), 0, True if two else None)
        if pk[S.PK_N_VALID] == cfg.noise_window and flags[k, F.K.F_VALID]:
            S.measure_noise(pk, nb, cfg, 2 if two else 1)
    np.testing.assert_array_equal(sf, whole.f)
    np.testing.assert_array_equal(flags, whole.flags)
    # (the spans are since the previous valid sample, across a dropped one)
    assert whole.f[8, F.K.S_TSPAN_S] == pytest.approx(2e-3)
