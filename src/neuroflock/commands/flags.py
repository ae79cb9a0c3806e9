"""Command-line flags generated from config dataclass fields: name, metavar, allowed
values and help (the field's docstring, unit, range and default), so no help string
repeats a default by hand and no flag can drift from its field."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any

from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import field_help, range_text

_METAVARS = {int: "N", float: "X", str: "TEXT", bool: "true|false"}


def _default_text(value: Any) -> str:
    if isinstance(value, str):
        return repr(value) if value == "" else value
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "none"
    if dataclasses.is_dataclass(value):
        return "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def field_flag_help(cls: type, f: dataclasses.Field, default: Any) -> str:
    """The help of field ``f`` of ``cls``: docstring, unit, range, default."""
    text = field_help(cls).get(f.name, "").rstrip(".")
    bits = [b for b in (f.metadata.get("unit", ""), range_text(f)) if b]
    bits.append(f"default {_default_text(default)}")
    return f"{text} ({'; '.join(bits)})".replace("%", "%%")


def add_field_flags(p: argparse.ArgumentParser, config: Any, sections: dict[str, str]) -> None:
    """One flag per field of each section of the config dataclass instance ``config``:
    ``--PREFIX-NAME`` (or the field's ``flag``), default None (the config keeps its
    defaults), dest ``SECTION.NAME``. A nested dataclass field (a perturbation table)
    takes ``FIELD=V,...``."""
    for section, prefix in sections.items():
        part = getattr(config, section)
        cls = type(part)
        hints = typing.get_type_hints(cls)
        group = p.add_argument_group(f"[{section}]")
        for f in dataclasses.fields(cls):
            flag = f.metadata.get("flag") or prefix + f.name.replace("_", "-")
            default = getattr(part, f.name)
            kw: dict[str, Any] = {
                "dest": f"{section}.{f.name}",
                "default": None,
                "help": field_flag_help(cls, f, default),
            }
            if dataclasses.is_dataclass(hints[f.name]):
                kw["metavar"] = "FIELD=V,..."
            elif f.metadata.get("choices"):
                kw["choices"] = f.metadata["choices"]
            else:
                kw["metavar"] = _METAVARS.get(hints[f.name], "V,...")
            group.add_argument(f"--{flag}", **kw)


def given_fields(args: argparse.Namespace, config: Any) -> dict[str, str]:
    """The dotted overrides of the generated flags given on the command line; a table
    flag's ``FIELD=V,...`` becomes ``SECTION.NAME.FIELD`` entries."""
    out: dict[str, str] = {}
    for dest, value in vars(args).items():
        if "." not in dest or value is None:
            continue
        section, name = dest.split(".", 1)
        if dataclasses.is_dataclass(getattr(getattr(config, section), name)):
            for item in (t.strip() for t in value.split(",")):
                key, sep, v = item.partition("=")
                if not sep or not key.strip():
                    raise ConfigError(f"{dest} takes FIELD=V,FIELD=V, got {value!r}")
                out[f"{dest}.{key.strip()}"] = v.strip()
        else:
            out[dest] = value
    return out
