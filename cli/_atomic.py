"""Atomic output files: written under a temporary name in the same folder, then renamed."""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_output"]


@contextmanager
def atomic_output(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    On any error the temporary file is removed and ``path`` is left as it was,
    so a reader never sees a half-written file.  The file is created with the
    usual umask-governed mode (``tempfile.mkstemp``'s 0600 would survive the
    rename).
    """
    path = Path(path)
    while True:
        tmp = path.parent / f".{path.name}-{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:  # pragma: no cover - 48 random bits collided
            continue
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
