"""Reading and writing needlefuse experiment logs (HDF5, format 1.x).

The format is defined by ``log-format-v1.md`` (described in ``docs/log-format.md``).
:func:`read_log` validates a file completely and returns typed, read-only
arrays; every problem is reported as a :class:`LogFormatError` whose message is
one line, ``"<file>: <object>: <problem>"``.  :func:`write_log` writes format
1.0, or 1.1 when the log holds any 1.1 object (roll, template, x data),
atomically (temporary file in the same directory, then ``os.replace``).
"""

from __future__ import annotations

import io
import math
import os
import re
import stat
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from needlefuse.model import Needle
from needlefuse.model._limits import DEPTH_TOLERANCE_M, ROLL_MAX_ABS_RAD, detection_problem

from ._atomic import atomic_output
from ._heapguard import PROBE_TIMEOUT_S, probe_metadata, suspicious_heaps
from ._types import (
    ExperimentLog,
    ForceTorqueStream,
    LogFormatError,
    Reference,
    ShapeReference,
    TipReference,
    Trial,
    UltrasoundStream,
)

__all__ = ["read_log", "write_log"]

FORMAT_NAME = "needlefuse-log"
FORMAT_VERSION = "1.0"
#: Written instead of FORMAT_VERSION when a log holds a format-1.1 object.
FORMAT_VERSION_1_1 = "1.1"

#: Absolute tolerance on ``0 <= depth_m <= L``: the one of every layer (model/_limits.py).
_DEPTH_TOL_M = DEPTH_TOLERANCE_M
#: Relative tolerance between ``flexural_rigidity_nm2`` and the tube geometry.
_RIGIDITY_RTOL = 0.01

_GEOMETRY_ATTRS = ("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m")

#: Physically sensible needle values (inclusive ranges, SI); see docs/log-format.md.
NEEDLE_RANGES: dict[str, tuple[float, float]] = {
    "length_m": (1e-3, 2.0),
    "clamp_offset_m": (0.0, 1.0),
    "flexural_rigidity_nm2": (1e-6, 10.0),
    "youngs_modulus_pa": (1e6, 1e13),
    "outer_diameter_m": (1e-5, 0.05),
    "inner_diameter_m": (0.0, 0.05),
}

#: The most rows a stream may declare (documented in docs/log-format.md).
MAX_FT_SAMPLES = 10**8
MAX_US_DETECTIONS = 10**7
MAX_TIP_SAMPLES = 10**8
MAX_SHAPE_SNAPSHOTS = 10**6
MAX_SHAPE_ELEMENTS = 10**8
#: Chunked datasets above this many elements must have every chunk stored.
_SPARSE_CHECK_ELEMENTS = 1 << 20
#: Format versions that a number may spell (a float cannot say 1.10 from 1.1).
_NUMERIC_VERSIONS = {1.0: "1.0", 1.1: "1.1"}

# ---------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------

#: Accepted spellings, after :func:`_norm_unit` (lower case, separators removed).
_UNIT_SPELLINGS: dict[str, frozenset[str]] = {
    "s": frozenset({"s", "sec", "secs", "second", "seconds", "si"}),
    "m": frozenset({"m", "meter", "meters", "metre", "metres", "si"}),
    "N": frozenset({"n", "newton", "newtons", "si"}),
    "N·m": frozenset(
        {"nm", "newtonmeter", "newtonmeters", "newtonmetre", "newtonmetres", "si"}
    ),
    "N·m²": frozenset(
        {
            "nm2", "nm^2", "nm²", "newtonmeter2", "newtonmetre2", "newtonmeter^2",
            "newtonmetre^2", "newtonmetersquared", "newtonmetresquared",
            "newtonmeterssquared", "newtonmetressquared", "si",
        }
    ),
    "Pa": frozenset(
        {"pa", "pascal", "pascals", "n/m2", "n/m^2", "n/m²", "nm-2", "nm^-2", "si"}
    ),
    "rad": frozenset({"rad", "rads", "radian", "radians", "si"}),
}

#: Name suffix -> SI unit, longest suffix first.
_SUFFIX_UNITS = (
    ("_rad", "rad"),
    ("_nm2", "N·m²"),
    ("_nm", "N·m"),
    ("_pa", "Pa"),
    ("_n", "N"),
    ("_s", "s"),
    ("_m", "m"),
)

_WRENCH_UNIT = "N, N·m"
_UNIT_SEPARATORS = re.compile(r"[\s·⋅∙•*.\-_]+")
_WRENCH_SPLIT = re.compile(r"[,;|]|\band\b")


def _norm_unit(text: str) -> str:
    return _UNIT_SEPARATORS.sub("", text.strip().lower())


def _expected_unit(name: str) -> str | None:
    """The SI unit that a dataset's name implies (``None``: no rule)."""
    if name == "wrench":
        return _WRENCH_UNIT
    if name == "template_force":
        return "N"
    lower = name.lower()
    for suffix, unit in _SUFFIX_UNITS:
        if lower.endswith(suffix):
            return unit
    return None


def _unit_matches(expected: str, text: str) -> bool:
    if expected != _WRENCH_UNIT:
        return _norm_unit(text) in _UNIT_SPELLINGS[expected]
    if _norm_unit(text) == "si":
        return True
    body = text.strip()
    if body[:1] in "[(" and body[-1:] in "])":
        body = body[1:-1]
    parts = [_norm_unit(p) for p in _WRENCH_SPLIT.split(body)]
    parts = [p for p in parts if p]
    force, moment = _UNIT_SPELLINGS["N"], _UNIT_SPELLINGS["N·m"]
    if len(parts) == 2:
        return parts[0] in force and parts[1] in moment
    if len(parts) == 6:
        return all(p in force for p in parts[:3]) and all(p in moment for p in parts[3:])
    return False


# ---------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------


def _join(parent: str, name: str) -> str:
    return f"/{name}" if parent in ("", "/") else f"{parent}/{name}"


def _one_line(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(str(exc).split())
    if not text:
        text = type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fmt(x: float) -> str:
    return f"{x:.9g}"


def _shape_str(shape: tuple[int, ...] | None) -> str:
    if shape is None:
        return "no data (empty dataspace)"
    if len(shape) == 1:
        return f"({shape[0]},)"
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _decode_str(value: Any) -> str | None:
    """An attribute value as ``str``, or ``None`` when it is not a string."""
    if isinstance(value, np.ndarray):
        if value.size != 1:
            return None
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            return bytes(value).decode("latin-1")
    if isinstance(value, (str, np.str_)):
        return str(value)
    return None


def _readonly(arr: NDArray) -> NDArray:
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    arr.flags.writeable = False
    return arr


# ---------------------------------------------------------------------------
# self-contained files (issue 20: data from outside the file)
# ---------------------------------------------------------------------------

_SELF_CONTAINED = "a log must be self-contained (copy the data into the file)"


def _not_self_contained_link(parent: h5py.Group, name: str) -> str:
    """The problem of a link that is neither hard nor soft (it is not followed)."""
    try:
        link = parent.get(name, getlink=True)
    except _TRANSLATED:  # a link class h5py cannot describe
        link = None
    if isinstance(link, h5py.ExternalLink):
        return f"an external link to {link.filename!r}:{link.path!r}; {_SELF_CONTAINED}"
    return f"a user-defined link (not followed); {_SELF_CONTAINED}"


def _outside_storage(item: h5py.Dataset) -> str | None:
    """Why a dataset's values live outside the file (virtual or external storage), or None."""
    if item.is_virtual:
        return f"a virtual dataset (its values come from other datasets or files); {_SELF_CONTAINED}"
    plist = item.id.get_create_plist()
    if plist.get_external_count() > 0:
        name = plist.get_external(0)[0]
        name = name.decode("utf-8", "replace") if isinstance(name, bytes) else str(name)
        return f"stores its values in an external file {name!r}; {_SELF_CONTAINED}"
    return None


def _scan_self_contained(h5: h5py.File) -> tuple[str, str] | None:
    """The first object anywhere in the file that reaches outside it: ``(path, problem)``.

    Visits every link without following soft or external ones (H5Lvisit
    recurses through hard links only, so link cycles end), and checks the
    storage of every dataset, also of objects the reader would ignore: the
    report's SHA-256 covers only this file.  Low-level h5py with the raw
    byte names (a name that is not UTF-8 must not break the walk); an object
    that cannot be opened is skipped here, the reader reports it if it needs it.
    """
    found: list[tuple[str, str]] = []
    links = h5.id.links

    def visit(name: bytes) -> int | None:
        # an exception must not escape into HDF5's iteration: nothing here raises
        try:
            path = "/" + name.decode("utf-8", "replace")
            kind = links.get_info(name).type
            if kind == h5py.h5l.TYPE_EXTERNAL:
                target, obj = links.get_val(name)
                found.append((path, f"an external link to {_text(target)!r}:{_text(obj)!r}; "
                                    f"{_SELF_CONTAINED}"))
                return 1
            if kind == h5py.h5l.TYPE_SOFT:
                return None
            if kind != h5py.h5l.TYPE_HARD:
                found.append((path, f"a user-defined link (not followed); {_SELF_CONTAINED}"))
                return 1
            oid = h5py.h5o.open(h5.id, name)
            if isinstance(oid, h5py.h5d.DatasetID):
                problem = _outside_storage(h5py.Dataset(oid))
                if problem:
                    found.append((path, problem))
                    return 1
        except Exception:  # noqa: BLE001 - a corrupt object: the reader reports it if needed
            return None
        return None

    try:
        links.visit(visit)
    except Exception:  # noqa: BLE001 - a corrupt link table: the reader reports what it needs
        pass
    return found[0] if found else None


def _text(value: object) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


# ---------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------


class _Reader:
    """Validates one open file; ``self.obj`` is the object being read (for
    translating unexpected h5py errors into a :class:`LogFormatError`)."""

    def __init__(self, file: str, h5: h5py.File, file_size: int) -> None:
        self.file = file
        self.h5 = h5
        self.file_size = file_size
        self.obj = "/"
        self.minor = 0  # the minor format version, once read

    def require_1_1(self, path: str, what: str = "") -> None:
        """Refuse a format-1.1 object in a file that says 1.0 (it would change the results)."""
        if self.minor < 1:
            raise self.fail(
                path,
                f"{what or 'a format 1.1 object'} in a format_version 1.0 file; "
                f"set format_version to \"1.1\" (or remove the object)",
            )

    def fail(self, obj: str, problem: str) -> LogFormatError:
        return LogFormatError(self.file, obj, problem)

    def lookup(self, parent: h5py.Group, name: str, path: str) -> Any:
        """The object linked as ``name``, or ``None`` if there is no such link.

        A hard link whose object cannot be opened is a corrupt file (not a
        missing object); a soft or external link that leads nowhere is missing.
        """
        self.obj = path
        key = name.encode("utf-8", "surrogateescape")
        if not parent.id.links.exists(key):
            return None
        kind = parent.id.links.get_info(key).type
        if kind not in (h5py.h5l.TYPE_HARD, h5py.h5l.TYPE_SOFT):
            raise self.fail(path, _not_self_contained_link(parent, name))
        hard = kind == h5py.h5l.TYPE_HARD
        try:
            return parent[name]
        except KeyError as exc:
            if not hard:
                return None
            raise self.fail(path, f"unreadable object (corrupt header?): {_one_line(exc)}") from None

    # -- objects -----------------------------------------------------------

    def group(self, parent: h5py.Group, parent_path: str, name: str, *, required: bool = True):
        path = _join(parent_path, name)
        item = self.lookup(parent, name, path)
        if item is None:
            if required:
                raise self.fail(path, "missing required group")
            return None, path
        if not isinstance(item, h5py.Group):
            raise self.fail(path, "expected a group, found a dataset")
        return item, path

    def meta(
        self,
        parent: h5py.Group,
        parent_path: str,
        name: str,
        ndim: int,
        *,
        max_rows: int,
        columns: int | None = None,
        required: bool = True,
        expected: str | None = None,
    ) -> tuple[h5py.Dataset | None, str]:
        """A numeric dataset, its shape, dtype, unit and storage checked from
        the metadata alone (nothing of its data is read)."""
        path = _join(parent_path, name)
        item = self.lookup(parent, name, path)
        if item is None:
            if required:
                raise self.fail(path, "missing required dataset")
            return None, path
        if not isinstance(item, h5py.Dataset):
            raise self.fail(path, "expected a dataset, found a group")
        if expected is None:
            expected = "(N,)" if ndim == 1 else f"(N, {columns if columns else 'P'})"
        if item.shape is None or len(item.shape) != ndim or (
            columns is not None and item.shape[1] != columns
        ):
            raise self.fail(path, f"expected shape {expected}, got {_shape_str(item.shape)}")
        if item.dtype.kind not in "iuf":
            raise self.fail(path, f"not numeric (dtype {item.dtype})")
        outside = _outside_storage(item)
        if outside:
            raise self.fail(path, outside)
        if item.shape[0] > max_rows:
            raise self.fail(
                path, f"declares {item.shape[0]} rows, more than the limit of {max_rows:.0e}"
            )
        self.check_unit(item, path, name)
        return item, path

    def check_storage(self, item: h5py.Dataset, path: str) -> None:
        """Refuse declared data that the file cannot hold (before allocating it)."""
        size = int(item.size)
        if size == 0:
            return
        plist = item.id.get_create_plist()
        layout = plist.get_layout()
        if layout == h5py.h5d.CONTIGUOUS and plist.get_external_count() == 0:
            offset = item.id.get_offset()
            nbytes = size * item.dtype.itemsize
            if offset is None and size > _SPARSE_CHECK_ELEMENTS:
                raise self.fail(
                    path,
                    f"declares shape {_shape_str(item.shape)} but stores no data "
                    f"(unallocated dataset)",
                )
            if offset is not None and offset + nbytes > self.file_size:
                raise self.fail(
                    path,
                    f"declares {nbytes} bytes of data at byte {offset}, beyond the end of the "
                    f"file ({self.file_size} bytes; truncated or corrupt?)",
                )
        elif layout == h5py.h5d.CHUNKED and size > _SPARSE_CHECK_ELEMENTS and item.chunks:
            expected = 1
            for n, c in zip(item.shape, item.chunks):
                expected *= -(-n // c)
            stored = item.id.get_num_chunks()
            if stored < expected:
                raise self.fail(
                    path,
                    f"declares shape {_shape_str(item.shape)} but stores only {stored} of "
                    f"{expected} chunks (sparse or incomplete dataset)",
                )

    def data(self, item: h5py.Dataset, path: str) -> NDArray:
        """The data of a dataset checked by :meth:`meta`, as float64."""
        self.obj = path
        self.check_storage(item, path)
        return np.asarray(item[()], dtype=np.float64)

    def check_unit(self, item: h5py.Dataset, path: str, name: str) -> None:
        if "unit" not in item.attrs:
            return
        expected = _expected_unit(name)
        if expected is None:
            return
        text = _decode_str(item.attrs["unit"])
        if text is None:
            raise self.fail(path, "attribute 'unit' is not a string")
        if not _unit_matches(expected, text):
            raise self.fail(path, f"unit {text.strip()!r} is not {expected!r}")

    # -- attributes --------------------------------------------------------

    def str_attr(self, obj: h5py.HLObject, path: str, name: str, *, required: bool = True) -> str | None:
        self.obj = path
        if name not in obj.attrs:
            if required:
                raise self.fail(path, f"missing attribute {name!r}")
            return None
        text = _decode_str(obj.attrs[name])
        if text is None:
            raise self.fail(path, f"attribute {name!r} is not a string")
        return text

    def num_attr(self, obj: h5py.HLObject, path: str, name: str, *, required: bool = True) -> float | None:
        self.obj = path
        if name not in obj.attrs:
            if required:
                raise self.fail(path, f"missing attribute {name!r}")
            return None
        raw = obj.attrs[name]
        arr = np.asarray(raw)
        if arr.size != 1 or arr.dtype.kind not in "iuf":
            raise self.fail(path, f"attribute {name!r} is not a real scalar")
        value = float(arr.reshape(()))
        if not math.isfinite(value):
            raise self.fail(path, f"attribute {name!r} is not finite")
        return value

    # -- value checks ------------------------------------------------------

    def finite(self, a: NDArray, path: str, *, allow_nan: bool = False) -> None:
        bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            where = f"index {idx[0]}" if len(idx) == 1 else f"index {idx}"
            raise self.fail(path, f"non-finite value {_fmt(a[idx])} at {where}")

    def increasing(self, t: NDArray, path: str) -> None:
        if t.size > 1:
            bad = np.flatnonzero(np.diff(t) <= 0)
            if bad.size:
                i = int(bad[0]) + 1
                raise self.fail(
                    path,
                    f"not strictly increasing (index {i}: {_fmt(t[i])} after {_fmt(t[i - 1])})",
                )

    def time(self, item: h5py.Dataset, tpath: str) -> NDArray:
        t = self.data(item, tpath)
        self.finite(t, tpath)
        self.increasing(t, tpath)
        return t

    def same_length(self, a: NDArray | h5py.Dataset, path: str, n: int, ref: str = "time_s") -> None:
        if a.shape[0] != n:
            raise self.fail(path, f"length {a.shape[0]} disagrees with {ref} ({n})")

    # -- sections ----------------------------------------------------------

    def read(self) -> ExperimentLog:
        root = self.h5
        fmt = self.str_attr(root, "/", "format")
        assert fmt is not None
        if fmt.strip() != FORMAT_NAME:
            raise self.fail("/", f"format is {fmt.strip()!r}, not {FORMAT_NAME!r}")
        version = self.version(root)
        m = re.fullmatch(r"v?[0-9]+(?:\.([0-9]+))?(?:\.[0-9]+)?", version)
        self.minor = int(m.group(1) or 0) if m else 0
        outside = _scan_self_contained(root)
        if outside:
            raise self.fail(*outside)
        needle, geometry = self.needle(root)
        trials = self.trials(root, needle)
        return ExperimentLog(
            needle=needle,
            trials=trials,
            format_version=version,
            path=self.file,
            needle_geometry=geometry,
        )

    def version(self, root: h5py.File) -> str:
        self.obj = "/"
        if "format_version" not in root.attrs:
            raise self.fail("/", "missing attribute 'format_version'")
        raw = root.attrs["format_version"]
        text = _decode_str(raw)
        if text is None:
            arr = np.asarray(raw)
            if arr.size != 1 or arr.dtype.kind not in "iuf":
                raise self.fail("/", "attribute 'format_version' is not a string")
            value = float(arr.reshape(()).item())
            # liberal on spelling (1, 1.0, 1.1 as numbers of any width: float32
            # 1.1 is 1.10000002), strict on meaning
            if math.isfinite(value):
                value = round(value, 6)
            if value not in _NUMERIC_VERSIONS:
                raise self.fail(
                    "/",
                    f"unsupported numeric format_version {_fmt(value)} "
                    f"(a number may only say 1, 1.0 or 1.1; write other versions as text \"1.x\")",
                )
            return _NUMERIC_VERSIONS[value]
        text = text.strip()
        # ASCII digits only: "١.٠" (Arabic-Indic) is no version, though str.isdigit says so
        m = re.fullmatch(r"v?([0-9]+)(?:\.([0-9]+))?(?:\.[0-9]+)?", text)
        if m is None:
            raise self.fail("/", f"malformed format_version {text!r} (write \"1.0\" or \"1.1\", ASCII)")
        if int(m.group(1)) != 1:
            raise self.fail("/", f"unsupported format_version {text!r} (major version must be 1)")
        return text

    def in_range(self, path: str, name: str, value: float, *, derived: bool = False) -> None:
        """Refuse a needle value outside :data:`NEEDLE_RANGES` (physically absurd)."""
        lo, hi = NEEDLE_RANGES[name]
        if not lo <= value <= hi:
            what = "the rigidity from the tube geometry" if derived else f"attribute {name!r}"
            raise self.fail(
                path,
                f"{what} = {_fmt(value)} is outside the physically sensible range "
                f"[{lo:g}, {hi:g}] ({name})",
            )

    def needle(self, root: h5py.File) -> tuple[Needle, dict[str, float] | None]:
        g, path = self.group(root, "/", "needle")
        length = self.num_attr(g, path, "length_m")
        assert length is not None
        if length <= 0:
            raise self.fail(path, f"attribute 'length_m' must be > 0, got {_fmt(length)}")
        self.in_range(path, "length_m", length)
        offset = self.num_attr(g, path, "clamp_offset_m")
        assert offset is not None
        if offset < 0:
            raise self.fail(path, f"attribute 'clamp_offset_m' must be >= 0, got {_fmt(offset)}")
        self.in_range(path, "clamp_offset_m", offset)

        rigidity = self.num_attr(g, path, "flexural_rigidity_nm2", required=False)
        if rigidity is not None and rigidity <= 0:
            raise self.fail(
                path, f"attribute 'flexural_rigidity_nm2' must be > 0, got {_fmt(rigidity)}"
            )
        if rigidity is not None:
            self.in_range(path, "flexural_rigidity_nm2", rigidity)
        present = [a for a in _GEOMETRY_ATTRS if a in g.attrs]
        geometry: dict[str, float] | None = None
        if rigidity is None and not present:
            raise self.fail(
                path,
                "missing rigidity: need attribute 'flexural_rigidity_nm2' or all of "
                "'youngs_modulus_pa', 'outer_diameter_m', 'inner_diameter_m'",
            )
        if rigidity is None or len(present) == len(_GEOMETRY_ATTRS):
            geometry = {}
            for name in _GEOMETRY_ATTRS:
                value = self.num_attr(g, path, name)  # raises if missing
                assert value is not None
                geometry[name] = value
            e, od, idm = (geometry[a] for a in _GEOMETRY_ATTRS)
            if e <= 0:
                raise self.fail(path, f"attribute 'youngs_modulus_pa' must be > 0, got {_fmt(e)}")
            if od <= 0:
                raise self.fail(path, f"attribute 'outer_diameter_m' must be > 0, got {_fmt(od)}")
            if idm < 0:
                raise self.fail(path, f"attribute 'inner_diameter_m' must be >= 0, got {_fmt(idm)}")
            if idm >= od:
                raise self.fail(
                    path,
                    f"attribute 'inner_diameter_m' ({_fmt(idm)}) must be smaller than "
                    f"'outer_diameter_m' ({_fmt(od)})",
                )
            for name in _GEOMETRY_ATTRS:
                self.in_range(path, name, geometry[name])
            from_geometry = Needle.tube_rigidity(od, idm, e)
            if rigidity is None:
                rigidity = from_geometry
            elif abs(from_geometry - rigidity) > _RIGIDITY_RTOL * rigidity:
                off = 100.0 * abs(from_geometry - rigidity) / rigidity
                raise self.fail(
                    path,
                    f"inconsistent rigidity: flexural_rigidity_nm2 = {_fmt(rigidity)} but "
                    f"the tube geometry gives {_fmt(from_geometry)} ({off:.3g} % off, limit 1 %)",
                )
        self.in_range(path, "flexural_rigidity_nm2", rigidity, derived=True)
        needle = Needle(length_m=length, clamp_offset_m=offset, flexural_rigidity_nm2=rigidity)
        return needle, geometry

    def trials(self, root: h5py.File, needle: Needle) -> dict[str, Trial]:
        g, path = self.group(root, "/", "trials")
        names = list(g.keys())
        if not names:
            raise self.fail(path, "no trials")
        for name in names:
            if isinstance(name, bytes):  # h5py gives the raw bytes of a name that is not UTF-8
                raise self.fail(path, f"trial name {name!r} is not valid UTF-8 text")
        return {name: self.trial(g, path, name, needle) for name in names}

    def trial(self, parent: h5py.Group, parent_path: str, name: str, needle: Needle) -> Trial:
        g, path = self.group(parent, parent_path, name)
        tissue = self.str_attr(g, path, "tissue")
        assert tissue is not None
        if not tissue.strip():
            raise self.fail(path, "attribute 'tissue' is empty")
        description = self.str_attr(g, path, "description", required=False) or ""
        gap = self.num_attr(g, path, "template_gap_m", required=False)  # finite, if present
        if gap is not None and gap < 0:
            raise self.fail(path, f"attribute 'template_gap_m' must be >= 0, got {_fmt(gap)}")
        if gap is not None:
            self.require_1_1(path, "attribute 'template_gap_m' (a template, format 1.1)")
        ft = self.ft(g, path, needle, has_template=gap is not None)
        us = self.us(g, path, needle, ft)
        reference = self.reference(g, path)
        return Trial(
            name=name, tissue=tissue, ft=ft, us=us, reference=reference, description=description,
            template_gap_m=gap,
        )

    def ft(
        self, trial: h5py.Group, trial_path: str, needle: Needle, *, has_template: bool = False
    ) -> ForceTorqueStream:
        g, path = self.group(trial, trial_path, "ft")
        cap = MAX_FT_SAMPLES
        t_item, tpath = self.meta(g, path, "time_s", 1, max_rows=cap)
        d_item, dpath = self.meta(g, path, "depth_m", 1, max_rows=cap)
        w_item, wpath = self.meta(g, path, "wrench", 2, columns=6, max_rows=cap)
        r_item, rpath = self.meta(g, path, "roll_rad", 1, max_rows=cap, required=False)
        f_item, fpath = self.meta(
            g, path, "template_force", 2, columns=2, max_rows=cap, required=False
        )
        assert t_item is not None and d_item is not None and w_item is not None
        for item, ipath in ((r_item, rpath), (f_item, fpath)):
            if item is not None:
                self.require_1_1(ipath)
        if f_item is not None and not has_template:
            raise self.fail(
                fpath, "present, but the trial has no 'template_gap_m' attribute (no template)"
            )
        n = t_item.shape[0]
        if n == 0:
            raise self.fail(tpath, "no samples (the ft stream needs at least one)")
        self.same_length(d_item, dpath, n)
        self.same_length(w_item, wpath, n)
        for item, ipath in ((r_item, rpath), (f_item, fpath)):
            if item is not None:
                self.same_length(item, ipath, n)
        t = self.data(t_item, tpath)
        depth = self.data(d_item, dpath)
        wrench = self.data(w_item, wpath)
        self.finite(t, tpath)
        self.increasing(t, tpath)
        self.finite(depth, dpath)
        length = needle.length_m
        outside = (depth < -_DEPTH_TOL_M) | (depth > length + _DEPTH_TOL_M)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise self.fail(
                dpath,
                f"value {_fmt(depth[i])} at index {i} is outside [0, L] = [0, {_fmt(length)}]",
            )
        finite_rows = np.isfinite(wrench).all(axis=1)
        dropped = np.isnan(wrench).all(axis=1)
        bad = np.flatnonzero(~(finite_rows | dropped))
        if bad.size:
            i = int(bad[0])
            if np.isfinite(wrench[i]).any():
                raise self.fail(wpath, f"row {i} is partly non-finite")
            raise self.fail(wpath, f"row {i} is non-finite but not all NaN")
        roll = None
        if r_item is not None:
            roll = self.data(r_item, rpath)
            self.finite(roll, rpath)
            big = np.abs(roll) > ROLL_MAX_ABS_RAD
            if big.any():
                i = int(np.flatnonzero(big)[0])
                raise self.fail(
                    rpath,
                    f"value {_fmt(roll[i])} at index {i} is beyond +-{ROLL_MAX_ABS_RAD:g} rad "
                    f"(ROLL_MAX_ABS_RAD): degrees read as radians, or a stamp?",
                )
            roll = _readonly(roll)
        template = None
        if f_item is not None:
            template = self.data(f_item, fpath)
            ok_rows = np.isfinite(template).all(axis=1) | np.isnan(template).all(axis=1)
            bad = np.flatnonzero(~ok_rows)
            if bad.size:
                raise self.fail(
                    fpath, f"row {int(bad[0])} is partly non-finite (a dropped sample is all NaN)"
                )
            template = _readonly(template)
        return ForceTorqueStream(
            time_s=_readonly(t), depth_m=_readonly(depth), wrench=_readonly(wrench),
            roll_rad=roll, template_force=template,
        )

    def us(self, trial: h5py.Group, trial_path: str, needle: Needle,
           ft: ForceTorqueStream) -> UltrasoundStream | None:
        g, path = self.group(trial, trial_path, "us", required=False)
        if g is None:
            return None
        cap = MAX_US_DETECTIONS
        t_item, tpath = self.meta(g, path, "time_s", 1, max_rows=cap)
        z_item, zpath = self.meta(g, path, "z_m", 1, max_rows=cap)
        d_item, dpath = self.meta(g, path, "deflection_m", 1, max_rows=cap)
        s_item, spath = self.meta(g, path, "sigma_m", 1, max_rows=cap, required=False)
        a_item, apath = self.meta(g, path, "available_time_s", 1, max_rows=cap, required=False)
        x_item, xpath = self.meta(g, path, "deflection_x_m", 1, max_rows=cap, required=False)
        assert t_item is not None and z_item is not None and d_item is not None
        if x_item is not None:
            self.require_1_1(xpath)
        k = t_item.shape[0]
        for item, ipath in (
            (z_item, zpath), (d_item, dpath), (s_item, spath), (a_item, apath), (x_item, xpath)
        ):
            if item is not None:
                self.same_length(item, ipath, k)
        t = self.time(t_item, tpath)
        z = self.data(z_item, zpath)
        d = self.data(d_item, dpath)
        self.finite(z, zpath)
        self.finite(d, dpath)
        sigma = None if s_item is None else self.data(s_item, spath)
        if sigma is not None:
            self.finite(sigma, spath)
            if (sigma <= 0).any():
                i = int(np.flatnonzero(sigma <= 0)[0])
                raise self.fail(spath, f"value {_fmt(sigma[i])} at index {i} is not > 0")
            sigma = _readonly(sigma)
        avail = None if a_item is None else self.data(a_item, apath)
        if avail is not None:
            self.finite(avail, apath)
        # before the order of the two clocks: a unit or clock mistake is the likelier cause
        self.detections(trial_path, needle, ft, t, z, sigma, avail)
        if avail is not None:
            early = avail < t
            if early.any():
                i = int(np.flatnonzero(early)[0])
                raise self.fail(
                    apath,
                    f"value {_fmt(avail[i])} at index {i} is before time_s ({_fmt(t[i])})",
                )
            avail = _readonly(avail)
        dx = None
        if x_item is not None:
            dx = self.data(x_item, xpath)
            self.finite(dx, xpath, allow_nan=True)  # NaN: only y detected
            dx = _readonly(dx)
        return UltrasoundStream(
            time_s=_readonly(t),
            z_m=_readonly(z),
            deflection_m=_readonly(d),
            sigma_m=sigma,
            available_time_s=avail,
            deflection_x_m=dx,
        )

    def detections(self, trial_path: str, needle: Needle, ft: ForceTorqueStream, t: NDArray,
                   z: NDArray, sigma: NDArray | None, avail: NDArray | None) -> None:
        """The rules of ``OnlineEstimator.add_us`` on every detection (model/_limits.py)."""
        span = (float(ft.time_s[0]), float(ft.time_s[-1]))
        found = detection_problem(needle.length_m, span, t, z, sigma_m=sigma, available_time_s=avail)
        if found is not None:
            field, _, message = found
            raise self.fail(f"{trial_path}/us/{field}", message)

    def reference(self, trial: h5py.Group, trial_path: str) -> Reference | None:
        g, path = self.group(trial, trial_path, "reference", required=False)
        if g is None:
            return None
        source = self.str_attr(g, path, "source", required=False)
        source = source.strip() if source is not None and source.strip() else "unknown"
        tip = None
        tg, tip_path = self.group(g, path, "tip", required=False)
        if tg is not None:
            cap = MAX_TIP_SAMPLES
            t_item, tpath = self.meta(tg, tip_path, "time_s", 1, max_rows=cap)
            d_item, dpath = self.meta(tg, tip_path, "deflection_m", 1, max_rows=cap)
            x_item, xpath = self.meta(tg, tip_path, "deflection_x_m", 1, max_rows=cap, required=False)
            assert t_item is not None and d_item is not None
            if x_item is not None:
                self.require_1_1(xpath)
            self.same_length(d_item, dpath, t_item.shape[0])
            if x_item is not None:
                self.same_length(x_item, xpath, t_item.shape[0])
            t = self.time(t_item, tpath)
            d = self.data(d_item, dpath)
            self.finite(d, dpath)
            dx = None
            if x_item is not None:
                dx = self.data(x_item, xpath)
                self.finite(dx, xpath)
                dx = _readonly(dx)
            tip = TipReference(time_s=_readonly(t), deflection_m=_readonly(d), deflection_x_m=dx)
        shape = None
        sg, shape_path = self.group(g, path, "shape", required=False)
        if sg is not None:
            cap = MAX_SHAPE_SNAPSHOTS
            t_item, tpath = self.meta(sg, shape_path, "time_s", 1, max_rows=cap)
            z_item, zpath = self.meta(sg, shape_path, "z_m", 2, expected="(S, P)", max_rows=cap)
            d_item, dpath = self.meta(
                sg, shape_path, "deflection_m", 2, expected="(S, P)", max_rows=cap
            )
            x_item, xpath = self.meta(
                sg, shape_path, "deflection_x_m", 2, expected="(S, P)", max_rows=cap,
                required=False,
            )
            assert t_item is not None and z_item is not None and d_item is not None
            if x_item is not None:
                self.require_1_1(xpath)
            self.same_length(z_item, zpath, t_item.shape[0])
            for item, ipath in ((d_item, dpath), (x_item, xpath)):
                if item is not None and item.shape != z_item.shape:
                    raise self.fail(
                        ipath,
                        f"shape {_shape_str(item.shape)} disagrees with z_m {_shape_str(z_item.shape)}",
                    )
            if z_item.size > MAX_SHAPE_ELEMENTS:
                raise self.fail(
                    zpath,
                    f"declares {z_item.size} values, more than the limit of {MAX_SHAPE_ELEMENTS:.0e}",
                )
            t = self.time(t_item, tpath)
            z = self.data(z_item, zpath)
            d = self.data(d_item, dpath)
            self.finite(z, zpath, allow_nan=True)
            self.finite(d, dpath, allow_nan=True)
            dx = None
            if x_item is not None:
                dx = self.data(x_item, xpath)
                self.finite(dx, xpath, allow_nan=True)
                dx = _readonly(dx)
            shape = ShapeReference(
                time_s=_readonly(t), z_m=_readonly(z), deflection_m=_readonly(d), deflection_x_m=dx
            )
        return Reference(source=source, tip=tip, shape=shape)


#: Errors from h5py / the OS / numpy conversions that mean "bad file".
_TRANSLATED = (
    OSError, KeyError, TypeError, ValueError, RuntimeError, IndexError, EOFError,
    OverflowError, AttributeError, UnicodeError,
)


def _open_readonly(path: str | os.PathLike) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        # HDF5 file locking can fail on read-only or network file systems.
        if "lock" not in str(exc).lower():
            raise
        return h5py.File(path, "r", locking=False)


def _open_problem(exc: BaseException) -> str:
    text = _one_line(exc)
    m = re.search(r"truncated file: eof = (\d+).*?stored_eof = (\d+)", text)
    if m:
        return f"truncated file ({m.group(1)} of {m.group(2)} bytes)"
    if "truncated" in text.lower():
        return "truncated file"
    return f"cannot open as HDF5 (corrupt?): {text}"


def read_log(path: str | os.PathLike) -> ExperimentLog:
    """Read and validate a needlefuse log file (format 1.x).

    The file is opened read-only and never modified.  Every rule of the
    format is checked; unknown extra groups, datasets and attributes are
    ignored (they may come from a later 1.x).

    Parameters
    ----------
    path : str or os.PathLike
        The HDF5 file.

    Returns
    -------
    ExperimentLog
        The needle and the trials in file order; every array is a read-only
        float64 array in SI units.  ``needle_geometry`` holds Young's modulus
        and the diameters when the file gives them.

    Raises
    ------
    LogFormatError
        If the file is missing, unreadable, not HDF5, truncated, or does not
        follow the format.  ``str(err)`` is one line,
        ``"<file>: <object>: <problem>"``.

    Examples
    --------
    >>> try:
    ...     read_log("no/such/file.h5")
    ... except LogFormatError as err:
    ...     print(err)
    no/such/file.h5: no such file
    """
    file = os.fspath(path)
    file = file.decode(errors="replace") if isinstance(file, bytes) else str(file)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise LogFormatError(file, "", "no such file") from None
    except OSError as exc:
        raise LogFormatError(file, "", f"cannot access: {_one_line(exc)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise LogFormatError(file, "", "is a directory")
    if st.st_size == 0:
        raise LogFormatError(file, "", "not an HDF5 file (empty)")
    try:
        if not h5py.is_hdf5(path):
            raise LogFormatError(file, "", "not an HDF5 file")
    except LogFormatError:
        raise
    except _TRANSLATED as exc:
        raise LogFormatError(file, "", f"cannot read: {_one_line(exc)}") from None

    # HDF5 can spin forever (holding the GIL) on a corrupt global heap: check
    # the heaps' structure first, and only if that is suspicious, let a child
    # interpreter try the metadata under a time limit (see _heapguard).
    try:
        suspicious = suspicious_heaps(path)
    except (OSError, ValueError) as exc:
        raise LogFormatError(file, "", f"cannot read: {_one_line(exc)}") from None
    if suspicious and not probe_metadata(path):
        raise LogFormatError(
            file, "",
            f"corrupt global heap collection at byte {suspicious[0]}: reading the file's "
            f"metadata does not terminate (stopped after {PROBE_TIMEOUT_S:g} s)",
        )

    try:
        h5 = _open_readonly(path)
    except _TRANSLATED as exc:
        raise LogFormatError(file, "", _open_problem(exc)) from None
    reader = _Reader(file, h5, int(st.st_size))
    try:
        with h5:
            return reader.read()
    except LogFormatError:
        raise
    except MemoryError:
        raise LogFormatError(file, reader.obj, "too large to read (out of memory)") from None
    except _TRANSLATED as exc:
        raise LogFormatError(
            file, reader.obj, f"unreadable (truncated or corrupt?): {_one_line(exc)}"
        ) from None


# ---------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------


def _write_array(group: h5py.Group, name: str, data: Any, unit: str) -> None:
    """One float64 dataset; gzip + shuffle + fletcher32 (a checksum: corrupt
    chunks are detected when read), contiguous when empty (no chunks)."""
    arr = np.ascontiguousarray(data, dtype=np.float64)
    if arr.size:
        ds = group.create_dataset(
            name, data=arr, chunks=True, compression="gzip", compression_opts=4,
            shuffle=True, fletcher32=True,
        )
    else:
        ds = group.create_dataset(name, data=arr)
    ds.attrs["unit"] = unit


def _is_1_1(log: ExperimentLog) -> bool:
    """Whether the log holds any object that only format 1.1 has."""
    return any(t.is_format_1_1 for t in log.trials.values())


def _write_contents(h5: h5py.File, log: ExperimentLog) -> None:
    h5.attrs["format"] = FORMAT_NAME
    # a log without 1.1 objects is written exactly as before (format 1.0)
    h5.attrs["format_version"] = FORMAT_VERSION_1_1 if _is_1_1(log) else FORMAT_VERSION
    needle = log.needle
    ng = h5.create_group("needle")
    ng.attrs["length_m"] = float(needle.length_m)
    ng.attrs["clamp_offset_m"] = float(needle.clamp_offset_m)
    ng.attrs["flexural_rigidity_nm2"] = float(needle.flexural_rigidity_nm2)
    if log.needle_geometry:
        for name in _GEOMETRY_ATTRS:
            if name in log.needle_geometry:
                ng.attrs[name] = float(log.needle_geometry[name])
    tg = h5.create_group("trials")
    for key, trial in log.trials.items():
        name = str(key)  # checked by write_log before anything is written
        g = tg.create_group(name)
        g.attrs["tissue"] = str(trial.tissue)
        g.attrs["description"] = str(trial.description or "")
        if trial.template_gap_m is not None:
            g.attrs["template_gap_m"] = float(trial.template_gap_m)
        ft = g.create_group("ft")
        _write_array(ft, "time_s", trial.ft.time_s, "s")
        _write_array(ft, "depth_m", trial.ft.depth_m, "m")
        _write_array(ft, "wrench", trial.ft.wrench, _WRENCH_UNIT)
        if trial.ft.roll_rad is not None:
            _write_array(ft, "roll_rad", trial.ft.roll_rad, "rad")
        if trial.ft.template_force is not None:
            _write_array(ft, "template_force", trial.ft.template_force, "N")
        if trial.us is not None:
            us = g.create_group("us")
            _write_array(us, "time_s", trial.us.time_s, "s")
            _write_array(us, "z_m", trial.us.z_m, "m")
            _write_array(us, "deflection_m", trial.us.deflection_m, "m")
            if trial.us.sigma_m is not None:
                _write_array(us, "sigma_m", trial.us.sigma_m, "m")
            if trial.us.available_time_s is not None:
                _write_array(us, "available_time_s", trial.us.available_time_s, "s")
            if trial.us.deflection_x_m is not None:
                _write_array(us, "deflection_x_m", trial.us.deflection_x_m, "m")
        ref = trial.reference
        if ref is not None:
            rg = g.create_group("reference")
            rg.attrs["source"] = str(ref.source)
            if ref.tip is not None:
                tip = rg.create_group("tip")
                _write_array(tip, "time_s", ref.tip.time_s, "s")
                _write_array(tip, "deflection_m", ref.tip.deflection_m, "m")
                if ref.tip.deflection_x_m is not None:
                    _write_array(tip, "deflection_x_m", ref.tip.deflection_x_m, "m")
            if ref.shape is not None:
                sh = rg.create_group("shape")
                _write_array(sh, "time_s", ref.shape.time_s, "s")
                _write_array(sh, "z_m", ref.shape.z_m, "m")
                _write_array(sh, "deflection_m", ref.shape.deflection_m, "m")
                if ref.shape.deflection_x_m is not None:
                    _write_array(sh, "deflection_x_m", ref.shape.deflection_x_m, "m")


def write_log(log: ExperimentLog, path: str | os.PathLike) -> None:
    """Write a log in format 1.0 (1.1 when it holds a 1.1 object), atomically.

    A log with any format-1.1 object (a roll angle, a template gap or force,
    x detections or x references) is written as ``format_version = "1.1"``;
    any other log gives exactly the 1.0 file of earlier versions.

    The file is written to a temporary file in the target's directory,
    validated with :func:`read_log`, and then moved onto ``path`` with
    ``os.replace``.  On any error the temporary file is removed and an existing
    ``path`` is left untouched.

    Parameters
    ----------
    log : ExperimentLog
        The log to write.  ``needle_geometry`` (Young's modulus and diameters)
        is written next to the flexural rigidity when present.
    path : str or os.PathLike
        Target file; its directory must exist.

    Raises
    ------
    FileNotFoundError
        If the target's directory does not exist.
    LogFormatError
        If the log's content would not be a valid file (e.g. time not strictly
        increasing, or a trial name that cannot be an HDF5 group name); the
        message names the target and the offending object.
    """
    target = os.fspath(path)
    target = target.decode() if isinstance(target, bytes) else str(target)
    if not isinstance(log, ExperimentLog):
        raise TypeError(f"expected an ExperimentLog, got {type(log).__name__}")
    directory = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{target}: directory {directory!r} does not exist")
    for key in log.trials:
        name = str(key)
        if not name or "/" in name or name in (".", ".."):
            # bad content of the log, like any other: a LogFormatError (a DataError),
            # raised before the temporary file exists
            raise LogFormatError(
                target, "/trials",
                f"not written: invalid trial name {name!r} (must be non-empty, without '/', not '.' or '..')",
            )
    # HDF5 builds the file in memory and plain file I/O writes the bytes: an
    # HDF5 write that fails on a full disk can crash the process at close
    # (segfault), while a failed os.write is an ordinary OSError.
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as h5:
        _write_contents(h5, log)
    with atomic_output(target, suffix=".h5.tmp") as tmp:
        with open(tmp, "wb") as fh:
            fh.write(buffer.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        try:
            read_log(tmp)
        except LogFormatError as err:
            raise LogFormatError(target, err.object, f"not written: {err.problem}") from None
