"""Batch speed: ``evaluate`` of model1, model2, model3, kf and kf-us over the 18-trial
benchmark (~470k F/T samples) against a plain vectorised numpy computation of the three
closed forms alone, on the same in-memory logs.  Target (issue 3): at most 12x.

Run: ``python benchmarks/bench_evaluate.py``  (simulates the benchmark if not cached)
"""

from __future__ import annotations

import platform
import time

import numpy as np

from needlefuse.cli.evaluation import benchmark_logs, evaluate_logs
from needlefuse.data import read_log


def plain_closed_forms(logs) -> float:
    """The three closed forms written directly in numpy (no needlefuse code)."""
    total = 0.0
    for log in logs:
        L, c, ei = log.needle.length_m, log.needle.clamp_offset_m, log.needle.flexural_rigidity_nm2
        for tr in log.trials.values():
            w, b = tr.ft.wrench, tr.ft.depth_m
            fb = w[:, 1]
            mb = w[:, 3] + c * fb
            a = L - b
            # model 1: F_q at a + b/2, F_t at L
            zq = a + b / 2
            ft = (mb + fb * zq) / (zq - L)
            fq = fb - ft
            u1 = fq * zq**2 * (3 * L - zq) / (6 * ei) + ft * L**3 / (3 * ei)
            # model 2: uniform q0 + F_t
            det = -b * b / 2
            q0 = (-L * fb - mb) / det
            ft2 = fb - b * q0
            u2 = (q0 / (24 * ei)) * (3 * L**4 - 4 * a**3 * L + a**4) + ft2 * L**3 / (3 * ei)
            # model 3: eq. 13
            c11, c12, c21, c22 = b, b / 2, b * (-L + b / 2), b / 2 * (-L + b / 3)
            d3 = c11 * c22 - c12 * c21
            q0 = (c22 * fb - c12 * mb) / d3
            q1 = (c11 * mb - c21 * fb) / d3
            d1 = b * (q0 + q1 / 2)
            d2 = b * b * (q0 / 2 + q1 / 6)
            u3 = (b**4 * (q0 / 24 + q1 / 120) - d1 * L**3 / 6 - (d2 - d1 * L) * L**2 / 2) / ei
            total += float(np.nansum(u1) + np.nansum(u2) + np.nansum(u3))
    return total


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(repeat: int = 3) -> dict:
    logs = [read_log(p) for p in benchmark_logs()]
    n = sum(len(t.ft) for lg in logs for t in lg.trials.values())
    models = ["model1", "model2", "model3", "kf", "kf-us"]
    evaluate_logs(logs[:1], models)  # warm-up: numba cache load
    t_eval = _best(lambda: evaluate_logs(logs, models), repeat)
    t_plain = _best(lambda: plain_closed_forms(logs), repeat)
    report = evaluate_logs(logs, models)
    return {
        "ft_samples": n,
        "evaluate_s": t_eval,
        "plain_closed_forms_s": t_plain,
        "ratio": t_eval / t_plain,
        "target_ratio": 12.0,
        "us_per_sample": {k: round(v["us_per_sample"], 3) for k, v in report.timing.items()},
        "machine": f"{platform.machine()} python {platform.python_version()}",
    }


if __name__ == "__main__":
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["ratio"] <= r["target_ratio"] else "FAIL")
