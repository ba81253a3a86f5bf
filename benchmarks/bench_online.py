"""Online speed: ``OnlineEstimator.add_ft`` (kf-us, tip and sigma read out) against a
bare filterpy ``KalmanFilter.predict() + update()`` of a 2-state model, side by side
in one process.  Target (issue 3): our median <= half of filterpy's.

Run: ``python benchmarks/bench_online.py``; ``--floor``: issue 19's comparison with a bare
numba 5-state Kalman step called from Python on the same floats (:func:`floor_ratio`);
``--hour [--paced [--spin]] [--planes 2]``: issue 19's one-hour replay (:func:`hour_replay`: one
simulated insertion of 3.6 million samples at 1 kHz into one estimator, every call timed;
``--paced`` at the samples' own 1 kHz, one hour of wall time); ``--gap``: :func:`gap_cost`,
``add_ft`` and the floor after 0, 0.1 and 1 ms of spinning between calls (a paced loop's cold
caches).
"""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np
from _proc import rss_mb  # (this folder: on sys.path when run as a script)
from filterpy.kalman import KalmanFilter

from needlefuse.data import simulate_log
from needlefuse.fusion import OnlineEstimator


def _median_us(fn, n: int) -> float:
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        times[i] = time.perf_counter_ns() - t0
    return float(np.median(times) / 1e3)


def main(n: int = 20000) -> dict:
    log = simulate_log("gelatin-160", n_trials=1, seed=7)
    trial = log.trials["t1"]
    ft, us = trial.ft, trial.us
    m = min(n, len(ft))
    est = OnlineEstimator(log.needle, "kf-us")
    order = np.argsort(us.available_s, kind="stable")
    state = {"j": 0}
    readout = []

    def step(i: int) -> None:
        # detections that arrived by now, then one F/T sample; read tip and sigma
        while state["j"] < len(order) and us.available_s[order[state["j"]]] <= ft.time_s[i]:
            d = order[state["j"]]
            est.add_us(us.time_s[d], us.z_m[d], us.deflection_m[d])
            state["j"] += 1
        e = est.add_ft(ft.time_s[i], ft.depth_m[i], ft.wrench[i])
        readout.append(e.tip_m + e.tip_sigma_m)

    # no separate warm-up: the constructor's (OnlineEstimator.warm_up) is what is measured

    # add_ft alone (arrivals excluded from the timed region, measured separately);
    # every sample is timed, the first ones included: the constructor's warm-up
    # must leave no first-call stall (and the noise measurement at sample 256
    # must not be one either)
    times_ft = []
    times_us = []
    for i in range(m):
        while state["j"] < len(order) and us.available_s[order[state["j"]]] <= ft.time_s[i]:
            d = order[state["j"]]
            t0 = time.perf_counter_ns()
            est.add_us(us.time_s[d], us.z_m[d], us.deflection_m[d])
            times_us.append(time.perf_counter_ns() - t0)
            state["j"] += 1
        t0 = time.perf_counter_ns()
        e = est.add_ft(ft.time_s[i], ft.depth_m[i], ft.wrench[i])
        _ = (e.tip_m, e.tip_sigma_m)
        times_ft.append(time.perf_counter_ns() - t0)
    ours = float(np.median(times_ft) / 1e3)

    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.zeros((2, 1))
    kf.F = np.array([[1.0, 1e-3], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.P *= 10.0
    kf.R *= 0.01
    kf.Q = np.eye(2) * 1e-6
    zs = np.random.default_rng(0).normal(size=m)

    def fp(i: int) -> None:
        kf.predict()
        kf.update(zs[i])

    for i in range(200):
        fp(i)
    theirs = _median_us(fp, m)
    res = {
        "add_ft_median_us": ours,
        "add_ft_p99_us": float(np.percentile(times_ft, 99) / 1e3),
        "add_ft_first_us": float(times_ft[0] / 1e3),
        "add_ft_max_first_1000_us": float(np.max(times_ft[:1000]) / 1e3),
        "add_us_median_us": float(np.median(times_us) / 1e3) if times_us else None,
        "filterpy_2state_predict_update_median_us": theirs,
        "ratio": ours / theirs,
        "target_ratio": 0.5,
        "machine": f"{platform.machine()} {platform.processor() or ''} python {platform.python_version()}",
    }
    return res


def pending_cost(n_pending: int = 10000, n: int = 400) -> dict:
    """Median add_ft with ``n_pending`` detections queued ahead (issue 9: a scan per
    call made 20k pending cost 0.9 ms); the binary search keeps it flat."""
    from needlefuse.model import Needle

    needle = Needle(length_m=0.19, flexural_rigidity_nm2=0.0207, clamp_offset_m=0.05275)

    def median_add_ft(m: int) -> float:
        est = OnlineEstimator(needle, "kf-us")
        wrench = [0.0, 0.01, 0.0, -0.002, 0.0, 0.0]
        est.add_ft(0.0, 0.05, wrench)
        for i in range(m):  # within the future horizon, after every sample fed below
            est.add_us(0.9 + i * 1e-7, 0.19, 0.0)
        return _median_us(lambda k: est.add_ft((k + 1) * 1e-3, 0.05, wrench), n)

    base, loaded = median_add_ft(0), median_add_ft(n_pending)
    return {"add_ft_median_us_no_pending": base, f"add_ft_median_us_{n_pending}_pending": loaded,
            "pending_ratio": loaded / base}


def two_planes(n: int = 20000, repeat: int = 5) -> dict:
    """Cost of both planes with roll (issue 10: at most 2x the planar filter per F/T
    sample): online ``add_ft`` median and batch µs per sample, planar vs two planes.

    The two-plane input is the same trial with its wrench turned into a sensor
    frame rolled by a slow sweep (0 -> 2 pi over the trial) and the detections
    given an x coordinate, so that every sample takes the rotated path.
    """
    from needlefuse.fusion import VARIANT_CONFIGS, run_filter
    from needlefuse.model import ForceTorqueStream, UltrasoundStream

    log = simulate_log("gelatin-160", n_trials=1, seed=7)
    trial = log.trials["t1"]
    ft, us = trial.ft, trial.us
    roll = np.linspace(0.0, 2 * np.pi, len(ft))
    c, s = np.cos(roll), np.sin(roll)
    w = np.array(ft.wrench, dtype=float)
    w2 = w.copy()  # sensor frame: R(roll)^T of each world pair
    w2[:, 0], w2[:, 1] = c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1]
    w2[:, 3], w2[:, 4] = c * w[:, 3] + s * w[:, 4], -s * w[:, 3] + c * w[:, 4]
    ft2 = ForceTorqueStream(ft.time_s, ft.depth_m, w2, roll_rad=roll)
    us2 = UltrasoundStream(us.time_s, us.z_m, us.deflection_m, us.sigma_m, us.available_time_s,
                           deflection_x_m=np.zeros(len(us)))
    out: dict = {}
    for variant in ("kf", "kf-us"):
        cfg = VARIANT_CONFIGS[variant]
        for planes, f, u in ((1, ft, us), (2, ft2, us2)):
            run_filter(log.needle, f, u, config=cfg, planes=planes)  # compile / load
            best = np.inf
            for _ in range(repeat):
                t0 = time.perf_counter()
                run_filter(log.needle, f, u, config=cfg, planes=planes)
                best = min(best, time.perf_counter() - t0)
            out[f"batch_{variant}_planes{planes}_us_per_sample"] = best / len(ft) * 1e6
        out[f"batch_{variant}_ratio"] = (out[f"batch_{variant}_planes2_us_per_sample"]
                                         / out[f"batch_{variant}_planes1_us_per_sample"])
        m = min(n, len(ft))
        for planes, f, u in ((1, ft, us), (2, ft2, us2)):
            est = OnlineEstimator(log.needle, variant, planes=planes)
            order = np.argsort(u.available_s, kind="stable")
            j = 0
            times = np.empty(m)
            rr = f.roll_rad if planes == 2 else np.zeros(m)
            for i in range(m):
                while j < len(order) and u.available_s[order[j]] <= f.time_s[i]:
                    d = order[j]
                    x = None if planes == 1 else float(u.deflection_x_m[d])
                    est.add_us(u.time_s[d], u.z_m[d], u.deflection_m[d], deflection_x_m=x)
                    j += 1
                t0 = time.perf_counter_ns()
                e = est.add_ft(f.time_s[i], f.depth_m[i], f.wrench[i], float(rr[i]))
                _ = (e.tip_m, e.tip_sigma_m, e.tip_x_m)
                times[i] = time.perf_counter_ns() - t0
            out[f"online_{variant}_planes{planes}_add_ft_median_us"] = float(np.median(times) / 1e3)
        out[f"online_{variant}_ratio"] = (out[f"online_{variant}_planes2_add_ft_median_us"]
                                          / out[f"online_{variant}_planes1_add_ft_median_us"])
    return out


def _floor_kernel():
    """A bare numba 5-state Kalman step (F = I, diagonal Q, two scalar updates), compiled
    once: the floor of issue 19 (what one compiled call from Python costs at best)."""
    from numba import njit

    @njit(cache=True)
    def step(x, p, q, h1, z1, r1, h2, z2, r2, ph):
        n = x.shape[0]
        for i in range(n):
            p[i, i] += q[i]
        for h, z, r in ((h1, z1, r1), (h2, z2, r2)):
            s = r
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += p[i, j] * h[j]
                ph[i] = acc
                s += h[i] * acc
            nu = z
            for i in range(n):
                nu -= h[i] * x[i]
            for i in range(n):
                x[i] += ph[i] * nu / s
            for i in range(n):
                for j in range(n):
                    p[i, j] -= ph[i] * ph[j] / s
        return x[0]

    return step


def _floor_state() -> tuple[np.ndarray, ...]:
    """The floor's arrays ``x, p, q, h1, h2, ph`` (5 states; called with the wrench's Fy, Mx)."""
    return (np.zeros(5), np.eye(5) * 1e-2, np.full(5, 1e-9), np.ones(5) * 0.1, np.ones(5) * 0.2,
            np.zeros(5))


def floor_ratio(n: int = 20000, planes: int = 1) -> dict:
    """``add_ft`` (kf-us; detections fed as they arrive) against the floor on the same floats,
    interleaved sample by sample in one process: medians, their ratio, add_ft's p99 and
    max, add_us's median (issue 19: <= 4x planar, <= 5x two planes, add_us <= 60x)."""
    log = simulate_log("gelatin-160", n_trials=1, seed=7)
    trial = log.trials["t1"]
    ft, us = trial.ft, trial.us
    m = min(n, len(ft))
    est = OnlineEstimator(log.needle, "kf-us", planes=planes)
    step, (x, p, q, h1, h2, ph) = _floor_kernel(), _floor_state()
    step(x, p, q, h1, 0.0, 1e-4, h2, 0.0, 1e-6, ph)
    order = np.argsort(us.available_s, kind="stable")
    j = 0
    t_ft, t_fl, t_us, t_trim = np.empty(m), np.empty(m), [], []
    for i in range(m):
        while j < len(order) and us.available_s[order[j]] <= ft.time_s[i]:
            d = order[j]
            t0 = time.perf_counter_ns()
            est.add_us(us.time_s[d], us.z_m[d], us.deflection_m[d])
            t_us.append(time.perf_counter_ns() - t0)
            j += 1
        w = ft.wrench[i]
        base = est._base
        t0 = time.perf_counter_ns()
        est.add_ft(ft.time_s[i], ft.depth_m[i], w)
        t1 = time.perf_counter_ns()
        step(x, p, q, h1, float(w[1]), 1e-4, h2, float(w[3]), 1e-6, ph)
        t2 = time.perf_counter_ns()
        t_ft[i], t_fl[i] = t1 - t0, t2 - t1
        if est._base != base:  # this call trimmed the buffer
            t_trim.append(t1 - t0)
    med_ft, med_fl = float(np.median(t_ft) / 1e3), float(np.median(t_fl) / 1e3)
    med_us = float(np.median(t_us) / 1e3) if t_us else math.nan
    return {f"planes{planes}_add_ft_median_us": med_ft, f"planes{planes}_floor_median_us": med_fl,
            f"planes{planes}_add_ft_over_floor": med_ft / med_fl,
            f"planes{planes}_add_ft_p99_us": float(np.percentile(t_ft, 99) / 1e3),
            # the floor's own tail: on a loaded machine the scheduler's, not the estimator's
            f"planes{planes}_floor_p99_us": float(np.percentile(t_fl, 99) / 1e3),
            f"planes{planes}_add_ft_max_us": float(np.max(t_ft[1000:]) / 1e3),
            f"planes{planes}_add_ft_over_100us": int(np.sum(t_ft[1000:] > 100e3)),
            f"planes{planes}_add_us_median_us": med_us, f"planes{planes}_add_us_over_floor": med_us / med_fl,
            # the calls that trimmed the buffer (issue 19: none above 100 µs)
            f"planes{planes}_trims": len(t_trim),
            f"planes{planes}_trim_call_max_us": float(np.max(t_trim) / 1e3) if t_trim else math.nan}


def gap_cost(gaps_us: tuple[float, ...] = (0.0, 100.0, 1000.0), n: int = 4000, repeat: int = 3) -> dict:
    """``add_ft`` (kf-us, planar) and the floor, side by side, each sample after ``gap`` µs of
    spinning (nothing of the estimator's runs in the gap: what the core's caches lost in it
    is what the call pays); the first 500 samples left out, medians of ``repeat`` runs."""
    log = simulate_log("gelatin-160", n_trials=1, seed=7)
    ft = log.trials["t1"].ft
    step, (x, p, q, h1, h2, ph) = _floor_kernel(), _floor_state()
    clock = time.perf_counter_ns
    out = {}
    for gap in gaps_us:
        meds = []
        for _ in range(repeat):
            est = OnlineEstimator(log.needle, "kf-us")
            ts = np.empty((n, 2))
            for i in range(n):
                due = clock() + int(gap * 1e3)
                while clock() < due:
                    pass
                w = ft.wrench[i]
                a = clock()
                est.add_ft(ft.time_s[i], ft.depth_m[i], w)
                b = clock()
                step(x, p, q, h1, float(w[1]), 1e-4, h2, float(w[3]), 1e-6, ph)
                ts[i] = b - a, clock() - b
            meds.append(np.median(ts[500:], axis=0) / 1e3)
        m = np.median(np.array(meds), axis=0)
        out[f"gap{gap:.0f}us_add_ft_median_us"] = float(m[0])
        out[f"gap{gap:.0f}us_floor_median_us"] = float(m[1])
        out[f"gap{gap:.0f}us_add_ft_over_floor"] = float(m[0] / m[1])
    return out


def hour_log_path() -> os.PathLike[str]:
    """One simulated insertion of one hour at 1 kHz (3,600,001 samples; 0.13 m at 36 µm/s
    after the gelatin preset's 10 mm pre-insertion), cached under NEEDLEFUSE_CACHE_DIR."""
    from bench_evaluate import slow_insertion_log  # (this folder: on sys.path when run as a script)

    return slow_insertion_log("hour-3.6M.h5", 0.13 / 3599.0)


def hour_replay(paced: bool = False, planes: int = 1, variant: str = "kf-us", spin: bool = False) -> dict:
    """Issue 19: the one-hour insertion into one estimator, detections fed as they arrive,
    every ``add_ft`` and ``add_us`` timed, the floor kernel (:func:`_floor_kernel`) called
    after each ``add_ft`` on the same floats: a call of both above 100 µs is the machine
    (the scheduler), not the estimator.  ``paced``: each sample at its own time (1 kHz,
    sleep then spin for the last 200 µs), as a control loop calls it; ``spin``: spin the
    whole millisecond (a loop that owns its core: between calls nothing else runs there, no
    other process's data replaces the estimator's in the core's caches)."""
    import sys

    from needlefuse.data import read_log

    log = read_log(hour_log_path())
    trial = next(iter(log.trials.values()))
    ft, us = trial.ft, trial.us
    t_s, depth, wrench = ft.time_s, ft.depth_m, ft.wrench
    n = len(t_s)
    est = OnlineEstimator(log.needle, variant, planes=planes)
    step, (x, p, q, h1, h2, ph) = _floor_kernel(), _floor_state()
    step(x, p, q, h1, 0.0, 1e-4, h2, 0.0, 1e-6, ph)
    order = np.argsort(us.available_s, kind="stable")
    # every array written once before the replay: its pages are resident before RSS is read
    t_ft, t_fl = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
    trimmed, after_us = np.full(n, False), np.full(n, False)
    t_us = np.full(len(order), -1, dtype=np.int64)
    late = np.full(n, -1, dtype=np.int64)
    rss0 = rss10 = rss_mb()
    j = 0
    clock = time.perf_counter_ns
    start = clock() + 10_000_000
    t0_trial = float(t_s[0])
    for i in range(n):
        if paced:
            due = start + int(round((float(t_s[i]) - t0_trial) * 1e9))
            wait = due - clock()
            if wait > 300_000 and not spin:
                time.sleep((wait - 200_000) / 1e9)
            while clock() < due:
                pass
            late[i] = clock() - due
        while j < len(order) and us.available_s[order[j]] <= t_s[i]:
            d = order[j]
            a = clock()
            est.add_us(us.time_s[d], us.z_m[d], us.deflection_m[d])
            t_us[j] = clock() - a
            j += 1
            after_us[i] = True
        w = wrench[i]
        base = est._base
        a = clock()
        est.add_ft(t_s[i], depth[i], w)
        b = clock()
        step(x, p, q, h1, float(w[1]), 1e-4, h2, float(w[3]), 1e-6, ph)
        t_ft[i], t_fl[i] = b - a, clock() - b
        trimmed[i] = est._base != base
        if i % 600_000 == 0 and i:
            if i == 600_000:
                rss10 = rss_mb()
            print(f"  {i / 1000 / 60:.0f} min of the trial, add_ft median "
                  f"{np.median(t_ft[i - 10_000:i]) / 1e3:.2f} us (last 10 s)", file=sys.stderr, flush=True)
    rss1 = rss_mb()
    ft_us, fl_us, us_us = t_ft / 1e3, t_fl / 1e3, t_us[:j] / 1e3
    over = ft_us > 100.0
    plain = ~trimmed & ~after_us  # neither a trim nor the first sample after a detection
    out = {"samples": n, "detections": j, "planes": planes, "paced": paced, "spin": spin,
           "add_ft_median_us": float(np.median(ft_us)), "add_ft_p99_us": float(np.percentile(ft_us, 99)),
           "add_ft_p99.9_us": float(np.percentile(ft_us, 99.9)), "add_ft_max_us": float(ft_us.max()),
           "add_ft_over_100us": int(over.sum()),
           "trims": int(trimmed.sum()), "trim_median_us": float(np.median(ft_us[trimmed])),
           "trim_max_us": float(ft_us[trimmed].max()), "trims_over_100us": int((over & trimmed).sum()),
           "after_detection_over_100us": int((over & after_us & ~trimmed).sum()),
           "plain_over_100us": int((over & plain).sum()),
           # the machine's own rate: calls over 100 µs per second of timed work, for the plain
           # add_ft calls and for the floor (a stall hits a call by chance, in proportion to
           # its length; a rate well above the floor's is the estimator's)
           "plain_over_100us_per_s": float((over & plain).sum() / (ft_us[plain].sum() / 1e6)),
           "floor_over_100us_per_s": float((fl_us > 100.0).sum() / (fl_us.sum() / 1e6)),
           "floor_median_us": float(np.median(fl_us)), "floor_p99_us": float(np.percentile(fl_us, 99)),
           "floor_max_us": float(fl_us.max()), "floor_over_100us": int((fl_us > 100.0).sum()),
           "add_ft_over_floor": float(np.median(ft_us) / np.median(fl_us)),
           "add_us_median_us": float(np.median(us_us)) if j else math.nan,
           "add_us_max_us": float(us_us.max()) if j else math.nan,
           # the estimator's first minutes (its detection rows grow to their size), then flat
           "rss_growth_mb": rss1 - rss0, "rss_growth_after_10_min_mb": rss1 - rss10}
    if paced:  # how late each sample's call started against its 1 kHz due time
        out["start_late_p99_us"] = float(np.percentile(late / 1e3, 99))
        out["start_late_max_us"] = float(late.max() / 1e3)
    return out


if __name__ == "__main__":
    import sys

    if "--gap" in sys.argv:
        for k, v in gap_cost().items():
            print(f"{k}: {v:.3f}")
        print(f"load average: {os.getloadavg()}, {time.strftime('%Y-%m-%d %H:%M')}")
        sys.exit(0)
    if "--hour" in sys.argv:
        planes = 2 if "--planes" in sys.argv and sys.argv[sys.argv.index("--planes") + 1] == "2" else 1
        t0 = time.perf_counter()
        res = hour_replay(paced="--paced" in sys.argv, planes=planes, spin="--spin" in sys.argv)
        for k, v in res.items():
            print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
        print(f"wall: {time.perf_counter() - t0:.0f} s; load average: {os.getloadavg()}, "
              f"{time.strftime('%Y-%m-%d %H:%M')}")
        sys.exit(0)

    if "--floor" in sys.argv:
        # three interleaved repeats per plane count, the median of each figure
        repeat = 3
        for planes in (1, 2):
            runs = [floor_ratio(planes=planes) for _ in range(repeat)]
            for k in runs[0]:
                vals = [r[k] for r in runs]
                print(f"{k}: {np.median(vals):.3f}  (runs: {', '.join(f'{v:.3f}' for v in vals)})")
        print(f"load average: {os.getloadavg()}, {platform.processor()}, {time.strftime('%Y-%m-%d %H:%M')}")
        sys.exit(0)
    for k, v in two_planes().items():
        print(f"{k}: {v:.3f}")
    for k, v in pending_cost().items():
        print(f"{k}: {v:.3f}")
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["ratio"] <= r["target_ratio"] else "FAIL")
