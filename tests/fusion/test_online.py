"""The online estimator's contract: a refused call changes nothing, one thread at a time.

Every kind of invalid ``add_ft`` / ``add_us`` call is inserted into a live replay
(late detections, replays, the noise window, the variance scale): it must raise
a ``NeedlefuseError`` and every later estimate, the final state and the
summaries must be bit for bit those of the same replay without it.  The truth
is the replay without the bad call (no value is taken from the code under test).
"""

import math
import threading

import numpy as np
import pytest

from needlefuse.fusion import ConcurrentUseError, OnlineEstimator
from needlefuse.model import ROLL_MAX_ABS_RAD, US_SIGMA_MAX_M, DataError, NeedlefuseError, ParameterError
from tests._synthetic import NEEDLE, synthetic, synthetic3d
from tests._template_logs import template_trial

L = NEEDLE.length_m


def _stream(kind, n):
    """``(t, depth, wrench, roll, template_force, detections)`` of a live replay;
    detections ``(available, time, z, y, sigma, x)``, in order of availability."""
    if kind == "template":
        tr = template_trial("g2", "gelatin", seed=2, roll0=0.7, flip_at=0.07)
        t, b, w, roll = tr.time_s[:n], tr.depth_m[:n], tr.wrench[:n], tr.roll_rad[:n]
        tf = tr.template_force[:n]
        us = tr.us
        ut = us["time_s"]
        keep = ut < t[-1]
        dets = [(a + 0.07, a, z, y, s, math.nan) for a, z, y, s in
                zip(ut[keep], us["z_m"][keep], us["deflection_m"][keep], us["sigma_m"][keep])]
        return t, b, w, roll, tf, dets
    if kind == 2:
        d = synthetic3d(n=n, seed=3, roll0=0.3)
        t, b, w, roll, us = d["t"], d["depth"], d["w"], d["roll"], d["us"]
        ux = us["us_deflection_x_m"]
    else:
        t, b, w, us, _ = synthetic(n=n, seed=1)
        roll = np.zeros(n)
        ux = np.full(us["us_time_s"].size, np.nan)
    order = np.lexsort((us["us_time_s"], us["us_available_time_s"]))
    dets = [(us["us_available_time_s"][i], us["us_time_s"][i], us["us_z_m"][i], us["us_deflection_m"][i],
             us["us_sigma_m"][i], ux[i]) for i in order]
    return t, b, w, roll, None, dets


def _new(variant, kind):
    if kind == "template":
        return OnlineEstimator(NEEDLE, variant, planes=2, template_gap_m=0.02)
    return OnlineEstimator(NEEDLE, variant, planes=kind)


def _replay(variant, kind, n, bad=None, at=()):
    """Feed the stream; before the F/T sample of each index in ``at`` make the call ``bad``
    (it must raise a NeedlefuseError).  Returns every estimate and the end state."""
    t, b, w, roll, tf, dets = _stream(kind, n)
    est = _new(variant, kind)
    two = kind != 1
    j = 0
    got = []
    for k in range(t.size):
        while j < len(dets) and dets[j][0] <= t[k]:
            _, ta, z, y, s, x = dets[j]
            est.add_us(ta, z, y, s, deflection_x_m=x if two else None)
            j += 1
        if k in at:
            with pytest.raises(NeedlefuseError):
                bad(est, t[k - 1], t[k], b[k], w[k], dets[max(j - 1, 0)])
        e = est.add_ft(t[k], b[k], w[k], roll[k] if two else 0.0,
                       template_force=None if tf is None else tf[k])
        got.append(tuple(e))
    end = (est.state, est.covariance, est.sigma_scale, est.ft_summary(), est.ultrasound_summary(),
           est.n_samples)
    return np.array(got, dtype=float), end


def _same(a, b):
    np.testing.assert_array_equal(a[0], b[0])  # every estimate, NaN where NaN
    for x, y in zip(a[1], b[1]):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y


# each: (name, kinds it applies to, call(est, t_prev, t_k, depth_k, wrench_k, last detection))
BAD_CALLS = [
    ("template_force without a template", (1, 2),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, w, template_force=[1.0, 2.0])),
    ("template_force of three numbers", ("template",),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, w, 0.7, template_force=[1.0, 2.0, 3.0])),
    ("template_force half NaN", ("template",),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, w, 0.7, template_force=[math.nan, 0.1])),
    ("template_force infinite", ("template",),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, w, 0.7, template_force=[math.inf, 0.1])),
    ("roll on one plane", (1,), lambda e, tp, t, b, w, d: e.add_ft(t, b, w, 0.1)),
    ("roll beyond ROLL_MAX_ABS_RAD", (2, "template"),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, w, 2 * ROLL_MAX_ABS_RAD)),
    ("time equal to the previous", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(tp, b, w)),
    ("time going back", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(tp - 1e-3, b, w)),
    ("time NaN", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(math.nan, b, w)),
    ("depth beyond L", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, L + 1e-6, w)),
    ("depth negative", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, -1e-3, w)),
    ("depth NaN", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, math.nan, w)),
    ("wrench of 5", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, b, list(w[:5]))),
    ("wrench a string", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, b, "abcdef")),
    ("wrench with a string", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, [*w[:5].tolist(), "x"])),
    ("wrench with 10**400", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_ft(t, b, [0.0, 10**400, 0.0, 0.0, 0.0, 0.0])),
    ("wrench 2-D", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_ft(t, b, np.zeros((2, 6)))),
    ("detection beyond L", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_us(d[1], L + 1e-6, d[3])),
    ("detection sigma negative", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_us(d[1], d[2], d[3], -1e-4)),
    ("detection sigma beyond US_SIGMA_MAX_M", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_us(d[1], d[2], d[3], 2 * US_SIGMA_MAX_M)),
    ("detection sigma NaN", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_us(d[1], d[2], d[3], math.nan)),
    ("detection far in the future", (1, 2, "template"),
     lambda e, tp, t, b, w, d: e.add_us(tp + 10.0, d[2], d[3])),
    ("detection time NaN", (1, 2, "template"), lambda e, tp, t, b, w, d: e.add_us(math.nan, d[2], d[3])),
    ("detection x on one plane", (1,), lambda e, tp, t, b, w, d: e.add_us(d[1], d[2], d[3], None, 1e-4)),
]

#: Samples of each replay; the bad calls go in inside the F/T noise window (256
#: samples), and later, among late detections and replays.
N = {1: 1600, 2: 1600, "template": 500}
AT = {1: (40, 900, 1500), 2: (40, 900, 1500), "template": (20, 300, 450)}


@pytest.mark.slow
@pytest.mark.parametrize("kind", [1, 2, "template"])
@pytest.mark.parametrize("variant", ["kf-us", "kf"])
def test_every_refused_call_leaves_the_estimator_bit_for_bit_unchanged(variant, kind):
    reference = _replay(variant, kind, N[kind])
    for name, kinds, bad in BAD_CALLS:
        if kind not in kinds:
            continue
        try:
            _same(_replay(variant, kind, N[kind], bad, AT[kind]), reference)
        except AssertionError as err:
            raise AssertionError(f"{name}: {err}") from None


def test_a_refused_template_force_changes_nothing():
    """The issue's case: template_force on an estimator without a template moved the noise
    window, the last valid sample and the roll before it raised (sigma 0.565 -> 0.997 mm)."""
    bad = BAD_CALLS[0][2]
    _same(_replay("kf-us", 1, 400, bad, (100, 300)), _replay("kf-us", 1, 400))


def test_the_errors_are_the_documented_ones():
    est = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)
    est.add_ft(0.0, 0.05, [0.0] * 6)
    with pytest.raises(DataError, match="floating-point range"):
        est.add_ft(1e-3, 0.05, [0.0, 10**400, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(DataError, match="floating-point range"):
        est.add_ft(1e-3, 10**400, [0.0] * 6)
    with pytest.raises(ParameterError, match="template_gap_m"):
        est.add_ft(1e-3, 0.05, [0.0] * 6, template_force=[0.0, 0.0])
    with pytest.raises(DataError, match="US_SIGMA_MAX_M"):
        est.add_us(0.0, 0.1, 0.0, 0.011)
    est.add_us(0.0, 0.1, 0.0, US_SIGMA_MAX_M)  # the bound itself is admissible
    two = OnlineEstimator(NEEDLE, "kf-us", planes=2, warm_up=False)
    with pytest.raises(DataError, match="roll_rad"):
        two.add_ft(0.0, 0.05, [0.0] * 6, ROLL_MAX_ABS_RAD * 1.5)
    two.add_ft(0.0, 0.05, [0.0] * 6, -ROLL_MAX_ABS_RAD)  # the bound itself is admissible


def test_messages_show_plain_numbers_not_numpy_reprs():
    est = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    with pytest.raises(DataError) as err:
        est.add_ft(np.float64(0.0), np.float64(0.5), np.zeros(6))
    assert "np.float64" not in str(err.value) and "0.5" in str(err.value)
    est.add_ft(np.float64(0.0), np.float64(0.05), np.zeros(6))
    with pytest.raises(DataError) as err:
        est.add_ft(np.float64(0.0), np.float64(0.05), np.zeros(6))
    assert "np.float64" not in str(err.value)
    with pytest.raises(DataError) as err:
        est.add_us(np.float64(0.0), np.float64(0.3), np.float64(0.0))
    assert "np.float64" not in str(err.value) and "0.3" in str(err.value)


def test_a_depth_within_the_tolerance_counts_as_the_needle_length():
    """``L + DEPTH_TOLERANCE_M`` (the readers' tolerance) is accepted and means ``L``: the
    estimates are those of a depth of exactly ``L``; a detection's z likewise."""
    from needlefuse.model import DEPTH_TOLERANCE_M

    over = L + DEPTH_TOLERANCE_M
    assert over > L  # (a representable step above L: the case is real)
    a = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)
    b = OnlineEstimator(NEEDLE, "kf-us", warm_up=False)
    wrench = [0.0, 0.05, 0.0, -0.05 * (L + 0.05275), 0.0, 0.0]
    for k in range(300):
        ea = a.add_ft(k * 1e-3, over, wrench)
        eb = b.add_ft(k * 1e-3, L, wrench)
        if k == 150:
            a.add_us(0.1, over, 1e-3)
            b.add_us(0.1, L, 1e-3)
    assert ea.depth_m == L and ea == eb
    np.testing.assert_array_equal(a.state, b.state)
    with pytest.raises(DataError):
        a.add_ft(1.0, L + 1e-9, wrench)


def test_two_threads_on_one_estimator_get_a_clear_error_not_a_corrupted_state():
    """While one thread's call runs, another thread's call raises ConcurrentUseError and
    changes nothing (either way round): the main thread's replay, retrying a refused call,
    is bit for bit the replay of a lone thread."""
    t, b, w, _, _, _ = _stream(1, 3000)
    alone = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    ref = [tuple(alone.add_ft(t[k], b[k], w[k])) for k in range(t.size)]
    est = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    stop = threading.Event()
    refused = []
    other_errors = []

    def intruder():
        # an invalid call: refused as concurrent while a call runs, as bad data between two
        while not stop.is_set():
            try:
                est.add_ft(math.nan, 0.05, [0.0] * 6)
                other_errors.append("an invalid call was accepted")
                return
            except ConcurrentUseError:
                refused.append(1)
            except DataError:
                pass

    got = []
    # hold the estimator inside one of its calls for a moment, so the intruder meets it busy
    orig = est._call  # the compiled step, inside the call's lock

    def slow(*args):
        e = orig(*args)
        if len(got) % 500 == 0:
            stop.wait(0.002)
        return e

    est._call = slow
    th = threading.Thread(target=intruder)
    th.start()
    try:
        for k in range(t.size):
            while True:  # the intruder's own (refused) call may hold it: a refused call changes nothing
                try:
                    got.append(tuple(est.add_ft(t[k], b[k], w[k])))
                    break
                except ConcurrentUseError:
                    pass
    finally:
        stop.set()
        th.join()
    assert not other_errors
    assert refused, "the intruder never met a running call"
    np.testing.assert_array_equal(np.array(got), np.array(ref))


def test_the_lock_is_released_after_a_refused_call():
    est = OnlineEstimator(NEEDLE, "kf", warm_up=False)
    with pytest.raises(DataError):
        est.add_ft(math.nan, 0.05, [0.0] * 6)
    with pytest.raises(DataError):
        est.add_us(math.nan, 0.1, 0.0)
    est.add_ft(0.0, 0.05, [0.0] * 6)  # not refused as concurrent
    est.add_us(0.0, 0.1, 0.0)
    assert est.n_samples == 1
