"""Readers of foreign recordings for ``needlefuse import``: CSV, MATLAB (v5, v7.3), ROS bags.

Each reader returns raw float64 arrays for the channel names a mapping file
gives; units, time origins and the log's validation are the mapping's job
(:mod:`._import_mapping`).  A problem raises :class:`SourceError` with the
problem only; the caller adds the mapping file, the trial and the key.
"""

from __future__ import annotations

import csv
import re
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
class CsvSource:
    """A CSV file with one header row; columns by name; an empty cell is NaN."""

    kind = "csv"

    def __init__(self, path: Path, delimiter: str = ",") -> None:
        self.path = path
        try:
            with open(path, newline="", encoding="utf-8-sig") as fh:
                rows = list(csv.reader(fh, delimiter=delimiter))
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise SourceError(f"cannot read {path.name}: {err}") from None
        # a trailing blank line (or several) is no sample
        while rows and not any(cell.strip() for cell in rows[-1]):
            rows.pop()
        if not rows:
            raise SourceError(f"{path.name} is empty (no header row)")
        self.header = [h.strip() for h in rows[0]]
        self.rows = rows[1:]
        for i, row in enumerate(self.rows):
            if len(row) != len(self.header):
                raise SourceError(
                    f"{path.name} line {i + 2}: {len(row)} cells, the header has {len(self.header)} "
                    "(ragged row)"
                )
        self._cache: dict[str, NDArray] = {}

    def column(self, name: str) -> NDArray:
        """Column ``name`` as float64 (``float()`` of each cell: 'nan' and '' are NaN)."""
        if name in self._cache:
            return self._cache[name]
        try:
            j = self.header.index(name)
        except ValueError:
            raise SourceError(
                f"column {name!r} not in {self.path.name} (columns: {', '.join(self.header)})"
            ) from None
        out = np.empty(len(self.rows))
        for i, row in enumerate(self.rows):
            cell = row[j].strip()
            if not cell:
                out[i] = np.nan
                continue
            try:
                out[i] = float(cell)
            except ValueError:
                raise SourceError(
                    f"column {name!r}, line {i + 2} of {self.path.name}: non-numeric cell {cell!r}"
                ) from None
        self._cache[name] = out
        return out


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
            node: Any = self._h5
            for p in parts:
                if not hasattr(node, "keys") or p not in node:
                    raise SourceError(f"variable {name!r} not in {self.path.name}")
                node = node[p]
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


def open_source(path: Path, delimiter: str = ",") -> CsvSource | MatSource | BagSource:
    """The reader for ``path`` by its suffix (a folder: a rosbag2 bag)."""
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix in BAG_SUFFIXES:
        return BagSource(path)
    if suffix == ".csv":
        return CsvSource(path, delimiter)
    if suffix == ".mat":
        return MatSource(path)
    raise SourceError(f"{path.name}: unknown source kind {suffix!r} (expected .csv, .mat, .bag, .db3, .mcap "
                      "or a rosbag2 folder)")
