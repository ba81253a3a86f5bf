"""Simulating the 18-trial benchmark (3 tissues x 6 trials). Target (issue 2): <= 30 s.

Also, without targets of their own: the same benchmark in 3D with needle
rotation (issue 10: both lateral planes, 180-degree flips at 70 and 105 mm,
``simulate_rotation_benchmark``) and the template benchmark (6 gelatin-160
trials through a 20 mm grid template).

Run: ``python benchmarks/bench_simulate.py``
"""

from __future__ import annotations

import time

from needlefuse.data import simulate_benchmark, simulate_rotation_benchmark, simulate_template_benchmark


def _best(fn, repeat: int) -> tuple[float, float, dict]:
    """Best wall time and best CPU time of this process (the latter is what a
    machine shared with other jobs still measures fairly)."""
    best, best_cpu, logs = float("inf"), float("inf"), {}
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        logs = fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, best_cpu, logs


def main(repeat: int = 3) -> dict:
    best, cpu, logs = _best(lambda: simulate_benchmark(seed=2016), repeat)
    n = sum(len(t.ft) for lg in logs.values() for t in lg.trials.values())
    n_trials = sum(len(lg.trials) for lg in logs.values())
    best3, cpu3, logs3 = _best(lambda: simulate_rotation_benchmark(seed=2016), repeat)
    n3 = sum(len(t.ft) for lg in logs3.values() for t in lg.trials.values())
    best_tpl, _, _ = _best(lambda: simulate_template_benchmark(2016), repeat)
    return {"trials": n_trials, "ft_samples": n, "best_s": best, "cpu_s": cpu, "target_s": 30.0,
            "3d_ft_samples": n3, "3d_best_s": best3, "3d_cpu_s": cpu3, "3d_over_planar_cpu": cpu3 / cpu,
            "template_6_trials_best_s": best_tpl}


if __name__ == "__main__":
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["best_s"] <= r["target_s"] else "FAIL")
