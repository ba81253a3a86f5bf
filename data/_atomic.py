"""Atomic output files: written under a temporary name in the same folder, then renamed.

The one helper behind every file needlefuse writes (logs, results files,
figures, the benchmark cache), so that a reader never sees a half-written
file.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["TEMP_MARK", "atomic_output"]

#: Part of every temporary file's name, so that leftovers (a process killed
#: mid-write) are recognisable: ``.<name>.needlefuse-<hex>.tmp``.
TEMP_MARK = ".needlefuse-"


def _new_file_mode(target: Path) -> int:
    # an existing file keeps its mode; a new one gets the umask-governed
    # 0666 (tempfile.mkstemp's 0600 would otherwise survive the rename)
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


@contextmanager
def atomic_output(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    On any error (or interruption) the temporary file is removed and ``path``
    is left as it was.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "result.txt"
    >>> with atomic_output(out) as tmp:
    ...     _ = tmp.write_text("done")
    >>> out.read_text()
    'done'
    """
    path = Path(path)
    mode = _new_file_mode(path)
    while True:
        tmp = path.parent / f".{path.name}{TEMP_MARK}{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            break
        except FileExistsError:  # pragma: no cover - 48 random bits collided
            continue
    try:
        yield tmp
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
