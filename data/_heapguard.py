"""Guard against HDF5 global heaps that make the HDF5 library loop forever.

Variable-length strings (``format``, ``tissue``, ...) live in *global heap
collections* (signature ``GCOL``).  HDF5 walks a collection's objects by their
declared sizes; a free-space object of size 0 (e.g. after a zero-filled
kilobyte) makes that walk stand still, and HDF5 then spins forever while
holding the GIL, so no thread or signal handler can interrupt it.

:func:`suspicious_heaps` finds every collection header in the file (a
byte search for ``GCOL`` plus header checks: a few ms on a 2 MB log) and walks
its objects exactly as HDF5 does.  Only when some walk cannot terminate
(or would wrap around) does :func:`probe_metadata` run: a fresh interpreter
opens the file and reads every object and attribute, under a time limit.  A
false alarm (the bytes ``GCOL\\x01`` inside ordinary data) then costs one
probe and the file is read normally; a real hang ends the probe at the
limit and the file is rejected.  Valid files never pay for a probe.
"""

from __future__ import annotations

import mmap
import os
import subprocess
import sys

__all__ = ["PROBE_TIMEOUT_S", "probe_metadata", "suspicious_heaps"]

#: Time limit of the metadata probe in a child interpreter (s).
PROBE_TIMEOUT_S = 5.0

_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: A collection header: signature, version 1, three reserved zero bytes.
_GCOL = b"GCOL\x01\x00\x00\x00"


def _sizeof_lengths(buf: mmap.mmap | bytes) -> int:
    """HDF5 "size of lengths" from the superblock (8 when it cannot be told)."""
    for base in (0, 512, 1024, 2048, 4096, 8192):
        if base + 16 > len(buf):
            break
        if buf[base: base + 8] == _SIGNATURE:
            version = buf[base + 8]
            size = buf[base + 14] if version in (0, 1) else buf[base + 10]
            return size if size in (2, 4, 8, 16) else 8
    return 8


def _walk_ok(buf: mmap.mmap | bytes, start: int, size: int, sl: int) -> bool:
    """Whether HDF5's object walk over the collection at ``start`` terminates."""
    end = start + size
    objhdr = 2 + 2 + 4 + sl
    p = start + 8 + sl
    steps = 0
    while p < end:
        if p + objhdr > end:
            return True  # the tail is free space
        idx = int.from_bytes(buf[p: p + 2], "little")
        obj_size = int.from_bytes(buf[p + 8: p + 8 + sl], "little")
        need = objhdr + ((obj_size + 7) & ~7) if idx > 0 else obj_size
        if need == 0 or need >= 1 << 63:
            return False  # HDF5 stands still, or its pointer wraps around
        if need > end - p:
            return True  # HDF5 reports a partially decoded heap
        p += need
        steps += 1
        if steps > size:  # cannot happen (each step advances), but never loop here
            return False
    return True


def suspicious_heaps(path: str | os.PathLike) -> list[int]:
    """Byte offsets of global heap collections whose walk would not terminate.

    Parameters
    ----------
    path : str or os.PathLike
        An HDF5 file (readable; not modified).

    Returns
    -------
    list of int
        Empty for every valid file; otherwise the offsets of the suspicious
        ``GCOL`` headers (which may, rarely, be data that happens to look like
        one: see :func:`probe_metadata`).
    """
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size < 16:
            return []
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            sl = _sizeof_lengths(buf)
            bad: list[int] = []
            i = buf.find(_GCOL)
            while i >= 0:
                hdr = buf[i: i + 8 + sl]
                if len(hdr) == 8 + sl:
                    csize = int.from_bytes(hdr[8:], "little")
                    if 8 + sl <= csize <= size - i and not _walk_ok(buf, i, csize, sl):
                        bad.append(i)
                i = buf.find(_GCOL, i + 1)
            return bad


_PROBE = r"""
import sys
import h5py
def visit(name, obj):
    for key in obj.attrs.keys():
        try:
            obj.attrs[key]
        except Exception:
            pass
with h5py.File(sys.argv[1], "r", locking=False) as f:
    visit("/", f)
    try:
        f.visititems(visit)
    except Exception:
        pass
"""


def probe_metadata(path: str | os.PathLike, timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """Read all metadata of ``path`` in a child interpreter, under a time limit.

    Parameters
    ----------
    path : str or os.PathLike
        The HDF5 file.
    timeout_s : float
        Time limit (s); the child is killed when it is exceeded.

    Returns
    -------
    bool
        ``True`` if the child finished (whatever HDF5 said about the file:
        errors are then reported by the in-process reader), ``False`` if it
        had to be killed (reading the metadata does not terminate).
    """
    try:
        subprocess.run(
            [sys.executable, "-c", _PROBE, os.fspath(path)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return False
    return True
