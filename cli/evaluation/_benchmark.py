"""The built-in synthetic benchmark: simulated once, cached in the user's cache folder."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from needlefuse.data import TISSUES, simulate_benchmark, write_log
from needlefuse.data import SIMULATOR_VERSION

__all__ = ["BENCHMARK_SEED", "benchmark_cached", "benchmark_dir", "benchmark_logs", "cache_root"]

#: Fixed seed of the built-in benchmark (the paper's year).
BENCHMARK_SEED = 2016


def cache_root() -> Path:
    """``$NEEDLEFUSE_CACHE_DIR``, else ``$XDG_CACHE_HOME/needlefuse``, else ``~/.cache/needlefuse``."""
    env = os.environ.get("NEEDLEFUSE_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "needlefuse"


def benchmark_dir() -> Path:
    # The simulator version is part of the key: a changed simulator never
    # reuses stale logs.
    return cache_root() / f"benchmark-sim{SIMULATOR_VERSION}-seed{BENCHMARK_SEED}"


def _paths() -> list[Path]:
    return [benchmark_dir() / f"{name}.h5" for name in TISSUES]


def benchmark_cached() -> bool:
    return all(p.is_file() for p in _paths())


def benchmark_logs(progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Paths of the benchmark logs (one per tissue), simulating them if needed."""
    folder = benchmark_dir()
    paths = _paths()
    if benchmark_cached():
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    logs = simulate_benchmark(seed=BENCHMARK_SEED, progress=progress)
    for name, log in logs.items():
        write_log(log, folder / f"{name}.h5")  # atomic: never a half-written cache
    return paths
