"""Readers of foreign recordings for ``needlefuse import``: CSV, MATLAB (v5, v7.3), ROS bags.

Each reader returns raw float64 arrays for the channel names a mapping file
gives; units, time origins and the log's validation are the mapping's job
(:mod:`._import_mapping`).  A problem raises :class:`SourceError` with the
problem only; the caller adds the mapping file, the trial and the key.
"""

from __future__ import annotations

import csv
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BAG_SUFFIXES", "BagSource", "CsvSource", "MatSource", "SourceError", "TopicChannel", "open_source",
]

#: File suffixes read as ROS bags (a rosbag2 folder is recognised by its metadata.yaml).
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


class SourceError(Exception):
    """A channel that cannot be read; the message names the column/variable/topic."""


# -- CSV --------------------------------------------------------------------------------------
#: A number: a decimal in ASCII (optional sign, digits with at most one decimal
#: point, optional exponent), or nan / inf / infinity (any case, optional sign),
#: blanks around it allowed.  No ``_`` digit separators, no hexadecimal, no
#: non-ASCII digits or blanks (``float()`` takes them all).
_NUMBER = r'[ \t]*(?:[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[+-]?(?i:nan|inf|infinity))[ \t]*'
#: A data cell: the number, blanks around it, optionally the whole cell in double quotes.
_CELL = re.compile(f'{_NUMBER}|"{_NUMBER}"', re.ASCII)
_BLANK_CELL = re.compile(r'[ \t]*|""', re.ASCII)
#: Bytes read per parse step (whole lines); bounds the memory beyond the output.
_CHUNK_BYTES = 1 << 23


class CsvSource:
    """A CSV file: a header row, an optional units row, then one sample per row.

    Opening checks the file's structure (every row has the header's number of
    cells) in one vectorised pass; the columns a mapping names are parsed on
    first use, all at once, with numpy's C parser in chunks of whole lines into
    column-major float64 arrays (1M rows x 8 columns: docs/performance.md).
    Columns nobody names are never parsed (they may hold text).  A cell is a
    decimal number in ASCII, ``nan``/``inf`` (any case), or blank (NaN); see
    :data:`_CELL`.  ``decimal=","`` reads decimal commas (the delimiter must
    then be another character, and a ``.`` in a number is an error).  When
    ``delimiter`` is None and the header has no comma but a ``;`` or a tab,
    that is the delimiter.  Messages name the file as ``label`` (its path as
    the mapping writes it).
    """

    kind = "csv"

    def __init__(self, path: Path, delimiter: str | None = ",", *, label: str | None = None,
                 decimal: str = ".", units_row: bool = False, columns: list[str] | None = None) -> None:
        self.path = path
        self.label = label if label is not None else path.name
        self.decimal = decimal
        self._cols: dict[int, NDArray] = {}
        self._bad: dict[int, str] = {}
        self._wanted: set[int] = set()
        self._columns = list(columns or [])
        try:
            self._open(delimiter, units_row)
        except MemoryError:
            raise SourceError(f"{self.label}: input too large (out of memory while reading it)") from None
        except (OSError, UnicodeDecodeError) as err:
            raise SourceError(f"cannot read {self.label}: {err}") from None

    # -- structure -----------------------------------------------------------------------
    def _open(self, delimiter: str | None, units_row: bool) -> None:
        with open(self.path, "rb") as fh:
            head = fh.readline()
            if head.startswith(b"\xef\xbb\xbf"):
                head = head[3:]
            text = head.decode("utf-8").rstrip("\r\n")
            if not text.strip() and not fh.read(1 << 16).strip():
                raise SourceError(f"{self.label} is empty (no header row)")
            self.delimiter = self._pick_delimiter(text, delimiter)
            if self.decimal == "," and self.delimiter == ",":
                raise SourceError(f"{self.label}: decimal = \",\" needs another delimiter "
                                  "(e.g. delimiter = \";\")")
            cells = next(csv.reader([text], delimiter=self.delimiter)) if text else []
            self.header = [h.strip() for h in cells]
            fh.seek(len(head) + (3 if self._bom(fh) else 0))
            self.first_line = 2
            if units_row:
                fh.readline()
                self.first_line = 3
            start = fh.tell()
            end = self._data_end(fh, start, self.delimiter.encode("utf-8"))
            self.want(self._columns)
            cols = sorted(self._wanted)
            # the named columns are parsed in the same pass as the structure is checked
            n_rows = self._count_rows(fh, start, end)
            out = np.empty((len(cols), n_rows), dtype=np.float64)
            #: (byte offset, byte length, first line number, lines) of each chunk of whole lines
            self._chunks: list[tuple[int, int, int, int]] = []
            fh.seek(start)
            pos, line = start, self.first_line
            while pos < end:
                chunk = fh.read(min(_CHUNK_BYTES, end - pos))
                if pos + len(chunk) < end:  # whole lines only: the partial last line goes to the next
                    cut = chunk.rfind(b"\n") + 1
                    if cut == 0:
                        chunk += fh.readline()
                    else:
                        chunk = chunk[:cut]
                        fh.seek(pos + cut)
                k = _count_byte(chunk, 10) + (0 if chunk.endswith(b"\n") else 1)
                self._check_rows(chunk, line, k, precise=len(cols) < len(self.header))
                self._fill(out, cols, chunk, line, k, line - self.first_line)
                self._chunks.append((pos, len(chunk), line, k))
                pos += len(chunk)
                line += k
        self.n_rows = line - self.first_line
        assert self.n_rows == n_rows
        for a, c in enumerate(cols):
            self._cols[c] = out[a]

    @staticmethod
    def _count_rows(fh: Any, start: int, end: int) -> int:
        fh.seek(start)
        n, pos, last = 0, start, b"\n"
        while pos < end:
            buf = fh.read(min(_CHUNK_BYTES, end - pos))
            if not buf:
                break
            pos += len(buf)
            n += _count_byte(buf, 10)
            last = buf[-1:]
        return n + (0 if last == b"\n" else 1)

    @staticmethod
    def _bom(fh: Any) -> bool:
        fh.seek(0)
        return fh.read(3) == b"\xef\xbb\xbf"

    def _pick_delimiter(self, header: str, delimiter: str | None) -> str:
        if delimiter is not None:
            return delimiter
        if "," not in header:
            for cand in (";", "\t"):
                if cand in header:
                    return cand
        return ","

    @staticmethod
    def _data_end(fh: Any, start: int, delimiter: bytes = b",") -> int:
        """The offset after the last line with a cell that is not blank.

        Trailing lines of blanks and delimiters only (``,,,``) are no samples, as before.
        """
        fh.seek(0, 2)
        end = fh.tell()
        while end > start:
            step = min(1 << 16, end - start)
            fh.seek(end - step)
            stripped = fh.read(step).rstrip(b" \t\r\n" + delimiter)
            if stripped:
                end = end - step + len(stripped)
                fh.seek(end)
                return end + len(fh.readline())  # the rest of that line, its line break included
            end -= step
        return start

    def _check_rows(self, chunk: bytes, line: int, k: int = 0, *, precise: bool = True) -> None:
        """Every row has the header's number of cells (vectorised unless a cell is quoted).

        Not ``precise``: the chunk's delimiter count and its blank lines only; numpy's
        parser, reading every column, then refuses a row of another length itself.
        """
        ncol = len(self.header)
        if b'"' in chunk:
            self._check_rows_slowly(chunk, line)
            return
        d = self.delimiter.encode("utf-8")
        buf = np.frombuffer(chunk, dtype=np.uint8)
        if (not precise and len(d) == 1 and _count_byte(buf, d[0]) == k * (ncol - 1)
                and not _has_blank_line(buf)):
            return
        breaks = np.flatnonzero(buf == 10)
        starts = np.concatenate(([0], breaks + 1))
        ends = np.concatenate((breaks, [buf.size]))
        if starts[-1] == buf.size:  # nothing after the last line break
            starts, ends = starts[:-1], ends[:-1]
        delims = np.flatnonzero(buf == ord(self.delimiter)) if len(self.delimiter.encode()) == 1 else None
        if delims is None:  # a multi-byte delimiter: rare, the csv module counts
            self._check_rows_slowly(chunk, line)
            return
        counts = np.searchsorted(delims, ends) - np.searchsorted(delims, starts)
        has_cr = (ends > starts) & (buf[np.maximum(ends - 1, 0)] == 13)
        blank = (ends - starts - has_cr) == 0
        bad = np.flatnonzero((counts != ncol - 1) | blank)
        if bad.size:
            i = int(bad[0])
            self._check_rows_slowly(chunk[starts[i]: ends[i] + 1], line + i)

    def _check_rows_slowly(self, chunk: bytes, line: int) -> None:
        ncol = len(self.header)
        lines = chunk.split(b"\n")
        if not lines[-1]:
            lines.pop()
        for i, raw in enumerate(lines):
            text = raw.decode("utf-8", "replace").rstrip("\r")
            cells = next(csv.reader([text], delimiter=self.delimiter)) if text else []
            if len(cells) != ncol:
                hint = " (a blank line)" if not text.strip() else ""
                if len(cells) == 1 and ncol > 1:
                    hint = _delimiter_hint(text) or hint
                raise SourceError(f"{self.label} line {line + i}: {len(cells)} cells, the header has {ncol} "
                                  f"(ragged row){hint}")

    # -- values --------------------------------------------------------------------------
    def want(self, names: list[str]) -> None:
        """Columns that will be read: parsed together, in one pass, on the first :meth:`column`."""
        for name in names:
            if name in self.header:
                self._wanted.add(self.header.index(name))

    def _parse(self, cols: list[int]) -> None:
        """A later pass for columns that were not named when the file was opened."""
        out = np.empty((len(cols), self.n_rows), dtype=np.float64)
        with open(self.path, "rb") as fh:
            for pos, size, line, k in self._chunks:
                fh.seek(pos)
                self._fill(out, cols, fh.read(size), line, k, line - self.first_line)
        for a, c in enumerate(cols):
            self._cols[c] = out[a]

    def _fill(self, out: NDArray, cols: list[int], chunk: bytes, line: int, k: int, row: int) -> None:
        """Rows ``row`` .. ``row + k`` of ``out`` (one row per column of ``cols``) from ``chunk``."""
        todo = [c for c in cols if c not in self._bad]
        block = self._values(chunk, todo, k)
        if block is not None:
            if todo == cols:
                out[:, row: row + k] = block.T
            else:
                for c in todo:
                    out[cols.index(c), row: row + k] = block[:, todo.index(c)]
            # numpy's parser takes Unicode blanks (a no-break space), and with decimal commas a
            # '.' would pass: the named cells of those rows, and only those, go through the grammar
            if not chunk.isascii():
                self._check_lines(chunk, line, todo, np.frombuffer(chunk, dtype=np.uint8) >= 128)
            if self.decimal == "," and b"." in chunk:
                self._check_lines(chunk, line, todo, np.frombuffer(chunk, dtype=np.uint8) == ord("."))
            return
        self._check_rows(chunk, line)  # a ragged row is the file's problem, not a column's
        for c in todo:  # some column has a bad cell: one at a time, each bad one diagnosed
            one = self._values(chunk, [c], k)
            if one is None:
                self._bad[c] = self._diagnose(chunk, line, c)
            else:
                out[cols.index(c), row: row + k] = one[:, 0]

    def _values(self, chunk: bytes, cols: list[int], k: int) -> NDArray | None:
        """Columns ``cols`` of the ``k`` rows of ``chunk`` as (k, len(cols)), None if a cell is bad."""
        if not cols:
            return np.empty((k, 0))
        body = chunk
        if self.decimal == ",":
            body = body.replace(b",", b".")
        for attempt in (body, None):
            if attempt is None:
                attempt = self._fill_blanks(body, self.delimiter.encode("utf-8"))
            try:
                block = self._loadtxt(attempt, cols)
            except (ValueError, UnicodeDecodeError):
                continue
            if block.shape == (k, len(cols)):
                return block
        return None

    def _loadtxt(self, body: bytes, cols: list[int]) -> NDArray:
        import io
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled here
            # bytes in, decoded by numpy: ~10 % less CPU than a str in a StringIO
            block = np.loadtxt(io.BytesIO(body), delimiter=self.delimiter, comments=None, quotechar='"',
                               dtype=np.float64, ndmin=2, usecols=cols, encoding="utf-8")
        return block.reshape(-1, len(cols))

    def _fill_blanks(self, body: bytes, d: bytes) -> bytes:
        dd = re.escape(d)
        # the blank cells of _BLANK_CELL: blanks only, or "" (nothing else may become NaN)
        blank = re.compile(rb"(^|" + dd + rb")(?:[ \t]*|\"\")(?=" + dd + rb"|\r?$)", re.M)
        # not after the last line break (no line there: "^" would match the end)
        tail = b"\n" if body.endswith(b"\n") else b""
        return blank.sub(rb"\1nan", body[: len(body) - len(tail)]) + tail

    def _check_lines(self, chunk: bytes, line: int, cols: list[int], flagged: NDArray) -> None:
        """The grammar on the named cells of the lines holding a ``flagged`` byte."""
        buf = np.frombuffer(chunk, dtype=np.uint8)
        breaks = np.flatnonzero(buf == 10)
        starts = np.concatenate(([0], breaks + 1))
        for i in np.unique(np.searchsorted(breaks, np.flatnonzero(flagged))):
            i = int(i)
            stop = int(breaks[i]) if i < breaks.size else len(chunk)
            text = chunk[int(starts[i]): stop].decode("utf-8", "replace").rstrip("\r")
            cells = next(csv.reader([text], delimiter=self.delimiter))
            for c in cols:
                if c not in self._bad:
                    problem = self._cell_problem(cells[c], c, line + i)
                    if problem:
                        self._bad[c] = problem

    def _cell_problem(self, cell: str, col: int, n: int) -> str | None:
        """The message for a cell of the grammar's, or None if it is a number or blank."""
        if _BLANK_CELL.fullmatch(cell):
            return None
        name = self.header[col]
        candidate = cell
        if self.decimal == ",":
            if "." in cell:
                return (f"column {name!r}, line {n} of {self.label}: cell {cell!r} has a '.' but "
                        "decimal = \",\" (thousands separators are not read)")
            candidate = cell.replace(",", ".")
        if _CELL.fullmatch(candidate):
            return None
        return (f"column {name!r}, line {n} of {self.label}: non-numeric cell {cell!r}"
                f"{self._cell_hint(cell, n)}")

    def _diagnose(self, chunk: bytes, line: int, col: int) -> str:
        """The message of the first bad cell of column ``col`` in ``chunk`` (slow, exact)."""
        lines = chunk.split(b"\n")
        if not lines[-1]:
            lines.pop()
        for i, raw in enumerate(lines):
            text = raw.decode("utf-8", "replace").rstrip("\r")
            cells = next(csv.reader([text], delimiter=self.delimiter))
            problem = self._cell_problem(cells[col], col, line + i)
            if problem:
                return problem
        # pragma: no cover - numpy's parser and _CELL agree (tests/data/test_import_round2.py)
        return f"column {self.header[col]!r} of {self.label}: unreadable"

    def _cell_hint(self, cell: str, line: int) -> str:
        if re.fullmatch(r"[ \t]*[+-]?[0-9]+,[0-9]+(?:[eE][+-]?[0-9]+)?[ \t]*", cell) and self.decimal != ",":
            return " (decimal commas? set decimal = \",\")"
        if line == self.first_line == 2 and re.search(r"[^\W\d_]", cell):
            return " (a units row under the header? set units_row = true)"
        if "_" in cell or any(ch.isdigit() and not ch.isascii() for ch in cell):
            return " (a number is ASCII digits, without '_' separators)"
        return ""

    # -- columns -----------------------------------------------------------------------
    def column(self, name: str) -> NDArray:
        """Column ``name`` as float64 (blank cells and 'nan' are NaN)."""
        try:
            j = self.header.index(name)
        except ValueError:
            hint = _delimiter_hint(self.header[0]) if len(self.header) == 1 else ""
            raise SourceError(
                f"column {name!r} not in {self.label} (columns: {', '.join(self.header)}){hint}"
            ) from None
        if j not in self._cols and j not in self._bad:
            self._wanted.add(j)
            try:
                self._parse(sorted(c for c in self._wanted if c not in self._cols and c not in self._bad))
            except MemoryError:
                raise SourceError(f"{self.label}: input too large (out of memory while reading it)") from None
            except OSError as err:
                raise SourceError(f"cannot read {self.label}: {err}") from None
        if j in self._bad:
            raise SourceError(self._bad[j])
        return self._cols[j]


def _count_byte(chunk: bytes | NDArray, byte: int) -> int:
    """How often ``byte`` occurs in ``chunk``: numpy's vectorised compare, ~25x ``bytes.count``."""
    buf = np.frombuffer(chunk, dtype=np.uint8) if isinstance(chunk, bytes) else chunk
    return int(np.count_nonzero(buf == byte))


def _has_blank_line(buf: NDArray) -> bool:
    """A line of nothing (``\\n`` or ``\\r\\n``) in the byte array of whole lines ``buf``."""
    if buf.size == 0:
        return False
    breaks = np.flatnonzero(buf == 10)
    if breaks.size == 0:
        return False
    # a break at 0 or after "\\r" at 0 starts the chunk with a blank line; two breaks one
    # apart are "\\n\\n", two apart with "\\r" between them "\\n\\r\\n"
    if breaks[0] == 0 or (breaks[0] == 1 and buf[0] == 13):
        return True
    gaps = np.diff(breaks)
    if np.any(gaps == 1):
        return True
    two = breaks[1:][gaps == 2]
    return bool(np.any(buf[two - 1] == 13))


def _delimiter_hint(text: str) -> str:
    for cand, shown in ((";", "';'"), ("\t", "'\\t'")):
        if cand in text:
            return f"; a {shown}-separated file? set delimiter = {shown}"
    return ""


# -- MATLAB -----------------------------------------------------------------------------------
_PICK = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*\[\s*(?:(:)\s*,\s*(\d+)|(\d+)\s*,\s*(:))\s*\]\s*$")


class MatSource:
    """A MATLAB file, v5 (scipy.io.loadmat) or v7.3 (HDF5, read with h5py).

    A name is a variable (``"t"``), a struct field (``"log.t"``) or a column or
    row of a matrix (``"data[:, 0]"``, ``"data[2, :]"``, 0-based).  v7.3 files
    store arrays column-major: h5py's arrays are transposed back to MATLAB's
    shape.
    """

    kind = "mat"

    def __init__(self, path: Path) -> None:
        import scipy.io

        self.path = path
        try:
            major, _minor = scipy.io.matlab.matfile_version(str(path))
        except Exception as err:  # noqa: BLE001 - any unreadable file is one error line
            raise SourceError(f"{path.name} is not a MATLAB file ({err})") from None
        self.version = "7.3" if major == 2 else "5" if major == 1 else "4"
        self._h5: Any = None
        self._vars: dict[str, Any] = {}
        if major == 2:
            import h5py

            try:
                self._h5 = h5py.File(path, "r")
            except OSError as err:
                raise SourceError(f"cannot read {path.name} as MATLAB v7.3 (HDF5): {err}") from None
        else:
            try:
                self._vars = scipy.io.loadmat(str(path), simplify_cells=True)
            except Exception as err:  # noqa: BLE001 - scipy raises several types for bad files
                raise SourceError(f"cannot read {path.name}: {err}") from None

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def _variable(self, name: str) -> NDArray:
        parts = name.split(".")
        if self._h5 is not None:
            import h5py

            node: Any = self._h5
            for p in parts:
                if not hasattr(node, "keys") or p not in node:
                    raise SourceError(f"variable {name!r} not in {self.path.name}")
                # as for logs: data from outside the file is refused, never followed
                link = node.get(p, getlink=True)
                if not isinstance(link, (h5py.HardLink, h5py.SoftLink)):
                    raise SourceError(f"variable {name!r} in {self.path.name} is an external link: "
                                      "the recording must hold its data itself")
                node = node[p]
            if isinstance(node, h5py.Dataset) and (
                node.is_virtual or node.id.get_create_plist().get_external_count() > 0
            ):
                raise SourceError(f"variable {name!r} in {self.path.name} stores its values outside the "
                                  "file (virtual or external storage): the recording must hold its data "
                                  "itself")
            mclass = node.attrs.get("MATLAB_class", b"") if hasattr(node, "attrs") else b""
            mclass = mclass.decode() if isinstance(mclass, bytes) else str(mclass)
            # a char array is stored as uint16: numeric to HDF5, text to MATLAB
            if not hasattr(node, "dtype") or node.dtype.kind not in "fiub" or mclass in ("char", "cell"):
                raise SourceError(f"variable {name!r} in {self.path.name} is not a numeric array")
            # MATLAB writes column-major: HDF5 shape (k, N) is MATLAB's N x k
            return np.asarray(node[()], dtype=np.float64).T
        value: Any = self._vars
        for p in parts:
            if not isinstance(value, dict) or p not in value or p.startswith("__"):
                raise SourceError(f"variable {name!r} not in {self.path.name}")
            value = value[p]
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiub":
            raise SourceError(f"variable {name!r} in {self.path.name} is not a numeric array")
        return arr.astype(np.float64)

    def array(self, spec: str) -> NDArray:
        """The variable or pick ``spec`` as float64: vectors 1-D, matrices 2-D."""
        m = _PICK.match(spec)
        name = m.group(1) if m else spec.strip()
        arr = self._variable(name)
        if m:
            if arr.ndim != 2:
                raise SourceError(f"{spec!r}: variable {name!r} is not a matrix (shape {arr.shape})")
            idx = int(m.group(3) if m.group(2) else m.group(4))
            axis = 1 if m.group(2) else 0
            if idx >= arr.shape[axis]:
                raise SourceError(f"{spec!r}: index {idx} out of range for shape {arr.shape}")
            return arr[:, idx] if axis == 1 else arr[idx, :]
        if arr.ndim == 2 and 1 in arr.shape:
            return arr.reshape(-1)
        if arr.ndim == 0:
            return arr.reshape(1)
        return arr

    def column(self, spec: str) -> NDArray:
        """A vector (a column or row vector, or a pick); a matrix is an error."""
        arr = self.array(spec)
        if arr.ndim != 1:
            raise SourceError(
                f"variable {spec!r} in {self.path.name} is a {arr.shape[0]} x {arr.shape[1]} matrix: "
                f"pick a column, e.g. \"{spec}[:, 0]\""
            )
        return arr


# -- ROS bags ---------------------------------------------------------------------------------
@dataclass
class _Topic:
    msgtype: str
    record_ns: NDArray  # int64: when the bag recorded each message
    stamp_ns: NDArray | None  # int64 header stamps, None for messages without a header
    messages: list[Any]

    @property
    def time_ns(self) -> NDArray:
        """The topic's clock: header stamps, or the record times when there is no header."""
        return self.record_ns if self.stamp_ns is None else self.stamp_ns


@dataclass(frozen=True)
class TopicChannel:
    """One channel read from a bag: values and their (integer nanosecond) times."""

    topic: str
    time_ns: NDArray
    values: NDArray  # (n,) or (n, k)


_WRENCH_TYPES = ("geometry_msgs/msg/WrenchStamped", "geometry_msgs/msg/Wrench")
_WRENCH_FIELDS = ("force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z")


class BagSource:
    """A ROS 1 bag or a ROS 2 bag (folder, .db3 or .mcap), read with ``rosbags``.

    Channel specs: ``"TOPIC"`` (the ``data`` field of e.g. ``std_msgs/Float64``,
    or the six components of a ``geometry_msgs/WrenchStamped``) or
    ``"TOPIC:FIELD"`` with a dotted field path (``"/us:point.y"``).
    """

    kind = "bag"

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        try:
            # messages whose bag embeds no definitions: the standard ROS 2 types
            self._reader: Any = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as err:  # noqa: BLE001 - rosbags raises its own types and OSError
            raise SourceError(f"cannot read the bag {path.name}: {err}") from None
        self._topics: dict[str, _Topic] = {}

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def topic(self, name: str) -> _Topic:
        if name in self._topics:
            return self._topics[name]
        conns = [c for c in self._reader.connections if c.topic == name]
        if not conns:
            have = sorted({c.topic for c in self._reader.connections})
            raise SourceError(f"topic {name!r} not in the bag {self.path.name} (topics: {', '.join(have)})")
        types = {c.msgtype for c in conns}
        if len(types) > 1:
            raise SourceError(f"topic {name!r} has several message types: {', '.join(sorted(types))}")
        record: list[int] = []
        msgs: list[Any] = []
        for conn, timestamp, raw in self._reader.messages(connections=conns):
            record.append(timestamp)
            msgs.append(self._reader.deserialize(raw, conn.msgtype))
        if not msgs:
            raise SourceError(f"topic {name!r} in {self.path.name} has no messages")
        stamps = None
        header = getattr(msgs[0], "header", None)
        if header is not None and hasattr(header, "stamp"):
            stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs],
                              dtype=np.int64)
        record_ns = np.asarray(record, dtype=np.int64)
        if stamps is not None:
            # the bag is in record (arrival) order; a topic's samples go in stamp order
            order = np.argsort(stamps, kind="stable")
            if np.any(order != np.arange(order.size)):
                stamps, record_ns = stamps[order], record_ns[order]
                msgs = [msgs[i] for i in order]
        top = _Topic(types.pop(), record_ns, stamps, msgs)
        self._topics[name] = top
        return top

    @staticmethod
    def split(spec: str) -> tuple[str, str | None]:
        """``"TOPIC:FIELD"`` -> (topic, field); ``"TOPIC"`` -> (topic, None)."""
        topic, sep, field = spec.partition(":")
        return topic.strip(), (field.strip() or None) if sep else None

    def channel(self, spec: str, *, wrench: bool = False) -> TopicChannel:
        """Values of ``spec``: (n,) floats, or (n, 6) for a wrench topic with ``wrench=True``."""
        topic, field = self.split(spec)
        top = self.topic(topic)
        if field is None:
            if wrench:
                if top.msgtype not in _WRENCH_TYPES:
                    raise SourceError(
                        f"topic {topic!r} is a {top.msgtype}, not a geometry_msgs/msg/WrenchStamped"
                    )
                inner = [getattr(m, "wrench", m) for m in top.messages]
                values = np.array([[_field(w, f, topic, top.msgtype) for f in _WRENCH_FIELDS] for w in inner])
                return TopicChannel(topic, top.time_ns, values)
            if not hasattr(top.messages[0], "data"):
                raise SourceError(
                    f"topic {topic!r} is a {top.msgtype} without a 'data' field: name one, "
                    f"e.g. \"{topic}:FIELD\""
                )
            field = "data"
        values = np.array([_field(m, field, topic, top.msgtype) for m in top.messages], dtype=np.float64)
        return TopicChannel(topic, top.time_ns, values)

    def record_times(self, spec: str) -> TopicChannel:
        """The record (arrival) times of ``spec``'s topic, as a channel in nanoseconds."""
        topic, _ = self.split(spec)
        top = self.topic(topic)
        return TopicChannel(topic, top.time_ns, top.record_ns)


def _field(msg: Any, path: str, topic: str, msgtype: str) -> float:
    value = msg
    for part in path.split("."):
        if not hasattr(value, part):
            raise SourceError(f"topic {topic!r} ({msgtype}) has no field {path!r}")
        value = getattr(value, part)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SourceError(f"field {path!r} of topic {topic!r} ({msgtype}) is not a number")
    return float(value)


def open_source(
    path: Path, delimiter: str | None = ",", *, label: str | None = None, decimal: str = ".",
    units_row: bool = False, columns: list[str] | None = None,
) -> CsvSource | MatSource | BagSource:
    """The reader for ``path`` by its suffix (a folder: a rosbag2 bag).

    CSV only: ``delimiter`` None is detected; ``label`` is the path as the mapping
    writes it; ``columns`` are parsed right away (others on first use).
    """
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    try:
        mode = path.stat().st_mode
    except OSError as err:
        raise SourceError(f"cannot read {label or path}: {err.strerror or err}") from None
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        # a FIFO would block the import for ever, a device would never end
        raise SourceError(f"{label or path}: not a regular file (a FIFO, device or socket)")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix in BAG_SUFFIXES:
        return BagSource(path)
    if suffix == ".csv":
        return CsvSource(path, delimiter, label=label, decimal=decimal, units_row=units_row, columns=columns)
    if suffix == ".mat":
        return MatSource(path)
    raise SourceError(f"{path.name}: unknown source kind {suffix!r} (expected .csv, .mat, .bag, .db3, .mcap "
                      "or a rosbag2 folder)")
