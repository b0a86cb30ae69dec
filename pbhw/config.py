"""Validated configuration: small dataclasses, built from TOML tables, checked on load.

Each config field may declare ``bounds=(low, high)`` (inclusive) or ``choices=(...)`` in its
metadata via :func:`param`. :func:`from_dict` rejects unknown keys (suggesting the closest
valid one, which catches a unit typed differently from the field name, e.g. ``period_ms`` for
``period_s``), missing keys, wrong types and out-of-range values, each with a
:class:`~pbhw.errors.ConfigError` naming the dotted field and the valid range or options.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pbhw.errors import ConfigError

T = TypeVar("T")


def param(
    default: Any = dataclasses.MISSING,
    *,
    bounds: tuple[float, float] | None = None,
    choices: tuple[Any, ...] | None = None,
    length: int | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with validation metadata.

    Args:
        default: Default value (lists are copied per instance); omit for a required key.
        bounds: Inclusive (low, high) for a number or each element of a sequence.
        choices: The allowed values.
        length: Required length of a sequence.
        doc: What the field is for and its unit.
    """
    meta = {"bounds": bounds, "choices": choices, "length": length, "doc": doc}
    if isinstance(default, list | tuple):
        seq = tuple(default)
        return dataclasses.field(default_factory=lambda: seq, metadata=meta)
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        value = default
        return dataclasses.field(default_factory=lambda: dataclasses.replace(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert TOML types to it."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(path, f"expected one of {[_type_name(a) for a in args]}, got {value!r}")
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"expected a list, got {type(value).__name__} {value!r}")
        elem = args[0] if args else Any
        return tuple(_coerce(v, elem, f"{path}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(path, f"expected a table, got {type(value).__name__}")
        return from_dict(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(path, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise ConfigError(path, f"unsupported field type {tp!r}")


def _check_meta(value: Any, meta: Mapping[str, Any], path: str) -> None:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(path, f"{value!r} is not one of {list(choices)}")
    length = meta.get("length")
    if length is not None and isinstance(value, tuple) and len(value) != length:
        raise ConfigError(path, f"expected {length} values, got {len(value)}")
    bounds = meta.get("bounds")
    if bounds is not None:
        low, high = bounds
        items = value if isinstance(value, tuple) else (value,)
        for i, v in enumerate(items):
            if v is None:
                continue
            if not low <= v <= high:
                where = f"{path}[{i}]" if isinstance(value, tuple) else path
                raise ConfigError(where, f"{v!r} is out of range [{low}, {high}]")


def check(obj: Any, path: str = "") -> None:
    """Validate the bounds/choices/length of every field of a config dataclass instance."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        fpath = f"{path}.{f.name}" if path else f.name
        _check_meta(value, f.metadata, fpath)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check(value, fpath)
        elif isinstance(value, tuple):
            for i, item in enumerate(value):
                if dataclasses.is_dataclass(item) and not isinstance(item, type):
                    check(item, f"{fpath}[{i}]")


def from_dict(cls: type[T], data: Mapping[str, Any], path: str = "") -> T:
    """Build and validate the config dataclass ``cls`` from a mapping (e.g. a TOML table)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            kpath = f"{path}.{key}" if path else key
            close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r} (units are part of the name)?" if close else ""
            raise ConfigError(kpath, f"unknown key{hint} valid keys: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        fpath = f"{path}.{name}" if path else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                doc = f.metadata.get("doc", "")
                raise ConfigError(fpath, f"missing required key{(' (' + doc + ')') if doc else ''}")
            continue
        value = _coerce(data[name], hints[name], fpath)
        _check_meta(value, f.metadata, fpath)
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(path or cls.__name__, str(exc)) from exc
    return obj


def load_toml(cls: type[T], path: str | Path) -> T:
    """Load and validate ``cls`` from a TOML file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(str(path), "config file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from exc
    return from_dict(cls, data)
