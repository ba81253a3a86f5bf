"""CSV import's reader on a 1,000,000-row x 8-column recording (issue 20: <= 3 s, <= 4x the output).

Writes the file once (``t,pos,fx,fy,fz,mx,my,mz``, ``%.9g``) into a temporary folder, then
reads all 8 columns with ``CsvSource`` as ``needlefuse import`` does, 3 times in one process,
and reports the median wall and CPU time; the peak memory is the peak of what a fresh process
that reads it once allocates (tracemalloc), against the 64 MB of float64 output.

Usage: ``python benchmarks/bench_csv.py [--rows 1000000]``
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

COLUMNS = ["t", "pos", "fx", "fy", "fz", "mx", "my", "mz"]

# numpy reports its buffers to tracemalloc: the peak of what the read allocated at once
_READ_ONCE = """
import sys, tracemalloc
from pathlib import Path
from needlefuse.data._import_sources import CsvSource
tracemalloc.start()
src = CsvSource(Path(sys.argv[1]), columns={cols!r})
arrays = [src.column(c) for c in {cols!r}]
print(tracemalloc.get_traced_memory()[1])
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    args = ap.parse_args()
    from needlefuse.data._import_sources import CsvSource

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ft.csv"
        data = rng.normal(size=(args.rows, len(COLUMNS)))
        data[:, 0] = np.arange(args.rows) * 1e-3
        np.savetxt(path, data, fmt="%.9g", delimiter=",", header=",".join(COLUMNS), comments="")
        walls, cpus = [], []
        for _ in range(3):
            w0, c0 = time.perf_counter(), time.process_time()
            src = CsvSource(path, columns=COLUMNS)
            got = [src.column(c) for c in COLUMNS]
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
        assert np.array_equal(got[1], np.loadtxt(path, delimiter=",", skiprows=1, usecols=1))
        peak = int(subprocess.run([sys.executable, "-c", _READ_ONCE.format(cols=COLUMNS), str(path)],
                                  capture_output=True, text=True, check=True).stdout)
        out_bytes = args.rows * len(COLUMNS) * 8
        size_mb = path.stat().st_size / 1e6
    print(f"{args.rows} rows x {len(COLUMNS)} columns ({size_mb:.0f} MB): wall median "
          f"{statistics.median(walls):.2f} s (runs {', '.join(f'{w:.2f}' for w in walls)}), CPU median "
          f"{statistics.median(cpus):.2f} s; peak memory {peak / 1e6:.0f} MB = {peak / out_bytes:.2f}x "
          f"the output (targets: <= 3 s, <= 4x)")
    print(f"machine: {platform.machine()}, Python {platform.python_version()}, numpy {np.__version__}, "
          f"load average {' '.join(f'{x:.1f}' for x in __import__('os').getloadavg())}")


if __name__ == "__main__":
    main()
