"""Atomic output files: written under a temporary name in the same folder, then renamed.

The one helper behind every file needlefuse writes (logs, results files,
figures, the benchmark cache), so that a reader never sees a half-written
file.  Any failure to write (disk full, read-only filesystem, no permission,
a file where a folder should be) is raised as one :class:`OutputError` that
names the target, and the temporary file is removed.

A process killed mid-write (SIGKILL, a power cut) cannot remove its temporary
file.  Temporary names carry the writer's process id
(``.<name>.needlefuse-<pid>-<hex>.tmp``), and every later write to the same
folder removes the leftovers of writers that are gone (see
:func:`remove_stale_temp_files`).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import stat
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from needlefuse.model import ParameterError

__all__ = [
    "TEMP_MARK", "NotAFileError", "OutputError", "atomic_output", "check_replaceable", "committed",
    "ensure_room", "remove_stale_temp_files",
]

#: Part of every temporary file's name, so that leftovers (a process killed
#: mid-write) are recognisable: ``.<name>.needlefuse-<pid>-<hex>.tmp``.
TEMP_MARK = ".needlefuse-"

#: A leftover of a writer whose process is gone is removed once it is this old (s):
#: a grace period for a writer on another host sharing the folder (its pid means
#: nothing here), whose temporary files live only while a file is written.
DEAD_WRITER_AGE_S = 60.0

#: A leftover without a process id (written before ids were part of the name)
#: is removed once it is this old (s).
LEGACY_AGE_S = 3600.0

#: How many committed paths :func:`committed` remembers (the count is kept in full).
_RECENT = 8

# The files this process has committed (renamed into place), so that a command
# interrupted after writing can say which outputs are complete: the last few
# paths and the total.  Bounded, whatever a long-lived process writes.
class _Commits:
    count = 0
    recent: deque[Path] = deque(maxlen=_RECENT)

_TEMP_RE = re.compile(
    r"^\..+" + re.escape(TEMP_MARK) + r"(?:(?P<pid>[0-9]+)-)?[0-9a-f]{12}(?:\.[A-Za-z0-9]+)*\.tmp$"
)


class OutputError(OSError):
    """An output file could not be written: ``str()`` is one line naming the file.

    An :class:`OSError` (``errno`` and ``filename`` set when known), raised by
    :func:`atomic_output` for any failure to write, whatever raised it (the OS,
    h5py, matplotlib).
    """

    def __init__(self, path: str | os.PathLike, reason: str, err_no: int | None = None) -> None:
        super().__init__(err_no if err_no is not None else errno.EIO, reason, os.fspath(path))
        self.path = os.fspath(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.path}: cannot write output ({self.reason})"


class NotAFileError(ParameterError):
    """An output target that exists and is not a regular file (a FIFO, a device node, a socket).

    Only a regular file may be replaced, also with ``--force``: renaming onto
    ``/dev/null`` (as root) would replace the system's ``/dev/null`` with a
    regular file.  A usage error (exit 2): the user named the wrong target.
    """

    def __init__(self, path: str | os.PathLike, kind: str) -> None:
        self.path = os.fspath(path)
        self.kind = kind
        super().__init__(
            f"{self.path}: is {kind}, not a regular file: only a regular file may be replaced "
            "(name a file for the output)"
        )


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_replaceable(path: str | os.PathLike) -> None:
    """Raise :class:`NotAFileError` if ``path`` exists and is not a regular file.

    A symbolic link is judged by what it points to (``/tmp/out -> /dev/null``
    is refused); a path that does not exist, or cannot be examined, passes
    (the write reports it).
    """
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return
    if not stat.S_ISREG(mode):
        raise NotAFileError(path, _kind(mode))


def _reason(exc: BaseException) -> tuple[str, int | None]:
    """A short reason and errno for a write failure (h5py messages run over many lines)."""
    if isinstance(exc, OSError) and exc.errno:
        return os.strerror(exc.errno), exc.errno
    text = " ".join(str(exc).split())
    m = re.search(r"errno = (\d+)", text)  # h5py: "... errno = 28, error message = ..."
    if m:
        code = int(m.group(1))
        return os.strerror(code), code
    if len(text) > 160:
        text = text[:157] + "..."
    return text or type(exc).__name__, None


def _is_h5py_io_error(exc: RuntimeError) -> bool:
    """Whether a RuntimeError is h5py reporting a failed write (any other is a bug: left alone)."""
    text = str(exc)
    return bool(re.search(r"errno = \d+", text)) or "write failed" in text


def _alive(pid: int) -> bool:
    if pid <= 0:
        return True  # not a process id: never treated as gone
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: it exists (another user's)
        return True
    return True


def remove_stale_temp_files(folder: str | os.PathLike, *, now: float | None = None) -> list[Path]:
    """Remove leftover temporary files of writers that were killed mid-write.

    A file in ``folder`` named like :func:`atomic_output`'s temporary files is
    removed when its writer's process is gone (and the file is older than
    :data:`DEAD_WRITER_AGE_S`), or, for names without a process id, when it is
    older than :data:`LEGACY_AGE_S`.  A temporary file of a live process is
    never removed, nor anything that is not a regular file.  Errors (a file
    that vanished, no permission) are ignored.

    Parameters
    ----------
    folder : path
        The folder to clean.
    now : float, optional
        The current time (``time.time()``), for tests.

    Returns
    -------
    list of Path
        The files removed.
    """
    removed: list[Path] = []
    now = time.time() if now is None else now
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP_RE.match(entry.name)
        if m is None:
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            age = now - entry.stat(follow_symlinks=False).st_mtime
            pid = m.group("pid")
            if pid is None:
                stale = age > LEGACY_AGE_S
            else:
                stale = int(pid) != os.getpid() and not _alive(int(pid)) and age > DEAD_WRITER_AGE_S
            if stale:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def ensure_room(path: str | os.PathLike, nbytes: int) -> None:
    """Raise :class:`OutputError` now if a file of about ``nbytes`` cannot fit at ``path``.

    Checks the free space of ``path``'s filesystem (what an unprivileged
    user may use) and the process's file-size limit (``RLIMIT_FSIZE``).
    Used before writers that cannot fail cleanly on a full disk (HDF5 may
    crash when it closes a file whose writes failed); it is a best effort
    (another process may fill the disk meanwhile), not a guarantee.

    Parameters
    ----------
    path : path
        The file to be written (its folder must exist).
    nbytes : int
        Its expected size, bytes.
    """
    folder = Path(path).parent
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):  # no statvfs (Windows) or no folder: the write will tell
        st = None
    if st is not None and st.f_bavail * st.f_frsize < nbytes:
        free_mb = st.f_bavail * st.f_frsize / 1e6
        raise OutputError(
            path, f"{os.strerror(errno.ENOSPC)}: {free_mb:.1f} MB free, about {nbytes / 1e6:.1f} MB needed",
            errno.ENOSPC,
        )
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    except (ImportError, OSError, ValueError):  # pragma: no cover - not POSIX
        return
    if soft != resource.RLIM_INFINITY and soft < nbytes:
        raise OutputError(
            path, f"{os.strerror(errno.EFBIG)}: file-size limit {soft} bytes, about {nbytes} needed",
            errno.EFBIG,
        )


def _new_file_mode(target: Path) -> int:
    # an existing file keeps its mode; a new one gets the umask-governed
    # 0666 (tempfile.mkstemp's 0600 would otherwise survive the rename)
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def _record_commit(path: Path) -> None:
    _Commits.count += 1
    _Commits.recent.append(path)


def committed() -> tuple[int, list[Path]]:
    """How many files :func:`atomic_output` has committed in this process, and the last few.

    A file counts once its temporary file has been renamed onto the target:
    it is complete.  The command line uses this to name the outputs that an
    interruption (Ctrl-C) came too late to stop.

    Returns
    -------
    count : int
        Files committed so far (each write counts, also of the same path).
    recent : list of pathlib.Path
        The last few of them (at most 8), oldest first.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> before, _ = committed()
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "result.txt"
    >>> with atomic_output(out) as tmp:
    ...     _ = tmp.write_text("done")
    >>> count, recent = committed()
    >>> count - before, recent[-1] == out
    (1, True)
    """
    return _Commits.count, list(_Commits.recent)


@contextmanager
def atomic_output(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    On any error (or interruption) the temporary file is removed and ``path``
    is left as it was.  An existing ``path`` that is not a regular file (a
    FIFO, a device node such as ``/dev/null``, a socket) is never replaced:
    :class:`NotAFileError` (a usage error), before anything is written.
    A failure to write (an :class:`OSError`, or h5py's
    :class:`RuntimeError` for a failed write, raised while creating, writing
    or renaming the file) becomes an :class:`OutputError` naming ``path``;
    any other exception passes unchanged.  Before the
    temporary file is created, stale leftovers of killed writers in the same
    folder are removed (:func:`remove_stale_temp_files`).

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
    check_replaceable(path)  # before any temporary file exists
    mode = _new_file_mode(path)
    remove_stale_temp_files(path.parent)
    while True:
        tmp = path.parent / f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            break
        except FileExistsError:  # pragma: no cover - 48 random bits collided
            continue
        except OSError as exc:
            reason, code = _reason(exc)
            raise OutputError(path, reason, code) from exc
    renaming, count_before = False, 0
    try:
        yield tmp
        os.chmod(tmp, mode)
        check_replaceable(path)  # again: it may have been made a FIFO meanwhile
        renaming, count_before = True, _Commits.count
        os.replace(tmp, path)
        _record_commit(path)
    except BaseException as exc:
        # Ctrl-C runs its Python handler between two bytecodes: it may land after the
        # rename and before the record, and the file is then complete all the same
        if renaming and _Commits.count == count_before and not os.path.lexists(tmp):
            _record_commit(path)
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OutputError):
            raise
        if isinstance(exc, OSError) or (isinstance(exc, RuntimeError) and _is_h5py_io_error(exc)):
            reason, code = _reason(exc)
            raise OutputError(path, reason, code) from exc
        raise
