"""TOML tables -> frozen dataclasses: the generic field parser of scenario and vehicle files.

A section is a frozen dataclass whose fields are declared with :func:`param` (unit, range,
shape, choices, doc); :func:`parse_section` builds it from a TOML table, so adding a field adds
a validated key. Every mistake raises :class:`~flightstack.errors.ConfigError` with the file,
the dotted key (``position.beta1``), the value and the reason. The sections of a scenario are
:mod:`flightstack.sections`; those of a vehicle file :mod:`mixers.vehicle`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import MISSING, field
from typing import Any

import numpy as np

from flightstack.errors import ConfigError
from flightstack.expr import Expr, compile_expr


class _Missing:
    """The type of :data:`MISSING_VALUE` (shown as ``<missing>``)."""

    def __repr__(self) -> str:
        return "<missing>"


#: The value a ConfigError shows for a required key or section that is missing.
MISSING_VALUE = _Missing()


def param(*, default: Any = MISSING, key: str | None = None, unit: str = "",
          doc: str = "", gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None,
          shape: tuple | None = None, choices: tuple | None = None,
          binary: bool = False):
    """A dataclass field carrying what the loader validates and the docs print.

    ``key``: TOML key when it differs from the field name; ``gt/ge/lt/le``: range (applied
    elementwise to arrays); ``shape``: array shape, with ``"N"`` for the number of vehicles;
    ``choices``: allowed strings; ``binary``: array entries must be 0 or 1.
    """
    md = {"key": key, "unit": unit, "doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le,
          "shape": shape, "choices": choices, "binary": binary}
    if default is MISSING:
        return field(metadata=md)
    return field(default=default, metadata=md)


def toml_key(f: dataclasses.Field) -> str:
    """The TOML key of a dataclass field."""
    return f.metadata.get("key") or f.name


def base_type(tp: Any) -> tuple[Any, bool]:
    """``(type, optional)`` of an annotation, unwrapping ``X | None``."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_range(file: str, key: str, value: Any, arr: np.ndarray, md: dict) -> None:
    for name, ok, words in (("gt", np.greater, "> "), ("ge", np.greater_equal, ">= "),
                            ("lt", np.less, "< "), ("le", np.less_equal, "<= ")):
        bound = md.get(name)
        if bound is not None and not np.all(ok(arr, bound)):
            raise ConfigError(file, key, value, f"must be {words}{bound:g}")


def _parse_array(file: str, key: str, value: Any, md: dict, dims: dict) -> np.ndarray:
    shape = md.get("shape")
    if shape is None:  # pragma: no cover - a programming error in a section dataclass
        raise TypeError(f"array field {key} declares no shape")

    def check(v: Any, depth: int) -> None:
        if depth < len(shape):
            if not isinstance(v, list):
                raise ConfigError(file, key, value, f"must be a {len(shape)}-D array "
                                  f"(nested lists) of shape {_shape_text(shape)}")
            for x in v:
                check(x, depth + 1)
        elif not _is_number(v):
            raise ConfigError(file, key, value, f"entries must be numbers, got {v!r}")

    check(value, 0)
    try:
        arr = np.array(value, dtype=np.float64)
    except ValueError:
        raise ConfigError(file, key, value, "ragged array: rows of different lengths") from None
    if arr.ndim != len(shape):
        raise ConfigError(file, key, value, f"must have shape {_shape_text(shape)}")
    for axis, (want, got) in enumerate(zip(shape, arr.shape, strict=True)):
        if isinstance(want, str):
            if want not in dims:
                dims[want] = (got, key)
            n, origin = dims[want]
            if got != n and origin == key:
                raise ConfigError(file, key, value, f"must have shape {_shape_text(shape)} "
                                  f"(the same {want} on every such axis), got {arr.shape}")
            if got != n:
                raise ConfigError(file, key, value,
                                  f"axis {axis} has length {got}, but {origin} gives "
                                  f"{want} = {n} (the number of vehicles)")
        elif got != want:
            raise ConfigError(file, key, value,
                              f"must have shape {_shape_text(shape)}, got {arr.shape}")
    if arr.size == 0:
        raise ConfigError(file, key, value, "must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(file, key, value, "entries must be finite")
    if md.get("binary") and not np.all((arr == 0.0) | (arr == 1.0)):
        raise ConfigError(file, key, value, "entries must be 0 or 1")
    _check_range(file, key, value, arr, md)
    arr.setflags(write=False)
    return arr


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _parse_value(file: str, key: str, value: Any, tp: Any, md: dict, dims: dict) -> Any:
    if tp is float:
        if not _is_number(value):
            raise ConfigError(file, key, value, "must be a number")
        x = float(value)
        if not math.isfinite(x):
            raise ConfigError(file, key, value, "must be finite")
        _check_range(file, key, value, np.float64(x), md)
        return x
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, value, "must be an integer")
        _check_range(file, key, value, np.float64(value), md)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, value, "must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, value, "must be a string")
        choices = md.get("choices")
        if choices and value not in choices:
            raise ConfigError(file, key, value, f"must be one of {', '.join(choices)}")
        return value
    if tp is np.ndarray:
        return _parse_array(file, key, value, md, dims)
    if tp is Expr:
        return compile_expr(value, file, key)
    if typing.get_origin(tp) is tuple and all(a is Expr for a in typing.get_args(tp)):
        n = len(typing.get_args(tp))
        if not isinstance(value, list) or len(value) != n:
            raise ConfigError(file, key, value, f"must be a list of {n} expressions (strings)")
        return tuple(compile_expr(v, file, f"{key}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"unsupported field type {tp!r} for {key}")  # pragma: no cover


def parse_section(cls: type, table: Any, file: str, prefix: str,
                  dims: dict | None = None) -> Any:
    """Build the frozen dataclass ``cls`` from the TOML ``table`` named ``prefix``.

    Unknown keys, missing keys without default, wrong types, non-finite numbers, values out of
    range and wrong shapes raise ``ConfigError(file, "prefix.key", value, reason)``. ``dims``
    binds symbolic dimensions such as ``"N"`` across sections: ``{"N": (n, "where from")}``.
    """
    dims = {} if dims is None else dims
    if not isinstance(table, dict):
        raise ConfigError(file, prefix, table, "must be a table ([" + prefix + "])")
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    by_key = {toml_key(f): f for f in fields}
    for k in table:
        if k not in by_key:
            near = difflib.get_close_matches(k, list(by_key), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            known = ", ".join(by_key) if by_key else "none"
            raise ConfigError(file, f"{prefix}.{k}", table[k],
                              f"unknown key{hint} (known keys: {known})")
    kwargs = {}
    for k, f in by_key.items():
        dotted = f"{prefix}.{k}"
        tp, _ = base_type(hints[f.name])
        if k not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ConfigError(file, dotted, MISSING_VALUE, "required key is missing")
            continue
        kwargs[f.name] = _parse_value(file, dotted, table[k], tp, dict(f.metadata), dims)
    return cls(**kwargs)
