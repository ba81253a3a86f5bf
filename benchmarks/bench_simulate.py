"""Simulating the 18-trial benchmark (3 tissues x 6 trials). Target (issue 2): <= 30 s.

Also the same benchmark in 3D with needle rotation (issue 10: both lateral
planes, 180-degree flips at 70 and 105 mm, ``simulate_rotation_benchmark``),
reported against the planar figure (no target of its own).

Run: ``python benchmarks/bench_simulate.py``
"""

from __future__ import annotations

import time

from needlefuse.data import simulate_benchmark, simulate_rotation_benchmark


def _best(fn, repeat: int) -> tuple[float, dict]:
    best, logs = float("inf"), {}
    for _ in range(repeat):
        t0 = time.perf_counter()
        logs = fn()
        best = min(best, time.perf_counter() - t0)
    return best, logs


def main(repeat: int = 3) -> dict:
    best, logs = _best(lambda: simulate_benchmark(seed=2016), repeat)
    n = sum(len(t.ft) for lg in logs.values() for t in lg.trials.values())
    n_trials = sum(len(lg.trials) for lg in logs.values())
    best3, logs3 = _best(lambda: simulate_rotation_benchmark(seed=2016), repeat)
    n3 = sum(len(t.ft) for lg in logs3.values() for t in lg.trials.values())
    return {"trials": n_trials, "ft_samples": n, "best_s": best, "target_s": 30.0,
            "3d_ft_samples": n3, "3d_best_s": best3, "3d_over_planar": best3 / best}


if __name__ == "__main__":
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["best_s"] <= r["target_s"] else "FAIL")
