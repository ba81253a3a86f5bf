"""The built-in synthetic benchmark: simulated once, cached in the user's cache folder.

The cache folder is ``$NEEDLEFUSE_CACHE_DIR`` if set, else platformdirs'
``user_cache_dir("needlefuse")`` (``$XDG_CACHE_HOME/needlefuse`` or
``~/.cache/needlefuse`` on Linux).  Building the cache holds a file lock
(``<folder>.lock``), so two processes that start at once do not both
simulate: one builds, the other waits and then reuses its logs.  Every log is
written atomically, so the cache never holds a half-written file.

A manifest (``manifest.json``: each log's size and SHA-256, written last) is
checked on every use.  A cache whose manifest is missing or does not match,
or whose files cannot be read, is rebuilt (the ``notify`` callback of
:func:`benchmark_logs` says why), so one damaged file never makes every later
``evaluate`` fail.  A folder without a manifest is rebuilt too, whatever its
logs hold: a valid log there need not be the benchmark (another seed, other
trials, a file copied in), and only simulating tells (the report's
provenance would otherwise claim a seed and trials the logs do not have).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from filelock import FileLock
from platformdirs import user_cache_dir

from needlefuse.data import (
    SIMULATOR_VERSION,
    TISSUES,
    atomic_output,
    write_log,
)
from needlefuse.data._atomic import ensure_room

from ._space import ensure_room_for_log, log_nbytes

__all__ = [
    "BENCHMARK_SEED",
    "BENCHMARK_TRIALS",
    "benchmark_cached",
    "benchmark_dir",
    "benchmark_logs",
    "benchmark_problem",
    "benchmark_provenance",
    "cache_root",
]

#: Fixed seed of the built-in benchmark (the paper's year).
BENCHMARK_SEED = 2016
#: Trials per tissue of the built-in benchmark.
TRIALS_PER_TISSUE = 6
#: Trials of the built-in benchmark in all (the progress total while simulating it).
BENCHMARK_TRIALS = TRIALS_PER_TISSUE * len(TISSUES)


def simulate_benchmark(seed: int, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """:func:`needlefuse.data.simulate_benchmark`, imported only when the cache is (re)built.

    A command that finds the cache intact never loads the simulator (and its scipy)."""
    from needlefuse.data import simulate_benchmark as simulate

    return simulate(seed=seed, progress=progress)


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


#: The manifest of the cache folder: each log's size and SHA-256.
MANIFEST = "manifest.json"
_MANIFEST_KIND = "needlefuse-benchmark-manifest"
#: :func:`benchmark_problem` of a cache without a manifest.
NO_MANIFEST = "no manifest"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest_entries(paths: list[Path]) -> dict[str, dict[str, object]]:
    return {p.name: {"size": p.stat().st_size, "sha256": _sha256(p)} for p in paths}


def _write_manifest(folder: Path, paths: list[Path]) -> None:
    doc = {"kind": _MANIFEST_KIND, "version": 1, **benchmark_provenance(), "files": _manifest_entries(paths)}
    with atomic_output(folder / MANIFEST) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")


def benchmark_problem() -> str | None:
    """Why the cached benchmark cannot be used as it is, or None if it can.

    Returns
    -------
    str or None
        None: every log is there and matches the manifest; ``"missing"``:
        nothing (or not every log) is cached; otherwise the problem found
        (e.g. ``"gelatin-160.h5 does not match the manifest"``;
        :data:`NO_MANIFEST` for a folder without one, which
        :func:`benchmark_logs` rebuilds).
    """
    folder, paths = benchmark_dir(), _paths()
    if not all(p.is_file() for p in paths):
        return "missing"
    try:
        doc = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError:
        return NO_MANIFEST
    except (OSError, ValueError):
        return "the manifest is unreadable"
    files = doc.get("files") if isinstance(doc, dict) else None
    if not isinstance(files, dict) or doc.get("kind") != _MANIFEST_KIND:
        return "the manifest is unreadable"
    for p in paths:
        entry = files.get(p.name)
        if not isinstance(entry, dict):
            return f"{p.name} is not in the manifest"
        try:
            if p.stat().st_size != entry.get("size") or _sha256(p) != entry.get("sha256"):
                return f"{p.name} does not match the manifest (corrupt or changed)"
        except OSError as err:
            return f"{p.name} is unreadable ({err.strerror or err})"
    return None


def benchmark_cached() -> bool:
    """Whether every benchmark log is in the cache and matches its manifest."""
    return benchmark_problem() is None


def benchmark_lock(timeout_s: float = -1) -> FileLock:
    """The lock held while the cache is built (``<benchmark_dir>.lock``; ``-1``: wait forever)."""
    folder = benchmark_dir()
    folder.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(str(folder) + ".lock", timeout=timeout_s)


def benchmark_logs(
    progress: Callable[[int, int], None] | None = None,
    notify: Callable[[str | None], None] | None = None,
) -> list[Path]:
    """Paths of the benchmark logs (one per tissue), simulating them if needed.

    The cache is verified against its manifest (:func:`benchmark_problem`)
    and rebuilt when it does not match.

    Parameters
    ----------
    progress : callable, optional
        Called as ``progress(done, total)`` while simulating.
    notify : callable, optional
        Called once before simulating, as ``notify(None)`` when nothing was
        cached and ``notify(problem)`` when a damaged cache is rebuilt.

    Returns
    -------
    list of Path
        One log per tissue of :data:`needlefuse.data.TISSUES`, in that order.

    Raises
    ------
    needlefuse.data._atomic.OutputError
        The cache cannot be written (an ``OSError``).
    """
    paths = _paths()
    if benchmark_problem() is None:
        return paths
    with benchmark_lock():
        problem = benchmark_problem()  # another process may have built it while we waited
        if problem is None:
            return paths
        if notify is not None:
            notify(None if problem == "missing" else problem)
        folder = benchmark_dir()
        folder.mkdir(parents=True, exist_ok=True)
        try:  # the manifest goes first and comes back last: a half-rebuilt cache never verifies
            (folder / MANIFEST).unlink()
        except FileNotFoundError:
            pass
        # TRIALS_PER_TISSUE is simulate_benchmark's default (kept implicit: the cache key is unchanged)
        logs = simulate_benchmark(seed=BENCHMARK_SEED, progress=progress)
        ensure_room(folder / MANIFEST, sum(log_nbytes(log) for log in logs.values()))
        for name, log in logs.items():
            ensure_room_for_log(log, folder / f"{name}.h5")  # HDF5 can crash on a full disk
            write_log(log, folder / f"{name}.h5")  # atomic (needlefuse.data.atomic_output)
        _write_manifest(folder, paths)
    return paths
