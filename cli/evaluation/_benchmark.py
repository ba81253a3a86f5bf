"""The built-in synthetic benchmark: simulated once, cached in the user's cache folder.

The cache folder is ``$NEEDLEFUSE_CACHE_DIR`` if set, else platformdirs'
``user_cache_dir("needlefuse")`` (``$XDG_CACHE_HOME/needlefuse`` or
``~/.cache/needlefuse`` on Linux).  Building the cache holds a file lock
(``<folder>.lock``), so two processes that start at once do not both
simulate: one builds, the other waits and then reuses its logs.  Every log is
written atomically, so the cache never holds a half-written file.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock
from platformdirs import user_cache_dir

from needlefuse.data import SIMULATOR_VERSION, TISSUES, simulate_benchmark, write_log

__all__ = [
    "BENCHMARK_SEED",
    "BENCHMARK_TRIALS",
    "benchmark_cached",
    "benchmark_dir",
    "benchmark_logs",
    "benchmark_provenance",
    "cache_root",
]

#: Fixed seed of the built-in benchmark (the paper's year).
BENCHMARK_SEED = 2016
#: Trials per tissue of the built-in benchmark.
TRIALS_PER_TISSUE = 6
#: Trials of the built-in benchmark in all (the progress total while simulating it).
BENCHMARK_TRIALS = TRIALS_PER_TISSUE * len(TISSUES)


def benchmark_provenance() -> dict[str, object]:
    """How the built-in benchmark was made: simulator version, seed, trials per tissue.

    Examples
    --------
    >>> benchmark_provenance()["seed"]
    2016
    """
    return {
        "simulator_version": SIMULATOR_VERSION,
        "seed": BENCHMARK_SEED,
        "trials_per_tissue": TRIALS_PER_TISSUE,
        "tissues": list(TISSUES),
    }


def cache_root() -> Path:
    """The needlefuse cache folder: ``$NEEDLEFUSE_CACHE_DIR``, else the platform's user cache folder."""
    env = os.environ.get("NEEDLEFUSE_CACHE_DIR")
    if env:
        return Path(env)
    return Path(user_cache_dir("needlefuse", appauthor=False))


def benchmark_dir() -> Path:
    """The folder of the cached benchmark logs (keyed by simulator version and seed)."""
    # The simulator version is part of the key: a changed simulator never
    # reuses stale logs.
    return cache_root() / f"benchmark-sim{SIMULATOR_VERSION}-seed{BENCHMARK_SEED}"


def _paths() -> list[Path]:
    return [benchmark_dir() / f"{name}.h5" for name in TISSUES]


def benchmark_cached() -> bool:
    """Whether every benchmark log is in the cache."""
    return all(p.is_file() for p in _paths())


def benchmark_lock(timeout_s: float = -1) -> FileLock:
    """The lock held while the cache is built (``<benchmark_dir>.lock``; ``-1``: wait forever)."""
    folder = benchmark_dir()
    folder.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(str(folder) + ".lock", timeout=timeout_s)


def benchmark_logs(progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Paths of the benchmark logs (one per tissue), simulating them if needed.

    Parameters
    ----------
    progress : callable, optional
        Called as ``progress(done, total)`` while simulating.

    Returns
    -------
    list of Path
        One log per tissue of :data:`needlefuse.data.TISSUES`, in that order.
    """
    paths = _paths()
    if benchmark_cached():
        return paths
    with benchmark_lock():
        if benchmark_cached():  # another process built it while we waited
            return paths
        folder = benchmark_dir()
        folder.mkdir(parents=True, exist_ok=True)
        # TRIALS_PER_TISSUE is simulate_benchmark's default (kept implicit: the cache key is unchanged)
        logs = simulate_benchmark(seed=BENCHMARK_SEED, progress=progress)
        for name, log in logs.items():
            write_log(log, folder / f"{name}.h5")  # atomic (needlefuse.data.atomic_output)
    return paths
