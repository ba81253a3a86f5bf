"""``needlefuse import``: a TOML mapping file -> a validated needlefuse log (format 1.x).

The mapping's schema (docs/import.md) is a contract: keys may be added, never
renamed.  Every problem raises :class:`ImportMappingError`, one line naming the
mapping file, the trial and the key (and the column, variable or topic).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlefuse.model import DataError, Needle, ParameterError

from ._import_sources import BagSource, CsvSource, MatSource, SourceError, TopicChannel, open_source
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

__all__ = [
    "IMPORT_UNITS", "ImportMappingError", "import_mapping", "import_to_file", "import_warnings",
    "read_mapping_needle",
]

MAPPING_FORMAT = "needlefuse-import"
MAPPING_VERSION = 1

#: Unit names per unit key and the divisor that takes them to SI (exact: a division by a
#: power of ten is correctly rounded, a multiplication by 1e-3 is not); degrees are
#: converted with numpy's deg2rad.
IMPORT_UNITS: dict[str, dict[str, int | str]] = {
    "time": {"s": 1, "ms": 10**3, "us": 10**6},
    "depth": {"m": 1, "mm": 10**3},
    "length": {"m": 1, "mm": 10**3},
    "force": {"N": 1, "mN": 10**3},
    "moment": {"N.m": 1, "N.mm": 10**3, "mN.m": 10**3},
    "roll": {"rad": 1, "deg": "deg"},
}


def _seconds_to_ns(t_s: float) -> int:
    """The integer nanoseconds nearest to ``t_s`` (exact arithmetic, no float rounding)."""
    from fractions import Fraction

    return round(Fraction(t_s) * 10**9)

_NEEDLE_KEYS = (
    "length_m", "clamp_offset_m", "flexural_rigidity_nm2", "youngs_modulus_pa",
    "outer_diameter_m", "inner_diameter_m",
)
_GEOMETRY = ("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m")

# per section: channel key -> (unit key, required); "source", "units", "delimiter" are common
_SECTIONS: dict[str, dict[str, tuple[str, bool]]] = {
    "ft": {
        "time": ("time", True), "depth": ("depth", True), "wrench": ("", True),
        "roll": ("roll", False), "template_force": ("force", False),
    },
    "us": {
        "time": ("time", True), "z": ("length", True), "deflection": ("length", True),
        "deflection_x": ("length", False), "sigma": ("length", False), "available_time": ("time", False),
    },
    "reference.tip": {
        "time": ("time", True), "deflection": ("length", True), "deflection_x": ("length", False),
    },
    "reference.shape": {
        "time": ("time", True), "z": ("length", True), "deflection": ("length", True),
        "deflection_x": ("length", False),
    },
}
_COMMON = ("source", "units", "delimiter", "decimal", "units_row")
_TRIAL_KEYS = ("name", "tissue", "description", "template_gap_m", "time_origin", "ft", "us", "reference")


class ImportMappingError(DataError):
    """A mapping file, or a recording it names, that cannot be imported (exit 3).

    ``str(err)`` is one line: ``"<mapping>: trial '<name>': <key>: <problem>"``.
    """


class _Ctx:
    def __init__(self, mapping: Path, trial: str | None = None) -> None:
        self.mapping = mapping
        self.trial = trial

    def fail(self, key: str, problem: str) -> ImportMappingError:
        where = [str(self.mapping)]
        if self.trial is not None:
            where.append(f"trial {self.trial!r}")
        if key:
            where.append(key)
        return ImportMappingError(": ".join([*where, problem]))


def _to_si(values: NDArray, unit_key: str, units: dict[str, str], ctx: _Ctx, section: str) -> NDArray:
    if not unit_key:
        return values
    name = units.get(unit_key)
    if name is None:
        return values
    divisor = IMPORT_UNITS[unit_key][name]
    if divisor == "deg":
        return np.deg2rad(values)
    assert isinstance(divisor, int)
    # exact decimal scaling: x / 1000 is the correctly rounded x * 10^-3 (1e-3 is not exact)
    return values / float(divisor) if divisor != 1 else values


def _check_units(units: Any, ctx: _Ctx, section: str) -> dict[str, str]:
    if units is None:
        return {}
    if not isinstance(units, dict):
        raise ctx.fail(f"{section}.units", "must be a table, e.g. { time = \"ms\", depth = \"mm\" }")
    for key, name in units.items():
        if key not in IMPORT_UNITS:
            raise ctx.fail(f"{section}.units.{key}",
                           f"unknown unit key {key!r} (expected one of {', '.join(IMPORT_UNITS)})")
        if not isinstance(name, str) or name not in IMPORT_UNITS[key]:
            raise ctx.fail(f"{section}.units.{key}",
                           f"unknown unit {name!r} (expected one of {', '.join(IMPORT_UNITS[key])})")
    return dict(units)


class _Section:
    """One stream section of a trial, its source opened."""

    def __init__(self, table: Any, section: str, ctx: _Ctx, base: Path, sources: dict) -> None:
        self.name = section
        self.ctx = ctx
        if not isinstance(table, dict):
            raise ctx.fail(section, "must be a table")
        allowed = _SECTIONS[section]
        for key in table:
            if key not in allowed and key not in _COMMON:
                expected = ", ".join([*_COMMON, *allowed])
                raise ctx.fail(f"{section}.{key}", f"unknown key (expected {expected})")
        for key, (_, required) in allowed.items():
            if required and key not in table:
                raise ctx.fail(f"{section}.{key}", "missing (required)")
        src = table.get("source")
        if not isinstance(src, str) or not src:
            raise ctx.fail(f"{section}.source", "missing: the recording's path, relative to the mapping file")
        delimiter = table.get("delimiter")  # None: detected from the header (CSV)
        if delimiter is not None and (not isinstance(delimiter, str) or len(delimiter) != 1
                                      or delimiter in "\r\n\"" or delimiter in "0123456789.+-eE"):
            raise ctx.fail(f"{section}.delimiter",
                           f"must be one character (not a digit, '.', a quote or a line break), "
                           f"got {_short_repr(delimiter)}")
        decimal = table.get("decimal", ".")
        if decimal not in (".", ","):
            raise ctx.fail(f"{section}.decimal", f"must be \".\" or \",\", got {_short_repr(decimal)}")
        if decimal == "," and delimiter == ",":
            raise ctx.fail(f"{section}.decimal",
                           "decimal = \",\" needs another delimiter: set delimiter = \";\" (or \"\\t\")")
        units_row = table.get("units_row", False)
        if not isinstance(units_row, bool):
            raise ctx.fail(f"{section}.units_row", f"must be true or false, got {_short_repr(units_row)}")
        self.table = table
        self.units = _check_units(table.get("units"), ctx, section)
        path = (base / src) if not os.path.isabs(src) else Path(src)
        key = (str(path), delimiter, decimal, units_row)
        # the columns this section names: a CSV parses them all in one pass
        names: list[str] = []
        for k in allowed:
            spec = table.get(k)
            names.extend([spec] if isinstance(spec, str) else
                         [x for x in spec if isinstance(x, str)] if isinstance(spec, list) else [])
        try:
            if key not in sources:
                # errors name the recording by its path as the mapping writes it
                sources[key] = open_source(path, delimiter, label=src, decimal=decimal, units_row=units_row,
                                           columns=names)
        except SourceError as err:
            raise ctx.fail(f"{section}.source", str(err)) from None
        self.src = sources[key]
        self.is_bag = isinstance(self.src, BagSource)
        if isinstance(self.src, CsvSource):
            self.src.want(names)  # a CSV another section opened: parsed together on first use

    def spec(self, key: str) -> Any:
        return self.table.get(key)

    def _names(self, key: str, width: int | None) -> list[str] | str:
        spec = self.table[key]
        label = f"{self.name}.{key}"
        if isinstance(spec, str) and spec:
            return spec
        if isinstance(spec, list) and spec and all(isinstance(s, str) and s for s in spec):
            if width is not None and len(spec) != width:
                raise self.ctx.fail(label, f"needs {width} names, got {len(spec)}")
            return spec
        raise self.ctx.fail(label, f"must be a name or a list of names, got {_short_repr(spec)}")

    def read(self, key: str, *, width: int | None = None, matrix: bool = False) -> Any:
        """The raw channel ``key``: (n,) or (n, k) float64, or a TopicChannel for a bag."""
        names = self._names(key, width)
        label = f"{self.name}.{key}"
        try:
            if isinstance(self.src, BagSource):
                if isinstance(names, str):
                    if width is not None and width != 6:
                        raise SourceError(f"needs {width} fields of one topic, e.g. "
                                          f"[\"{names}:x\", \"{names}:y\"], got {names!r}")
                    return self.src.channel(names, wrench=width == 6)
                chans = [self.src.channel(n) for n in names]
                topics = {c.topic for c in chans}
                if len(topics) > 1:
                    several = ", ".join(sorted(topics))
                    raise SourceError(f"the components come from several topics ({several})")
                stacked = np.column_stack([c.values for c in chans])
                return TopicChannel(chans[0].topic, chans[0].time_ns, stacked)
            if isinstance(names, str):
                if width is not None and width > 1:
                    if isinstance(self.src, MatSource):
                        arr = self.src.array(names)
                        if arr.ndim == 2 and arr.shape[1] == width:
                            return arr
                    raise SourceError(f"needs {width} columns (a list of {width} names), got {names!r}")
                if matrix and isinstance(self.src, MatSource):
                    arr = self.src.array(names)
                    return arr if arr.ndim == 2 else arr.reshape(-1, 1)
                col = self.src.column(names)
                return col.reshape(-1, 1) if matrix else col
            cols = [self.src.column(n) for n in names]
        except SourceError as err:
            raise self.ctx.fail(label, str(err)) from None
        lengths = {c.shape[0] for c in cols}
        if len(lengths) > 1:
            raise self.ctx.fail(label, f"ragged lengths {sorted(lengths)} among {names}")
        return np.column_stack(cols)


def _require_finite_origin(value: Any, ctx: _Ctx) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ctx.fail("time_origin",
                       f"must be \"ft\", \"none\" or a number of seconds, got {_short_repr(value)}")
    return float(value)


class _Trial:
    """Builds one trial: reads every section, converts units, aligns bag channels."""

    def __init__(self, table: dict, ctx: _Ctx, base: Path, sources: dict) -> None:
        self.ctx = ctx
        self.table = table
        self.base = base
        self.sources = sources
        self.origin_ns: int | None = None
        self.origin_s = 0.0

    def section(self, table: Any, name: str) -> _Section:
        return _Section(table, name, self.ctx, self.base, self.sources)

    # -- times ---------------------------------------------------------------------------
    def times(self, sec: _Section, key: str = "time") -> tuple[NDArray, NDArray | None]:
        """Times of ``sec`` in s (origin subtracted) and, for a bag, the raw nanoseconds."""
        if sec.is_bag:
            spec = sec.spec(key)
            if not isinstance(spec, str):
                raise self.ctx.fail(f"{sec.name}.{key}", "for a bag: a topic name (its header stamps)")
            try:
                top = sec.src.topic(BagSource.split(spec)[0])
            except SourceError as err:
                raise self.ctx.fail(f"{sec.name}.{key}", str(err)) from None
            ns = top.time_ns
            return self.ns_to_s(ns), ns
        t = _to_si(sec.read(key), "time", sec.units, self.ctx, sec.name)
        return t - self.origin_s if self.origin_s else t, None

    def ns_to_s(self, ns: NDArray) -> NDArray:
        # integers first: epoch nanoseconds (~1.7e18) do not fit a float64 exactly
        origin = self.origin_ns if self.origin_ns is not None else 0
        return (ns - np.int64(origin)).astype(np.float64) / 1e9

    def values(self, sec: _Section, key: str, unit_key: str, at_ns: NDArray | None, n: int,
               *, width: int | None = None, matrix: bool = False) -> NDArray:
        """Channel ``key`` of ``sec`` in SI, one row per time sample (bag channels aligned)."""
        raw = sec.read(key, width=width, matrix=matrix)
        label = f"{sec.name}.{key}"
        if isinstance(raw, TopicChannel):
            assert at_ns is not None
            if raw.time_ns.shape == at_ns.shape and np.array_equal(raw.time_ns, at_ns):
                vals = raw.values
            else:
                vals = self.interpolate(raw, at_ns, label)
        else:
            vals = raw
            if vals.shape[0] != n:
                time_spec = sec.spec("time")
                raise self.ctx.fail(label, f"{vals.shape[0]} samples, but time ({time_spec!r}) has {n} "
                                           "(ragged lengths)")
        if width == 6:
            out = vals.copy()
            out[:, :3] = _to_si(vals[:, :3], "force", sec.units, self.ctx, sec.name)
            out[:, 3:] = _to_si(vals[:, 3:], "moment", sec.units, self.ctx, sec.name)
            return out
        return _to_si(vals, unit_key, sec.units, self.ctx, sec.name)

    def interpolate(self, ch: TopicChannel, at_ns: NDArray, label: str) -> NDArray:
        """``ch`` linearly interpolated at ``at_ns``; outside its time range is an error."""
        order = np.argsort(ch.time_ns, kind="stable")
        t = ch.time_ns[order]
        if np.any(np.diff(t) <= 0):
            raise self.ctx.fail(label, f"topic {ch.topic!r}: times not strictly increasing")
        if at_ns[0] < t[0] or at_ns[-1] > t[-1] or at_ns.min() < t[0] or at_ns.max() > t[-1]:
            raise self.ctx.fail(
                label,
                f"topic {ch.topic!r} covers [{self.ns_to_s(t[:1])[0]:.9g}, {self.ns_to_s(t[-1:])[0]:.9g}] s, "
                f"needed at [{self.ns_to_s(at_ns[:1])[0]:.9g}, {self.ns_to_s(at_ns[-1:])[0]:.9g}] s "
                "(samples outside its range are not extrapolated)",
            )
        # relative integer times are exact in float64
        x = (at_ns - t[0]).astype(np.float64)
        xp = (t - t[0]).astype(np.float64)
        v = ch.values[order]
        if v.ndim == 1:
            return np.interp(x, xp, v)
        return np.column_stack([np.interp(x, xp, v[:, j]) for j in range(v.shape[1])])

    # -- the trial -----------------------------------------------------------------------
    def build(self) -> tuple[Trial, dict[str, Any]]:
        table, ctx = self.table, self.ctx
        for key in table:
            if key not in _TRIAL_KEYS:
                raise ctx.fail(key, f"unknown key (expected {', '.join(_TRIAL_KEYS)})")
        tissue = table.get("tissue")
        if not isinstance(tissue, str) or not tissue:
            raise ctx.fail("tissue", "missing (required): the tissue label")
        description = table.get("description", "")
        if not isinstance(description, str):
            raise ctx.fail("description", "must be a string")
        if "ft" not in table:
            raise ctx.fail("ft", "missing (required): the force/torque stream")
        extra: dict[str, Any] = {}
        gap = table.get("template_gap_m")
        if gap is not None:
            if (isinstance(gap, bool) or not isinstance(gap, (int, float))
                    or not math.isfinite(gap) or gap < 0):
                raise ctx.fail("template_gap_m", f"must be a finite number >= 0, got {_short_repr(gap)}")
            extra["template_gap_m"] = float(gap)

        ft = self.section(table["ft"], "ft")
        origin = table.get("time_origin", "ft" if ft.is_bag else "none")
        # the trial-wide origin, subtracted from every stream alike: in integer nanoseconds
        # from bags (epoch stamps), in seconds from CSV and MAT files
        if origin == "ft":
            if ft.is_bag:
                _, ns = self.times(ft)
                assert ns is not None
                self.origin_ns = int(ns[0])
                self.origin_s = self.origin_ns / 1e9
            else:
                first = ft.read("time")[:1]
                if first.size == 0:
                    raise ctx.fail("ft.time", "no samples")
                self.origin_s = float(_to_si(first, "time", ft.units, ctx, "ft")[0])
                self.origin_ns = _seconds_to_ns(self.origin_s)
        elif origin != "none":
            self.origin_s = _require_finite_origin(origin, ctx)
            self.origin_ns = _seconds_to_ns(self.origin_s)
        t, ns = self.times(ft)
        n = t.shape[0]
        depth = self.values(ft, "depth", "depth", ns, n)
        wrench = self.values(ft, "wrench", "", ns, n, width=6)
        ft_kw: dict[str, Any] = {}
        if "roll" in ft.table:
            ft_kw["roll_rad"] = self.values(ft, "roll", "roll", ns, n)
        if "template_force" in ft.table:
            ft_kw["template_force"] = self.values(ft, "template_force", "force", ns, n, width=2)
        ft_stream = _make(ForceTorqueStream, ctx, "ft", time_s=t, depth_m=depth, wrench=wrench, **ft_kw)

        us_stream = None
        if "us" in table:
            us = self.section(table["us"], "us")
            t, ns = self.times(us)
            n = t.shape[0]
            kw: dict[str, Any] = {
                "time_s": t,
                "z_m": self.values(us, "z", "length", ns, n),
                "deflection_m": self.values(us, "deflection", "length", ns, n),
            }
            if "sigma" in us.table:
                kw["sigma_m"] = self.values(us, "sigma", "length", ns, n)
            if "available_time" in us.table:
                kw["available_time_s"] = self.available(us, ns, n)
            if "deflection_x" in us.table:
                kw["deflection_x_m"] = self.values(us, "deflection_x", "length", ns, n)
            us_stream = _make(UltrasoundStream, ctx, "us", **kw)

        reference = None
        if "reference" in table:
            reference = self.reference(table["reference"])
        trial = _make(Trial, ctx, "", name=str(table["name"]), tissue=tissue, ft=ft_stream, us=us_stream,
                      reference=reference, description=description, **extra)
        return trial, extra

    def available(self, us: _Section, ns: NDArray | None, n: int) -> NDArray:
        if not us.is_bag:
            return self.times(us, "available_time")[0]
        # a bag: the record (arrival) times of the detections' own topic
        spec = us.spec("available_time")
        if not isinstance(spec, str) or BagSource.split(spec)[0] != BagSource.split(us.spec("time"))[0]:
            raise self.ctx.fail("us.available_time", "for a bag: the detections' topic (its record times), "
                                                     f"the same topic as us.time, got {spec!r}")
        rec = us.src.record_times(spec).values
        return self.ns_to_s(rec)

    def reference(self, table: Any) -> Reference:
        ctx = self.ctx
        if not isinstance(table, dict):
            raise ctx.fail("reference", "must be a table")
        for key in table:
            if key not in ("tip", "shape", "label"):
                raise ctx.fail(f"reference.{key}", "unknown key (expected tip, shape, label)")
        label = table.get("label", "imported")
        if not isinstance(label, str):
            raise ctx.fail("reference.label", "must be a string")
        tip = shape = None
        if "tip" in table:
            sec = self.section(table["tip"], "reference.tip")
            t, ns = self.times(sec)
            n = t.shape[0]
            kw: dict[str, Any] = {
                "time_s": t, "deflection_m": self.values(sec, "deflection", "length", ns, n),
            }
            if "deflection_x" in sec.table:
                kw["deflection_x_m"] = self.values(sec, "deflection_x", "length", ns, n)
            tip = _make(TipReference, ctx, "reference.tip", **kw)
        if "shape" in table:
            sec = self.section(table["shape"], "reference.shape")
            if sec.is_bag:
                raise ctx.fail("reference.shape.source", "shape snapshots from a bag are not supported "
                                                         "(use a CSV or MAT file: one row per snapshot)")
            t, _ = self.times(sec)
            n = t.shape[0]
            kw = {"time_s": t}
            pairs = (("z", "z_m"), ("deflection", "deflection_m"), ("deflection_x", "deflection_x_m"))
            for key, name in pairs:
                if key in sec.table:
                    kw[name] = self.values(sec, key, "length", None, n, matrix=True)
            shapes = {k: v.shape for k, v in kw.items() if k != "time_s"}
            if len(set(shapes.values())) > 1:
                raise ctx.fail("reference.shape", f"z and deflection of different shapes: {shapes}")
            shape = _make(ShapeReference, ctx, "reference.shape", **kw)
        return Reference(source=label, tip=tip, shape=shape)


def _make(cls: type, ctx: _Ctx, key: str, **kw: Any) -> Any:
    """``cls(**kw)``; a format-1.1 field this needlefuse's types lack is an error, not dropped."""
    names = {f.name for f in dataclasses.fields(cls)}
    missing = [k for k in kw if k not in names]
    if missing:
        raise ctx.fail(key or missing[0], f"{', '.join(missing)} needs format 1.1 support, "
                                          f"which this needlefuse's {cls.__name__} lacks")
    return cls(**kw)


def _load_toml(path: Path) -> dict[str, Any]:
    import stat
    import tomllib

    try:
        if path.exists() and not stat.S_ISREG(path.stat().st_mode):
            # a FIFO would block for ever, a directory is no mapping
            raise ImportMappingError(f"{path}: not a regular file (a mapping is a TOML file)")
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ImportMappingError(f"{path}: no such mapping file") from None
    except OSError as err:
        raise ImportMappingError(f"{path}: cannot read ({err.strerror or err})") from None
    except tomllib.TOMLDecodeError as err:
        raise ImportMappingError(f"{path}: not valid TOML: {err}") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise ImportMappingError(f"{path}: not valid TOML for a mapping: arrays or tables nested too "
                                 "deeply (a mapping needs 4 levels)") from None
    except UnicodeDecodeError as err:  # tomllib decodes UTF-8 itself and lets this through
        raise ImportMappingError(f"{path}: not valid TOML: not UTF-8 text ({err.reason} at byte "
                                 f"{err.start})") from None
    ctx = _Ctx(path)
    if doc.get("format") != MAPPING_FORMAT:
        raise ctx.fail("format", f"must be {MAPPING_FORMAT!r}, got {_short_repr(doc.get('format'))}")
    version = doc.get("version")
    # an integer, not a bool (True == 1 in Python) nor a float (1.0)
    if type(version) is not int or version != MAPPING_VERSION:
        raise ctx.fail("version", f"must be the integer {MAPPING_VERSION}, got {_short_repr(version)}")
    for key in doc:
        if key not in ("format", "version", "needle", "trial"):
            raise ctx.fail(key, "unknown key (expected format, version, needle, trial)")
    return doc


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to one short line (a mapping's value may be nested deep)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"a deeply nested {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _needle(doc: dict[str, Any], ctx: _Ctx) -> tuple[Needle, dict[str, float] | None]:
    table = doc.get("needle")
    if not isinstance(table, dict):
        raise ctx.fail("needle", "missing (required): a [needle] table with the /needle attributes")
    vals: dict[str, float] = {}
    for key, value in table.items():
        if key not in _NEEDLE_KEYS:
            raise ctx.fail(f"needle.{key}", f"unknown key (expected {', '.join(_NEEDLE_KEYS)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ctx.fail(f"needle.{key}", f"must be a finite number, got {_short_repr(value)}")
        vals[key] = float(value)
    for key in ("length_m", "clamp_offset_m"):
        if key not in vals:
            raise ctx.fail(f"needle.{key}", "missing (required)")
    geometry = None
    have = [k for k in _GEOMETRY if k in vals]
    rigidity = vals.get("flexural_rigidity_nm2")
    try:
        if have:
            if len(have) != 3:
                lack = [k for k in _GEOMETRY if k not in vals]
                raise ctx.fail(f"needle.{lack[0]}", "missing: the tube geometry needs all of "
                                                    f"{', '.join(_GEOMETRY)}")
            geometry = {k: vals[k] for k in _GEOMETRY}
            from_geometry = Needle.tube_rigidity(
                vals["outer_diameter_m"], vals["inner_diameter_m"], vals["youngs_modulus_pa"]
            )
            if rigidity is None:
                rigidity = from_geometry
            elif abs(from_geometry - rigidity) > 0.01 * rigidity:
                raise ctx.fail("needle.flexural_rigidity_nm2",
                               f"{rigidity!r} disagrees with the tube geometry ({from_geometry!r}) "
                               "by more than 1 %")
        if rigidity is None:
            raise ctx.fail("needle",
                           "missing rigidity: flexural_rigidity_nm2 or all of " + ", ".join(_GEOMETRY))
        needle = Needle(length_m=vals["length_m"], clamp_offset_m=vals["clamp_offset_m"],
                        flexural_rigidity_nm2=rigidity)
    except (ParameterError, DataError, ValueError) as err:
        # Needle and tube_rigidity raise a plain ValueError ("length_m must be finite and > 0")
        if isinstance(err, ImportMappingError):
            raise
        raise ctx.fail("needle", str(err)) from None
    return needle, geometry


def read_mapping_needle(mapping: str | os.PathLike) -> Needle:
    """The needle of a mapping file (its ``[needle]`` table), without reading any recording."""
    path = Path(mapping)
    return _needle(_load_toml(path), _Ctx(path))[0]


def import_mapping(mapping: str | os.PathLike) -> ExperimentLog:
    """Read the recordings a mapping file names into an in-memory log.

    Parameters
    ----------
    mapping : str or os.PathLike
        The TOML mapping file (schema in docs/import.md); source paths are
        relative to its folder.

    Returns
    -------
    ExperimentLog
        SI units; format ``"1.1"`` when any format-1.1 object is present.  Not
        yet validated as a file: :func:`~needlefuse.data.write_log` validates
        it (``needlefuse import`` turns its errors into mapping errors).

    Raises
    ------
    ImportMappingError
        One line naming the mapping file, the trial and the key.
    """
    path = Path(mapping)
    try:
        return _import_mapping(path)
    except RecursionError:
        raise ImportMappingError(f"{path}: values nested too deeply") from None
    except MemoryError:
        # the one place that sees every reader: a CSV/MAT/bag reader names its file itself
        raise ImportMappingError(f"{path}: input too large (out of memory while importing)") from None


def _import_mapping(path: Path) -> ExperimentLog:
    doc = _load_toml(path)
    ctx = _Ctx(path)
    needle, geometry = _needle(doc, ctx)
    trials_t = doc.get("trial")
    if not isinstance(trials_t, list) or not trials_t or not all(isinstance(t, dict) for t in trials_t):
        raise ctx.fail("trial", "missing (required): one [[trial]] table per insertion")
    base = path.parent
    sources: dict = {}
    trials: dict[str, Trial] = {}
    v11 = False
    try:
        for i, table in enumerate(trials_t):
            name = table.get("name")
            if not isinstance(name, str) or not name:
                raise _Ctx(path, f"#{i + 1}").fail("name", "missing (required): the trial's name")
            tctx = _Ctx(path, name)
            if name in trials:
                raise tctx.fail("name", "duplicate trial name")
            trial, extra = _Trial(table, tctx, base, sources).build()
            v11 = v11 or bool(extra) or _has_v11(trial)
            trials[name] = trial
    finally:
        for src in sources.values():
            if isinstance(src, (MatSource, BagSource)):
                src.close()
    kw: dict[str, Any] = {"needle": needle, "trials": trials, "needle_geometry": geometry}
    kw["format_version"] = "1.1" if v11 else "1.0"
    return ExperimentLog(**kw)


def _has_v11(trial: Trial) -> bool:
    objs = [trial.ft, trial.us, trial.reference.tip if trial.reference else None,
            trial.reference.shape if trial.reference else None]
    return any(getattr(o, f, None) is not None for o in objs
               for f in ("roll_rad", "template_force", "deflection_x_m"))


def log_error_as_mapping_error(mapping: str | os.PathLike, err: LogFormatError) -> ImportMappingError:
    """A validation error of the imported log, as a mapping error naming the trial and the object."""
    obj = err.object or ""
    parts = obj.strip("/").split("/")
    if len(parts) >= 2 and parts[0] == "trials":
        trial = parts[1]
        key = ".".join(parts[2:]) or "trial"
        return _Ctx(Path(mapping), trial).fail(key, err.problem)
    return _Ctx(Path(mapping)).fail(obj.strip("/") or "log", err.problem)



def import_warnings(mapping: str | os.PathLike, log: ExperimentLog) -> list[str]:
    """Recordings the needle cannot have produced (a unit mistake?), named by mapping, trial and key.

    See :func:`needlefuse.data._plausibility.unit_warnings` (the needle's yield
    moment and force, times a documented factor; docs/import.md).
    """
    from ._plausibility import unit_findings

    return [_Ctx(Path(mapping), name).fail(f"ft.{dataset}", problem).args[0]
            for name, dataset, problem in unit_findings(log)]


def import_to_file(
    mapping: str | os.PathLike, out: str | os.PathLike, *, strict: bool = False,
    warn: Callable[[str], None] | None = None,
) -> ExperimentLog:
    """Import ``mapping`` and write the log to ``out`` (atomic, validated).

    Parameters
    ----------
    mapping : str or os.PathLike
        The TOML mapping file.
    out : str or os.PathLike
        The log to write; an existing regular file is replaced (the caller
        decides whether it may be), anything else is refused.
    strict : bool
        Refuse (:class:`ImportMappingError`, nothing written) a recording that
        :func:`import_warnings` finds implausible, instead of warning.
    warn : callable, optional
        Called with each such warning (one line) after the log is written.

    Returns
    -------
    ExperimentLog
        The log as written.

    Raises
    ------
    ImportMappingError
        A bad mapping or recording, or content the log format rejects (named
        by the mapping file, the trial and the object); ``out`` is untouched.
    """
    from ._logformat import write_log

    log = import_mapping(mapping)
    problems = import_warnings(mapping, log)
    if strict and problems:
        raise ImportMappingError(f"{problems[0]} (refused: --strict)")
    try:
        write_log(log, out)
    except LogFormatError as err:
        raise log_error_as_mapping_error(mapping, err) from None
    except MemoryError:
        raise ImportMappingError(f"{mapping}: input too large (out of memory while writing {out})") from None
    for problem in problems if warn is not None else ():
        warn(problem)
    return log
