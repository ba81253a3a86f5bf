"""Start-up time of the command line: how long until a user hears back.

Each case runs 5 times in fresh subprocesses (wall clock) and prints the
median:

* ``needlefuse --help`` and ``--version`` (typer and rich only);
* the two errors a newcomer meets first, a missing file (``check nothere.h5``)
  and a bad option (``evaluate --models model4``): target 0.5 s or less;
* ``stream`` until its ``stream: ready`` line (the needle read, the filter
  built and warmed up), with a warm numba cache (a first run compiles the
  kernels into ``$NUMBA_CACHE_DIR`` before the timed ones): target 1 s or less;
* the floor under it: a bare Python process that imports numba and calls one
  cached ``@njit`` function (numba's own start-up: its import, its CPU target's
  registries, which import ``scipy.linalg`` for BLAS, and one cache load).

Usage: ``python benchmarks/bench_cli_startup.py``.  On a busy machine the
figures scale with the load; compare them with ``--version`` in the same run.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUNS = 5
#: The start-up targets (s) of the error cases and of ``stream``'s ready line.
ERROR_TARGET_S = 0.5
STREAM_TARGET_S = 1.0


def _command() -> list[str]:
    exe = shutil.which("needlefuse")
    return [exe] if exe else [sys.executable, "-m", "needlefuse.cli"]


def _env() -> dict[str, str]:
    return {**os.environ, "COLUMNS": "100"}


def median_wall_s(args: list[str], runs: int = RUNS, expect: int = 0) -> float:
    """Median wall time of ``needlefuse ARGS`` over ``runs`` fresh processes (exit code ``expect``)."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        proc = subprocess.run(_command() + args, capture_output=True, env=_env())
        times.append(time.perf_counter() - t0)
        if proc.returncode != expect:
            raise SystemExit(f"needlefuse {' '.join(args)}: exit {proc.returncode}, expected {expect}\n"
                             + proc.stderr.decode(errors="replace"))
    return statistics.median(times)


def stream_ready_s(needle: Path, runs: int = RUNS) -> float:
    """Median time from starting ``needlefuse stream`` to its ``stream: ready`` line on stderr."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        proc = subprocess.Popen(_command() + ["stream", "--needle", str(needle)], stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env())
        assert proc.stderr is not None and proc.stdin is not None
        line = proc.stderr.readline()
        times.append(time.perf_counter() - t0)
        proc.stdin.close()  # EOF: the stream ends with its summary
        proc.stderr.read()
        proc.wait(timeout=60)
        if not line.startswith(b"stream: ready"):
            raise SystemExit(f"stream: no ready line (got {line!r})")
    return statistics.median(times)


_NUMBA_FLOOR = """
import numpy as np
from numba import njit

@njit(cache=True)
def one(x):
    return x[0] + 1.0

one(np.zeros(3))
"""


def numba_floor_s(folder: Path, runs: int = RUNS) -> float:
    """Median wall time of a process that imports numba and calls one cached kernel."""
    script = folder / "numba_floor.py"  # a file: numba caches functions of files only
    script.write_text(_NUMBA_FLOOR)
    subprocess.run([sys.executable, str(script)], check=True, env=_env())  # fills the cache
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, str(script)], check=True, env=_env())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _needle_log(folder: Path) -> Path:
    from needlefuse.data import InsertionProtocol, simulate_log, write_log

    path = folder / "needle.h5"
    log = simulate_log("gelatin-160", n_trials=1, seed=1,
                       protocol=InsertionProtocol(final_depth_m=0.02, rest_before_s=0.1, rest_after_s=0.1))
    write_log(log, path)
    return path


def main() -> None:
    subprocess.run(_command() + ["--version"], check=True, capture_output=True)  # warm the file cache
    rows = [
        ("--help", median_wall_s(["--help"]), None),
        ("--version", median_wall_s(["--version"]), None),
        ("check nothere.h5", median_wall_s(["check", "nothere.h5"], expect=3), ERROR_TARGET_S),
        ("evaluate --models model4", median_wall_s(["evaluate", "--models", "model4"], expect=2),
         ERROR_TARGET_S),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        needle = _needle_log(Path(tmp))
        stream_ready_s(needle, runs=1)  # compiles into the numba cache if it is cold
        rows.append(("stream (until ready)", stream_ready_s(needle), STREAM_TARGET_S))
        rows.append(("(floor: numba + 1 kernel)", numba_floor_s(Path(tmp)), None))
    for name, seconds, target in rows:
        met = target is not None and seconds <= target
        verdict = "" if target is None else f"  (target <= {target:g} s: {'met' if met else 'NOT met'})"
        print(f"needlefuse {name:<26} median of {RUNS}: {seconds:.3f} s{verdict}")


if __name__ == "__main__":
    main()
