"""A :class:`FilterConfig` as a TOML file (what ``needlefuse tune`` writes).

The file is a contract (docs/tuning.md)::

    format = "needlefuse-filter-config"
    version = 1
    variant = "kf-us"              # the variant these values are for
    needlefuse_version = "..."     # informative

    [config]                       # every FilterConfig field, SI
    order = 1
    ...

    [tuning]                       # optional, informative: how the values were found
    objective = "innovations"
    ...

Reading is strict: an unknown key, a value of the wrong type, a value that
``FilterConfig`` rejects (a negative noise), another format, version or
variant is a :class:`~needlefuse.model.ParameterError` naming the file and the
key.  A key of ``[config]`` that is absent keeps the variant's default, so a
lab may write a short file by hand.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from needlefuse.model import ParameterError

from ._config import VARIANT_CONFIGS, FilterConfig

__all__ = ["CONFIG_FORMAT", "CONFIG_VERSION", "config_from_toml", "config_to_toml", "read_config"]

CONFIG_FORMAT = "needlefuse-filter-config"
CONFIG_VERSION = 1
_TOP_KEYS = {"format", "version", "variant", "needlefuse_version", "config", "tuning"}


#: The deepest ``[tuning]`` value accepted (tables and arrays within each other).
_MAX_TUNING_NESTING = 32


def _nesting(value: Any) -> int:
    """How deep tables and arrays nest in ``value`` (0 for a scalar); iterative, any depth."""
    deepest = 0
    stack = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, Mapping):
            items = list(v.values())
        elif isinstance(v, list | tuple):
            items = list(v)
        else:
            deepest = max(deepest, d)
            continue
        deepest = max(deepest, d + 1)
        if deepest > _MAX_TUNING_NESTING:
            return deepest
        stack.extend((x, d + 1) for x in items)
    return deepest


def _fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(FilterConfig)}


def _toml_value(value: Any) -> str:
    """One TOML value: bools, ints, floats (round-tripping repr), strings, lists of these, inline tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        # repr is the shortest string that reads back to the same double, and
        # its forms (1.5, 1e-05, 2.5e+20) are all valid TOML floats
        return repr(value)
    if isinstance(value, str):
        # a JSON string is a valid TOML basic string (same escapes)
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def config_to_toml(
    config: FilterConfig, variant: str, *, tuning: Mapping[str, Any] | None = None, version: str = ""
) -> str:
    """The TOML text of ``config`` for ``variant`` (every field, in declaration order).

    Examples
    --------
    >>> import tomllib
    >>> from needlefuse.fusion import FilterConfig
    >>> text = config_to_toml(FilterConfig(rw_tip_n_per_sqrt_m=0.55), "kf-us")
    >>> tomllib.loads(text)["config"]["rw_tip_n_per_sqrt_m"]
    0.55
    """
    lines = [
        f"format = {_toml_value(CONFIG_FORMAT)}",
        f"version = {CONFIG_VERSION}",
        f"variant = {_toml_value(variant)}",
    ]
    if version:
        lines.append(f"needlefuse_version = {_toml_value(version)}")
    lines += ["", "[config]"]
    for name in _fields():
        lines.append(f"{name} = {_toml_value(getattr(config, name))}")
    if tuning:
        lines += ["", "[tuning]"]
        for k, v in tuning.items():
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def _check_type(where: str, name: str, field: dataclasses.Field, value: Any) -> Any:
    default = field.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"{where}: config.{name}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"{where}: config.{name}: expected an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"{where}: config.{name}: expected a number, got {value!r}")
    return float(value)


def config_from_toml(
    text: str, *, source: str = "<config>", variant: str | None = None
) -> tuple[FilterConfig, str, dict[str, Any]]:
    """Parse a config file: ``(config, variant, tuning)``.

    ``variant``, when given, must be the file's variant.  Fields absent from
    ``[config]`` keep that variant's default.

    Raises
    ------
    ParameterError
        Not TOML, another format or version, an unknown or mistyped key, a
        value ``FilterConfig`` rejects, or another variant; the message names
        ``source`` and the key.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ParameterError(f"{source}: not a valid TOML file ({err})") from None
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively: a file
        # nested thousands deep is not a config file, and not a crash either
        raise ParameterError(f"{source}: not a config file (values nested too deep)") from None
    fmt = doc.get("format")
    if fmt != CONFIG_FORMAT:
        raise ParameterError(f"{source}: format: expected {CONFIG_FORMAT!r}, got {fmt!r}")
    ver = doc.get("version")
    if ver != CONFIG_VERSION or isinstance(ver, bool):
        raise ParameterError(
            f"{source}: version: expected {CONFIG_VERSION}, got {ver!r} (written by a newer needlefuse?)"
        )
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise ParameterError(f"{source}: {unknown[0]}: unknown key")
    file_variant = doc.get("variant")
    if file_variant not in VARIANT_CONFIGS:
        raise ParameterError(
            f"{source}: variant: expected one of {', '.join(VARIANT_CONFIGS)}, got {file_variant!r}"
        )
    if variant is not None and file_variant != variant:
        raise ParameterError(f"{source}: variant: this file is for {file_variant!r}, not {variant!r}")
    body = doc.get("config", {})
    if not isinstance(body, dict):
        raise ParameterError(f"{source}: config: expected a table")
    fields = _fields()
    changes: dict[str, Any] = {}
    for name, value in body.items():
        if name not in fields:
            raise ParameterError(f"{source}: config.{name}: unknown key")
        changes[name] = _check_type(source, name, fields[name], value)
    try:
        config = dataclasses.replace(VARIANT_CONFIGS[file_variant], **changes)
    except ValueError as err:
        # FilterConfig names the field: "rw_tip_n_per_sqrt_m must be finite and >= 0, got -1.0"
        raise ParameterError(f"{source}: config.{err}") from None
    tuning = doc.get("tuning", {})
    if not isinstance(tuning, dict):
        raise ParameterError(f"{source}: tuning: expected a table")
    if _nesting(tuning) > _MAX_TUNING_NESTING:
        # written back by config_to_toml (recursively): a bound keeps that finite
        raise ParameterError(f"{source}: tuning: nested deeper than {_MAX_TUNING_NESTING} levels")
    return config, file_variant, tuning


def read_config(path: str | Path, *, variant: str | None = None) -> tuple[FilterConfig, str, dict[str, Any]]:
    """:func:`config_from_toml` of a file (``OSError`` and bad UTF-8 become ``ParameterError``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise ParameterError(f"{p}: cannot read the config file ({reason})") from None
    return config_from_toml(text, source=str(p), variant=variant)

