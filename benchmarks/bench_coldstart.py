"""Cold start: the first ``needlefuse evaluate`` from an empty numba cache against a warm one.

Makes its own 4-trial log with ``needlefuse simulate`` (one tissue, 4 trials),
then runs ``needlefuse evaluate LOG --models model3,kf,kf-us,kf-us-smoothed``
in fresh subprocesses: first with an empty temporary ``NUMBA_CACHE_DIR``
(every kernel compiles), then twice more with the cache that run filled
(the warm figure is the faster of the two).  Target (issue 7): cold <= 5x warm.

Run: ``python benchmarks/bench_coldstart.py``
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODELS = "model3,kf,kf-us,kf-us-smoothed"
TARGET_RATIO = 5.0


def _cli() -> list[str]:
    # the console script of the active environment (the same interpreter's bin folder)
    exe = Path(sys.executable).with_name("needlefuse")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "needlefuse.cli"]


def _timed(args: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(_cli() + args, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> dict:
    with tempfile.TemporaryDirectory(prefix="needlefuse-cold-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cache"), MPLBACKEND="Agg")
        logs = Path(tmp) / "logs"
        subprocess.run(
            _cli() + ["simulate", str(logs), "--tissue", "gelatin-160", "--trials", "4",
                      "--seed", "1"],
            env=env, check=True, stdout=subprocess.DEVNULL,
        )
        # simulate may have compiled kernels of its own: start evaluate from an empty cache
        subprocess.run(["rm", "-rf", env["NUMBA_CACHE_DIR"]], check=True)
        log = str(logs / "gelatin-160.h5")
        args = ["evaluate", log, "--models", MODELS, "--json"]
        cold = _timed(args, env)
        warm = min(_timed(args, env) for _ in range(2))
    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        cpu = platform.processor()
    return {
        "cold_s": cold,
        "warm_s": warm,
        "ratio": cold / warm,
        "target_ratio": TARGET_RATIO,
        "machine": f"{cpu}, nproc {os.cpu_count()}, python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
    }


if __name__ == "__main__":
    r = main()
    for k, v in r.items():
        print(f"{k}: {v:.2f}" if isinstance(v, float) else f"{k}: {v}")
    print("PASS" if r["ratio"] <= r["target_ratio"] else "FAIL")
