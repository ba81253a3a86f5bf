"""Batch speed: ``evaluate`` of model1, model2, model3, kf and kf-us over the 18-trial
benchmark (~470k F/T samples) against a plain vectorised numpy computation of the three
closed forms alone, on the same in-memory logs.  Target (issue 3): at most 12x.

Run: ``python benchmarks/bench_evaluate.py``  (simulates the benchmark if not cached)

``python benchmarks/bench_evaluate.py --filters [--long]`` (issue 19): ``evaluate --jobs 1``
of model3, kf, kf-us and kf-us-smoothed, each in a fresh process (its wall time and its peak
resident memory), on the benchmark's ~30-s trials or (``--long``) on one simulated trial of
2 million F/T samples (cached under ``$NEEDLEFUSE_CACHE_DIR``); ratios to model3.  Targets:
kf <= 2x, kf-us <= 2.5x model3's wall time; on the long trial peak memory kf, kf-us <= 2x,
kf-us-smoothed <= 2.5x model3's.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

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


FILTER_MODELS = ("model3", "kf", "kf-us", "kf-us-smoothed")
TARGET_TIME = {"kf": 2.0, "kf-us": 2.5}
TARGET_MEM = {"kf": 2.0, "kf-us": 2.0, "kf-us-smoothed": 2.5}


def slow_insertion_log(name: str, speed_m_per_s: float) -> Path:
    """One simulated gelatin trial to 0.14 m at ``speed_m_per_s`` (1 kHz samples), cached as
    ``name`` under NEEDLEFUSE_CACHE_DIR/bench (written to a temporary file, then renamed)."""
    from needlefuse.data import InsertionProtocol, simulate_log, write_log

    root = Path(os.environ.get("NEEDLEFUSE_CACHE_DIR", "/tmp")) / "bench"
    root.mkdir(parents=True, exist_ok=True)
    path = root / name
    if not path.exists():
        proto = InsertionProtocol(final_depth_m=0.14, speed_m_per_s=speed_m_per_s)
        log = simulate_log("gelatin-160", n_trials=1, seed=7, protocol=proto)
        tmp = path.with_suffix(".tmp.h5")
        write_log(log, tmp)
        tmp.replace(path)
    return path


def long_log_path() -> Path:
    """One simulated trial of 2 million F/T samples at 1 kHz (0.14 m at 0.07 mm/s), cached."""
    return slow_insertion_log("long-2M.h5", 0.14 / 1999.0)


def _cli(model: str, paths: list[Path]) -> dict:
    """``needlefuse evaluate --models model --jobs 1 --json paths`` in a child process: its wall
    time (process start, reading the logs, the variant, the metrics) and its peak RSS."""
    exe = Path(sys.executable).with_name("needlefuse")
    cmd = [str(exe), "evaluate", "--models", model, "--jobs", "1", "--json", *map(str, paths)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{model}: exit {proc.returncode}: {proc.stderr.read().decode()[-500:]}")
    return {"model": model, "wall_s": wall, "peak_mib": usage.ru_maxrss / 1024.0}


def filters(long: bool, repeat: int = 3) -> dict:
    """Each model in a fresh process (peak memory is per process); median wall time of
    ``repeat``, interleaved (model3, kf, ... then again) so that machine noise hits all alike."""
    paths = [long_log_path()] if long else [Path(p) for p in benchmark_logs()]
    _cli("kf-us", paths[:1])  # numba's cache filled, not timed
    runs: dict[str, list[dict]] = {m: [] for m in FILTER_MODELS}
    for _ in range(repeat):
        for model in FILTER_MODELS:
            runs[model].append(_cli(model, paths))
    out = {}
    for model, rs in runs.items():
        out[model] = {"wall_s": float(np.median([r["wall_s"] for r in rs])),
                      "peak_mib": float(max(r["peak_mib"] for r in rs))}
    base = out["model3"]
    for r in out.values():
        r["time_ratio"] = r["wall_s"] / base["wall_s"]
        r["mem_ratio"] = r["peak_mib"] / base["peak_mib"]
    return out


if __name__ == "__main__":
    if "--filters" in sys.argv:
        long = "--long" in sys.argv
        res = filters(long, repeat=1 if long else 3)
        print(f"{'long 2M-sample trial' if long else 'benchmark 30-s trials'}, {platform.processor()}, "
              f"{time.strftime('%Y-%m-%d')}")
        for model, r in res.items():
            goal_t = TARGET_TIME.get(model)
            goal_m = TARGET_MEM.get(model) if long else None
            print(f"{model:15s} {r['wall_s']:7.2f} s  x{r['time_ratio']:.2f}"
                  + (f" (<= {goal_t})" if goal_t else "")
                  + f"   peak {r['peak_mib']:7.0f} MiB  x{r['mem_ratio']:.2f}"
                  + (f" (<= {goal_m})" if goal_m else ""))
        sys.exit(0)
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["ratio"] <= r["target_ratio"] else "FAIL")
