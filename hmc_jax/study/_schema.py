"""A small declarative validator: TOML tables → frozen dataclasses.

Each configuration class is a frozen dataclass whose fields carry a ``spec`` in their
metadata (bounds, choices, a one-line description). ``build(cls, table, where)``
checks every key and value and raises :class:`~hmc_jax.errors.StudyError` with a
message that names the key (as a dotted path), the value received and what is allowed.
The rules are few on purpose: unknown keys, wrong types (a TOML boolean is not a
number), NaN/inf, numbers beyond :data:`MAX_MAGNITUDE` or an integer beyond 64 bits,
bounds, choices, string length and pattern, fixed-length lists and ordered
``[lo, hi]`` ranges. A field typed ``T | None`` (default
None) is an optional key: absent means None, present is checked as ``T`` (TOML has no
null); an optional table (``SomeTable | None``) is how ``[dispersions.NAME]`` works.
"""
from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import MISSING, field
from typing import Any

from ..errors import StudyError


#: Largest magnitude of any number in a study. No key means anything beyond it (the largest
#: default is 7e6, an inertia), and products of such numbers in the loops would overflow
#: float64 into inf or NaN instead of failing.
MAX_MAGNITUDE = 1e15
#: Integers must fit a signed 64-bit integer (JAX and NumPy hold them so).
MAX_INT = 2 ** 63 - 1
#: Longest string value (a description is free text, not a document).
MAX_STR = 4096
#: What ``repr`` of a refused value shows at most, so a message stays one short line.
_SHOW = 80


def spec(default=MISSING, *, factory=None, lo=None, hi=None, lo_open=False, hi_open=False,
         choices=None, length=None, ordered=False, pattern=None, pattern_doc="",
         max_len=MAX_STR, doc=""):
    """A dataclass field with validation metadata.

    factory: a zero-argument callable giving the default (for nested tables).
    lo/hi: inclusive bounds (exclusive with lo_open/hi_open); choices: allowed values;
    length: required length of a list; ordered: a two-element list must be lo < hi;
    pattern: a regular expression a string must match in full, described to the user
    by pattern_doc; max_len: longest string.
    """
    meta = dict(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices,
                length=length, ordered=ordered, pattern=pattern, pattern_doc=pattern_doc,
                max_len=max_len, doc=doc)
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    if isinstance(default, list):
        default = tuple(default)
    if dataclasses.is_dataclass(default) and isinstance(default, type):
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


def show(value: Any) -> str:
    """``repr`` of a value for a message, shortened to one short line."""
    r = repr(value)
    return r if len(r) <= _SHOW else f"{r[:_SHOW - 5]}...{r[-2:]}"


def _fail(where: str, value: Any, allowed: str) -> StudyError:
    return StudyError(f"{where} = {show(value)}: {allowed}")


def _check_number(where: str, v: Any, kind: type, meta: dict) -> float | int:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        # bool is an int in Python: `true` must not pass for 1
        raise _fail(where, v, f"must be a{'n integer' if kind is int else ' number'}")
    if kind is int and not isinstance(v, int):
        raise _fail(where, v, "must be an integer")
    if isinstance(v, float) and not math.isfinite(v):
        raise _fail(where, v, "must be finite (NaN and inf are not allowed)")
    if kind is int and abs(v) > MAX_INT:
        raise _fail(where, v, f"must fit a 64-bit integer (|value| <= {MAX_INT})")
    if kind is float and abs(v) > MAX_MAGNITUDE:
        raise _fail(where, v, f"must be at most {MAX_MAGNITUDE:g} in magnitude")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (v <= lo if meta.get("lo_open") else v < lo):
        raise _fail(where, v, f"must be {'>' if meta.get('lo_open') else '>='} {lo}")
    if hi is not None and (v >= hi if meta.get("hi_open") else v > hi):
        raise _fail(where, v, f"must be {'<' if meta.get('hi_open') else '<='} {hi}")
    return kind(v)


def _check_str(where: str, v: Any, meta: dict) -> str:
    if not isinstance(v, str):
        raise _fail(where, v, "must be a string")
    choices = meta.get("choices")
    if choices is not None and v not in choices:
        raise _fail(where, v, f"must be one of {', '.join(map(repr, choices))}")
    n = meta.get("max_len", MAX_STR)
    if len(v) > n:
        raise _fail(where, v, f"is {len(v)} characters long: at most {n} are allowed")
    pattern = meta.get("pattern")
    if pattern is not None and not re.fullmatch(pattern, v):
        raise _fail(where, v, f"must be {meta.get('pattern_doc') or 'of the form ' + pattern}")
    return v


def _optional(tp: Any) -> Any:
    """``T`` of a ``T | None`` hint, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _check(where: str, v: Any, tp: Any, meta: dict, base: Any = None) -> Any:
    inner = _optional(tp)
    if inner is not None:
        return _check(where, v, inner, meta, base)
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise _fail(where, v, "must be a table")
        return build(tp, v, where, base)
    if tp is bool:
        if not isinstance(v, bool):
            raise _fail(where, v, "must be true or false")
        return v
    if tp in (int, float):
        return _check_number(where, v, tp, meta)
    if tp is str:
        return _check_str(where, v, meta)
    if origin is tuple:
        (item_tp, _) = typing.get_args(tp)
        if not isinstance(v, (list, tuple)):
            raise _fail(where, v, "must be a list")
        n = meta.get("length")
        if n is not None and len(v) != n:
            raise _fail(where, v, f"must be a list of {n} values")
        out = tuple(_check(f"{where}[{i}]", x, item_tp, meta) for i, x in enumerate(v))
        if meta.get("ordered") and len(out) == 2 and not out[0] < out[1]:
            raise _fail(where, list(v), "is an inverted or empty range: must be [lo, hi] with lo < hi")
        return out
    raise TypeError(f"unsupported schema type {tp!r} at {where}")  # programming error


def build(cls, table: dict, where: str, base: Any = None):
    """Validate ``table`` against dataclass ``cls``.

    Missing keys take their value from ``base`` (an instance of ``cls``, the default
    of the enclosing field) or else from the field's own default.
    """
    if not isinstance(table, dict):
        raise _fail(where, table, "must be a table")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise _unknown(where, unknown[0], table[unknown[0]], names)
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = f"{where}.{f.name}" if where else f.name
        if f.name in table:
            sub_base = None
            if dataclasses.is_dataclass(hints[f.name]):
                sub_base = (getattr(base, f.name) if base is not None else
                            f.default_factory() if f.default_factory is not MISSING else None)
            kwargs[f.name] = _check(key, table[f.name], hints[f.name], dict(f.metadata),
                                    sub_base)
        elif base is not None:
            kwargs[f.name] = getattr(base, f.name)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise StudyError(f"{key}: missing required key")
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if check is not None:
        check(where)
    return obj


def _unknown(where: str, name: str, value: Any, names: list[str]) -> StudyError:
    """The error for key ``name`` of table ``where`` ("" at the top of the file)."""
    if where:
        return StudyError(f"{where}.{name}: unknown key {name!r} in [{where}]; allowed "
                          f"keys: {', '.join(names)}")
    if isinstance(value, dict):
        return StudyError(f"[{name}]: unknown table {name!r}; allowed tables: "
                          f"{', '.join(names)}")
    return StudyError(f"{name} = {show(value)}: unknown key {name!r} at the top of the "
                      f"file, outside any table; allowed tables: {', '.join(names)}")


def describe(cls, prefix: str = "") -> list[str]:
    """One line per key: dotted name, default and description (for docs and --help)."""
    lines = []
    hints = typing.get_type_hints(cls)
    optional_tables = []  # optional tables are described once, as PREFIX.<NAME>.key
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(hints[f.name]):
            lines += describe(hints[f.name], key)
            continue
        inner = _optional(hints[f.name])
        if inner is not None and dataclasses.is_dataclass(inner):
            lines.append(f"{key} = (absent)  # optional table: {f.metadata.get('doc', '')}")
            if inner not in optional_tables:
                optional_tables.append(inner)
            continue
        default = f.default if f.default is not MISSING else (
            f.default_factory() if f.default_factory is not MISSING else "required")
        lines.append(f"{key} = {default!r}  # {f.metadata.get('doc', '')}")
    for tp in optional_tables:
        lines += describe(tp, f"{prefix}.<NAME>" if prefix else "<NAME>")
    return lines
