"""Typed, defaulted, documented parameters.

Each stage declares one frozen dataclass. Every field carries its default, its unit and the thesis
symbol it comes from, in the field's ``metadata`` (``unit``, ``symbol``, ``doc``) and in a comment.
Ranges are validated on construction. TOML files override the defaults; the resolved parameters are
written into every artifact's metadata with :func:`to_dict`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

from .errors import InputError, ParameterError

P = TypeVar("P")


def field(default: Any, *, unit: str = "", symbol: str = "", doc: str = "",
          lo: float | None = None, hi: float | None = None) -> Any:
    """A dataclass field with a unit, a thesis symbol, a docstring and an optional closed range."""
    md = {"unit": unit, "symbol": symbol, "doc": doc, "lo": lo, "hi": hi}
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def _unit(f: Any) -> str:
    """A field's unit as a message writes it after a number: none for a pure number ("1")."""
    u = f.metadata.get("unit", "")
    return "" if u in ("", "1") else u


def validate(obj: Any) -> None:
    """Check every numeric field of a parameter dataclass against its declared range.

    Raises :class:`ParameterError` naming the class, the field, the value and the range.
    Call it from ``__post_init__``.
    """
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
        if lo is None and hi is None:
            continue
        # a tuple of numbers (seeds, sizes): each element against the range
        values = v if isinstance(v, (tuple, list)) else (v,)
        for x in values:
            if isinstance(x, bool) or not isinstance(x, numbers.Real):
                # from_dict refuses these first; this catches a Python caller's RobotParams(radius=False)
                raise ParameterError(f"{name}.{f.name} = {x!r} is not a number")
            if math.isnan(float(x)):
                raise ParameterError(f"{name}.{f.name} is NaN")
            if lo is not None and x < lo:
                raise ParameterError(f"{name}.{f.name} = {x} is below its minimum {lo} {_unit(f)}".rstrip())
            if hi is not None and x > hi:
                raise ParameterError(f"{name}.{f.name} = {x} is above its maximum {hi} {_unit(f)}".rstrip())


def to_dict(obj: Any) -> dict[str, Any]:
    """The parameters as a plain dict (nested dataclasses become dicts, tuples become lists)."""
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v
    return conv(obj)


def from_dict(cls: type[P], values: dict[str, Any], *, source: str = "parameters") -> P:
    """Build ``cls`` from defaults overridden by ``values``; unknown keys are an error.

    Nested dataclass fields accept a sub-table. Ints are accepted where floats are expected.
    """
    hints = get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ParameterError(
            f"{source}: unknown parameter(s) {', '.join(unknown)} for {cls.__name__}; "
            f"valid: {', '.join(sorted(names))}")
    kwargs: dict[str, Any] = {}
    for key, val in values.items():
        typ = hints[key]
        wrong = _type_problem(typ, val)
        if wrong:
            unit = _unit(names[key])
            raise ParameterError(f"{source}: {cls.__name__}.{key} must be {wrong}"
                                 f"{f' (in {unit})' if unit and 'number' in wrong else ''}, not {_toml(val)}")
        if dataclasses.is_dataclass(typ) and isinstance(val, dict):
            val = from_dict(typ, val, source=f"{source}.{key}")  # type: ignore[arg-type]
        elif typ is float and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        elif typ is tuple or str(typ).startswith("tuple"):
            val = tuple(val)
        kwargs[key] = val
    try:
        return cls(**kwargs)
    except (TypeError, ParameterError) as err:   # a wrong keyword, or a value out of range / of the wrong type
        raise ParameterError(f"{source}: {err}") from err


def _is(typ: Any, x: Any) -> bool:
    """Whether ``x`` is a value of the scalar type ``typ`` (an int is a float too; a bool is neither)."""
    if typ is bool:
        return isinstance(x, bool)
    if typ is int:
        return isinstance(x, numbers.Integral) and not isinstance(x, bool)
    if typ is float:
        return isinstance(x, numbers.Real) and not isinstance(x, bool)
    if typ is str:
        return isinstance(x, str)
    return True                       # a type the checks do not know: its class validates it


def _toml(val: Any) -> str:
    """``val`` as TOML writes it (true, "a", [1, 2]), for the messages."""
    if isinstance(val, bool):
        return "true" if val else "false"
    if isinstance(val, str):
        return json.dumps(val)
    if isinstance(val, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in val) + "]"
    if isinstance(val, dict):
        return "a table"
    return repr(val)


_KIND = {bool: "true or false", int: "a whole number", float: "a number", str: "a string"}
_KINDS = {bool: "true or false values", int: "whole numbers", float: "numbers", str: "strings"}


def _type_problem(typ: Any, val: Any) -> str:
    """What ``val`` should have been for a field of type ``typ`` ("" when it is one): a TOML value of
    the wrong type would otherwise fail deep inside a stage, with a traceback."""
    if dataclasses.is_dataclass(typ):
        return "" if isinstance(val, (dict, typ)) else "a table"
    if typing.get_origin(typ) is tuple:
        args = [a for a in typing.get_args(typ) if a is not Ellipsis]
        if not isinstance(val, (list, tuple)):
            return f"a list of {_KINDS.get(args[0], 'values')}" if args else "a list"
        bad = [x for x in val if args and not _is(args[0], x)]
        return f"a list of {_KINDS.get(args[0], 'values')}" if bad else ""
    return "" if _is(typ, val) else _KIND.get(typ, str(typ))


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax problems into one-line :class:`InputError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as err:
        raise InputError(f"{p}: no such file") from err
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{p}: not valid TOML ({err})") from err
    except UnicodeDecodeError as err:       # TOML is UTF-8; tomllib decodes before it parses
        raise InputError(f"{p}: not valid TOML (not UTF-8 text: byte {err.start} is {err.object[err.start]:#04x})"
                         ) from err
    except OSError as err:
        raise InputError(f"{p}: cannot read ({err.strerror})") from err


def describe(cls: type) -> list[tuple[str, Any, str, str, str]]:
    """(name, default, unit, symbol, doc) for every field: used by ``opal params``."""
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        out.append((f.name, default, f.metadata.get("unit", ""), f.metadata.get("symbol", ""),
                    f.metadata.get("doc", "")))
    return out
