"""Room for a log before it is written (see :func:`needlefuse.data._atomic.ensure_room`)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from needlefuse.data import ExperimentLog
from needlefuse.data._atomic import ensure_room

__all__ = ["ensure_room_for_log", "log_nbytes"]

#: HDF5 overhead allowed for per file and per dataset (superblock, headers, B-trees), bytes.
_FILE_OVERHEAD = 64 * 1024
_DATASET_OVERHEAD = 8 * 1024


def _arrays(obj: Any, seen: set[int]) -> tuple[int, int]:
    if id(obj) in seen:
        return 0, 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.size * 8, 1  # written as float64
    if isinstance(obj, dict):
        items: list[Any] = list(obj.values())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        items = [getattr(obj, f.name) for f in dataclasses.fields(obj)]
    else:
        return 0, 0
    total = count = 0
    for item in items:
        b, n = _arrays(item, seen)
        total, count = total + b, count + n
    return total, count


def log_nbytes(log: ExperimentLog) -> int:
    """About how many bytes :func:`needlefuse.data.write_log` writes for ``log`` (an upper estimate).

    The arrays (as float64, uncompressed) plus HDF5's overhead.
    """
    data, n = _arrays(log.trials, set())
    return data + _FILE_OVERHEAD + n * _DATASET_OVERHEAD


def ensure_room_for_log(log: ExperimentLog, path: str | os.PathLike) -> None:
    """Raise :class:`~needlefuse.data._atomic.OutputError` if ``log`` cannot fit at ``path``.

    HDF5 may crash (segfault) when it closes a file whose writes failed, so a
    full disk is reported before :func:`~needlefuse.data.write_log` starts.
    """
    ensure_room(path, log_nbytes(log))
