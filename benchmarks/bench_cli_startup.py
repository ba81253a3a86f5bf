"""Start-up time of the command line: ``needlefuse --help`` and ``--version``.

Runs each 5 times in fresh subprocesses (wall clock) and prints the medians;
the target is under 0.5 s.  Usage: ``python benchmarks/bench_cli_startup.py``.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import time

RUNS = 5


def _command() -> list[str]:
    exe = shutil.which("needlefuse")
    return [exe] if exe else [sys.executable, "-m", "needlefuse.cli"]


def median_wall_s(args: list[str], runs: int = RUNS) -> float:
    """Median wall time of ``needlefuse ARGS`` over ``runs`` fresh processes."""
    times = []
    env = {**os.environ, "COLUMNS": "100"}
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(_command() + args, check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    subprocess.run(_command() + ["--version"], check=True, capture_output=True)  # warm the file cache
    for args in (["--help"], ["--version"]):
        print(f"needlefuse {' '.join(args):<10} median of {RUNS}: {median_wall_s(args):.3f} s")


if __name__ == "__main__":
    main()
