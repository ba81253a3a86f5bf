"""Simulating the 18-trial benchmark (3 tissues x 6 trials). Target (issue 2): <= 30 s.

Run: ``python benchmarks/bench_simulate.py``
"""

from __future__ import annotations

import time

from needlefuse.data import simulate_benchmark, simulate_template_benchmark


def main(repeat: int = 3) -> dict:
    best = best_tpl = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        logs = simulate_benchmark(seed=2016)
        best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        simulate_template_benchmark(2016)  # 6 gelatin-160 trials through a 20 mm template
        best_tpl = min(best_tpl, time.perf_counter() - t0)
    n = sum(len(t.ft) for lg in logs.values() for t in lg.trials.values())
    n_trials = sum(len(lg.trials) for lg in logs.values())
    return {"trials": n_trials, "ft_samples": n, "best_s": best, "target_s": 30.0,
            "template_6_trials_best_s": best_tpl}


if __name__ == "__main__":
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["best_s"] <= r["target_s"] else "FAIL")
