"""The one validation mechanism of the package's settings and files.

Every setting is a field of a frozen dataclass: its type is the annotation, its help text
the docstring under it (:func:`field_help`), its unit, range and allowed values the
field's metadata (:func:`setting`). Run configs (``config.toml``), training recipes
(``recipe.toml``) and model files (``model.json``) are all read by :func:`from_dict`
and checked by :func:`check_fields`, so a wrong type, an out-of-range value and an
unknown key give one message form wherever they come from::

    scenario.agents expects an integer, got 'x'
    perturb.dropout must be in [0, 1), got 1.5
    unknown config key 'fit.nope' (known: ...)

Cross-field rules (a flock of at least two agents, K tokens for a set model) stay with
the config they belong to.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import math
import numbers
import textwrap
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

import tomli_w

from neuroflock.core.errors import ConfigError

MAX_INT = 2**31 - 1
"""Largest integer config value (JAX's int32 loop counters and sizes)."""

_MISSING = dataclasses.MISSING


@dataclasses.dataclass(frozen=True)
class Limits:
    """What :func:`setting` records in a field's metadata: its range (``ge``/``gt``/
    ``le``/``lt``), allowed values (``choices``, defined once where they belong),
    ``unit`` (shown in help), whether ``inf`` is allowed, and a command-line ``flag``
    name where the generated one would not do."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[str, ...] | None = None
    unit: str = ""
    inf_ok: bool = False
    flag: str = ""


def setting(default: Any = _MISSING, *, factory: Any = None, **limits: Any) -> Any:
    """A dataclass field with the :class:`Limits` given by keyword (``ge=0``,
    ``choices=(...)``, ``unit="m"``; an unknown one is a TypeError). No ``default``
    and no ``factory``: the field is required (``is missing`` when absent)."""
    meta = dataclasses.asdict(Limits(**limits))
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def range_text(f: dataclasses.Field) -> str:
    """The field's range in words (``>= 1``, ``in (0, 1]``), empty when unbounded."""
    m = f.metadata
    lo = ("[", m["ge"]) if m.get("ge") is not None else ("(", m.get("gt"))
    hi = ("]", m["le"]) if m.get("le") is not None else (")", m.get("lt"))
    if lo[1] is not None and hi[1] is not None:
        return f"in {lo[0]}{lo[1]:g}, {hi[1]:g}{hi[0]}"
    if lo[1] is not None:
        return f"{'>=' if lo[0] == '[' else '>'} {lo[1]:g}"
    if hi[1] is not None:
        return f"{'<=' if hi[0] == ']' else '<'} {hi[1]:g}"
    return ""


def _in_range(f: dataclasses.Field, x: float) -> bool:
    m = f.metadata
    return not (
        (m.get("ge") is not None and not x >= m["ge"])
        or (m.get("gt") is not None and not x > m["gt"])
        or (m.get("le") is not None and not x <= m["le"])
        or (m.get("lt") is not None and not x < m["lt"])
    )


def show(value: Any) -> str:
    """``repr`` of a value for a one-line message: huge integers by their size, long
    values cut at 40 characters."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its docstring (the string literal under it), as written (indent
    removed). Read from the class's source with :mod:`ast`; empty where there is none."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    out = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            out[node.target.id] = inspect.cleandoc(after.value.value)
    return out


@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """Field name -> its docstring on one line, for help text generated from the
    fields (:func:`field_docs`)."""
    return {k: " ".join(v.split()) for k, v in field_docs(cls).items()}


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check_fields(obj: Any, where: str = "") -> None:
    """Every field of the config dataclass ``obj`` has its declared type, its range and
    one of its allowed values (:func:`setting`); floats are finite unless the field says
    ``inf_ok`` (NaN never is); integers fit :data:`MAX_INT`. Nested dataclasses are
    checked in turn. ``where``: the dotted path of ``obj`` in messages."""
    hints = _field_types(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{where}.{f.name}" if where else f.name
        typ = hints[f.name]
        if typing.get_origin(typ) in (types.UnionType, typing.Union):
            if value is None:
                continue
            typ = next(a for a in typing.get_args(typ) if a is not type(None))
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, typ):
                raise ConfigError(f"{path} must be a table")
            check_fields(value, path)
            continue
        if typ is float:
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ConfigError(f"{path} must be a number, got {show(value)}")
            if math.isnan(value) or (math.isinf(value) and not f.metadata.get("inf_ok")):
                raise ConfigError(f"{path} must be a finite number, got {show(value)}")
        elif typ is int:
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ConfigError(f"{path} must be an integer, got {show(value)}")
            if abs(value) > MAX_INT:
                # Counts become int32 loop lengths and array sizes inside JAX.
                raise ConfigError(f"{path} must be at most {MAX_INT} in size, got {show(value)}")
        elif typ is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{path} must be true or false, got {show(value)}")
        elif typ is str and not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {show(value)}")
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{path} must be one of {', '.join(choices)}, got {show(value)}")
        if typ in (int, float) and not _in_range(f, value):
            raise ConfigError(f"{path} must be {range_text(f)}, got {show(value)}")


_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def coerce(value: Any, typ: Any, where: str, text: bool = False) -> Any:
    """Check a TOML/JSON/CLI value against the field's declared type, or raise ConfigError.

    ``text``: the value is command-line text (``--set KEY=VALUE``), parsed as the
    field's type. Otherwise (TOML, JSON, Python) the value must already have it: no
    bool for a number (``seed = true`` is not seed 1), no number for a string
    (``model = 3`` is not ``"3"``); an integer counts as a float, and a float with an
    integral value as an integer.
    """
    origin = typing.get_origin(typ)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value is None:
            return None
        typ = args[0]
        origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {show(value)}")
        return from_dict(typ, value, where)
    if origin is dict or typ is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {show(value)}")
        return value
    if origin is list or typ is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list, got {show(value)}")
        return value
    if origin is tuple:
        if text and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {show(value)}")
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{i}]", text) for i, v in enumerate(value))
        return tuple(value)
    if typ not in _TYPE_WORDS:
        return value
    bad = ConfigError(f"{where} expects {_TYPE_WORDS[typ]}, got {show(value)}")
    if typ is str:
        if not isinstance(value, str):
            raise bad
        return value
    if text and isinstance(value, str):
        return _parse(value.strip(), typ, bad)
    if typ is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    # numbers.Real / Integral: NumPy scalars count as numbers, bools never do.
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise bad
    if typ is int:
        if isinstance(value, numbers.Integral):
            return int(value)
        if not math.isfinite(float(value)) or not float(value).is_integer():
            raise bad
        return int(value)
    if abs(value) > 1e308 and isinstance(value, numbers.Integral):
        raise ConfigError(f"{where} must be a finite number, got {show(value)}")
    return float(value)


def _parse(word: str, typ: type, bad: ConfigError) -> Any:
    """Command-line text as ``typ`` (bool, int or float)."""
    if typ is bool:
        if word.lower() in ("true", "1", "yes"):
            return True
        if word.lower() in ("false", "0", "no"):
            return False
        raise bad
    try:
        return int(word) if typ is int else float(word)
    except ValueError:
        raise bad from None


def from_dict(cls: type, data: dict[str, Any], where: str = "", check: bool = False) -> Any:
    """Build a config dataclass from a nested dict; unknown keys are errors, and so are
    missing required fields (those without a default). ``check``: also
    :func:`check_fields` (ranges and allowed values) on the result."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'the config'} must be a table, got {show(data)}")
    hints = _field_types(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown config key {show(path)} (known: {known})")
        kwargs[key] = coerce(value, hints[key], path)
    for name, f in fields.items():
        if name not in kwargs and f.default is _MISSING and f.default_factory is _MISSING:
            raise ConfigError(f"{f'{where}.{name}' if where else name} is missing")
    obj = cls(**kwargs)
    if check:
        check_fields(obj, where)
    return obj


def override(cfg: Any, dotted: dict[str, Any]) -> Any:
    """Return ``cfg`` with fields replaced, keys like ``"scenario.agents"``.

    A string value is command-line text for a field of another type (``"7"`` for an
    int); other values must have the field's type.
    """
    for key, value in dotted.items():
        cfg = _replace_path(cfg, key.split("."), value, key)
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any, full: str, done: str = "") -> Any:
    if not dataclasses.is_dataclass(obj):
        # e.g. scenario.agents.x: scenario.agents is a number, not a table of fields.
        raise ConfigError(f"unknown config key {full!r}: {done!r} is a value, not a table")
    names = {f.name for f in dataclasses.fields(obj)}
    head = parts[0]
    if head not in names:
        raise ConfigError(f"unknown config key {full!r}")
    hint = _field_types(type(obj))[head]
    if len(parts) == 1:
        return dataclasses.replace(
            obj, **{head: coerce(value, hint, full, text=isinstance(value, str))}
        )
    here = f"{done}.{head}" if done else head
    return dataclasses.replace(
        obj, **{head: _replace_path(getattr(obj, head), parts[1:], value, full, here)}
    )


def parse_sets(items: list[str] | None, flag: str = "--set") -> dict[str, str]:
    """``["a.b=1", ...]`` -> ``{"a.b": "1"}`` (ConfigError, one line, for a bad item)."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{flag} takes KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """A nested plain dict of a config dataclass (TOML/JSON-ready)."""
    return dataclasses.asdict(cfg)


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The table of a TOML file; ConfigError (one line) when missing or unreadable."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read {what} {str(path)!r}: {exc}") from None


def dumps_toml(cfg: Any) -> str:
    """The config as TOML text (``None`` fields are omitted)."""

    def clean(d: dict[str, Any]) -> dict[str, Any]:
        return {
            k: clean(v) if isinstance(v, dict) else (list(v) if isinstance(v, tuple) else v)
            for k, v in d.items()
            if v is not None
        }

    return tomli_w.dumps(clean(to_dict(cfg) if dataclasses.is_dataclass(cfg) else cfg))
