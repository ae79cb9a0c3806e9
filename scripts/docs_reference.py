"""The documentation's generated reference pages: the command line and the config fields.

    python scripts/docs_reference.py cli       # Markdown of every subcommand and flag
    python scripts/docs_reference.py config    # Markdown of every config field
    python scripts/docs_reference.py check     # what has no help text (exit 1 if any)

The site builds these pages at build time (``scripts/mkdocs_hooks.py``), so they are
never stale and nothing generated is committed. The CLI page walks the argparse parser
of :func:`neuroflock.commands.cli.make_parser`, subparsers included; the config page
walks every dataclass defined in :data:`CONFIG_MODULES`, generically: a field's text is
its ``metadata["help"]`` or else the string literal under it in the class body (an
attribute docstring), its unit and range are ``metadata["unit"]`` / ``metadata["range"]``
or else read from that text (``(kg m^2)``, ``[length]``, ``>= 0``, ``in (0, 1]``), and its
default comes from a default-constructed instance of the top-level dataclass (so CMPC's
and DMPC's different defaults both show).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import inspect
import re
import sys
import typing
from collections.abc import Iterator
from typing import Any

from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import field_docs

CONFIG_MODULES: tuple[str, ...] = ("neuroflock.core.config", "neuroflock.workflows.train.config")
"""Modules whose dataclasses are config (their fields are what users set)."""

# --- the command line ----------------------------------------------------------------------


def _subparsers(parser: argparse.ArgumentParser) -> Iterator[tuple[str, str, Any]]:
    """``(name, help, subparser)`` of every subcommand of ``parser``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {c.dest: c.help or "" for c in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name, ""), sub


def _arguments(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)
    ]


def commands(
    parser: argparse.ArgumentParser | None = None, path: tuple[str, ...] = ("neuroflock",)
) -> Iterator[tuple[tuple[str, ...], str, argparse.ArgumentParser]]:
    """``(command path, help, parser)`` of the program and every (nested) subcommand."""
    if parser is None:
        parser = _cli_parser()
    if len(path) == 1:
        yield path, parser.description or "", parser
    for name, help_text, sub in _subparsers(parser):
        yield (*path, name), help_text, sub
        yield from commands(sub, (*path, name))


def _cli_parser() -> argparse.ArgumentParser:
    cli = importlib.import_module("neuroflock.commands.cli")
    return cli.make_parser()


def _expanded_help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    if not action.help or action.help == argparse.SUPPRESS:
        return ""
    return parser._get_formatter()._expand_help(action)


def _flag(action: argparse.Action) -> str:
    if action.option_strings:
        names = ", ".join(f"`{o}`" for o in action.option_strings)
        if action.nargs == 0:
            return names
        metavar = action.metavar or (action.dest.upper() if action.choices is None else None)
        if action.choices is not None and metavar is None:
            metavar = "{" + ",".join(map(str, action.choices)) + "}"
        return f"{names} `{metavar}`"
    return f"`{action.metavar or action.dest}`"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def cli_markdown() -> str:
    """The CLI reference page: every subcommand's usage and a table of its arguments."""
    out = [
        "# Command line",
        "",
        "Generated from the argparse parser of `neuroflock.commands.cli` when the site is "
        "built: each subcommand's usage and every argument with its help text. "
        "`neuroflock COMMAND --help` prints the same.",
        "",
    ]
    for path, help_text, parser in commands():
        depth = min(len(path), 3)
        out += [f"{'#' * (depth + 1)} `{' '.join(path)}`", ""]
        if help_text:
            out += [_cell(help_text), ""]
        usage = parser.format_usage().strip().removeprefix("usage: ")
        out += ["```text", usage, "```", ""]
        args = _arguments(parser)
        if args:
            out += ["| argument | default | help |", "|---|---|---|"]
            for a in args:
                default = "" if a.default in (None, argparse.SUPPRESS, False) else a.default
                if a.required and a.option_strings:
                    default = "required"
                out.append(
                    f"| {_flag(a)} | {_cell(default)} | {_cell(_expanded_help(parser, a))} |"
                )
            out.append("")
    return "\n".join(out)


def cli_missing_help() -> list[str]:
    """``neuroflock CMD FLAG`` for every subcommand or argument without help text."""
    missing = []
    for path, help_text, parser in commands():
        if len(path) > 1 and not help_text:
            missing.append(" ".join(path))
        for a in _arguments(parser):
            if not _expanded_help(parser, a).strip():
                missing.append(
                    " ".join([*path, a.option_strings[0] if a.option_strings else a.dest])
                )
    return missing


# --- config fields -------------------------------------------------------------------------

UNIT_WORDS = (
    r"kg|m|s|N|rad|deg|degrees|length|lengths|time|times|unit|units|samples|steps|"
    r"control|step|agents|minutes|seconds|Hz|1"
)
_UNIT = re.compile(rf"^(?:(?:{UNIT_WORDS})(?:\^-?\d)?|[/ *^\d.-])+$")
_GROUP = re.compile(r"\(([^()]*)\)|\[([^\[\]]*)\]")
_RANGE = re.compile(
    r"(?:\bin\s*[\[(]\s*[-\w.+]+\s*,\s*[-\w.+]+\s*[\])])|(?:(?:>=|<=|>|<)\s*-?\d[\d.e+-]*)"
)


def unit_of(text: str) -> str:
    """The unit a field's text states in brackets or parentheses (first part before a
    comma or semicolon), '' if none: ``(kg m^2)`` -> ``kg m^2``, ``[length]`` -> ``length``."""
    for m in _GROUP.finditer(text):
        part = re.split(r"[,;]", m.group(1) if m.group(1) is not None else m.group(2))[0]
        part = part.strip()
        if part and any(c.isalpha() for c in part) and _UNIT.match(part):
            return part
    return ""


def range_of(text: str) -> str:
    """The range a field's text states (``>= 0``, ``in (0, 1]``, ``> 0``), '' if none."""
    found = [" ".join(m.group(0).split()) for m in _RANGE.finditer(text)]
    return "; ".join(dict.fromkeys(found))


@dataclasses.dataclass(frozen=True)
class FieldDoc:
    """One documented config field."""

    path: str
    """Dotted TOML path (``scenario.agents``), or ``Class.field`` outside a run config."""
    type: str
    default: Any
    unit: str
    range: str
    help: str


def _config_classes() -> list[type]:
    classes = []
    for name in CONFIG_MODULES:
        module = importlib.import_module(name)
        for obj in vars(module).values():
            if (
                inspect.isclass(obj)
                and dataclasses.is_dataclass(obj)
                and obj.__module__ == module.__name__
            ):
                classes.append(obj)
    return classes


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except (NameError, TypeError):
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _type_name(t: Any) -> str:
    return t.__name__ if isinstance(t, type) else str(t).replace("typing.", "")


def _default_instance(cls: type) -> Any:
    try:
        return cls()
    except TypeError:  # a dataclass with required fields: field defaults only
        return None


@functools.cache
def _validators(cls: type) -> list[Any]:
    """Functions of the config modules whose first parameter is annotated ``cls``: the
    checks (``validate``, ``check_train_config``) that state each field's range."""
    found = []
    for name in CONFIG_MODULES:
        for fn in vars(importlib.import_module(name)).values():
            if inspect.isfunction(fn) and fn.__module__ == name:
                params = list(inspect.signature(fn).parameters.values())
                ann = params[0].annotation if params else None
                if ann is cls or ann == cls.__name__:
                    found.append(fn)
    return found


def _replace_path(inst: Any, path: list[str], value: Any) -> Any:
    if len(path) == 1:
        return dataclasses.replace(inst, **{path[0]: value})
    inner = _replace_path(getattr(inst, path[0]), path[1:], value)
    return dataclasses.replace(inst, **{path[0]: inner})


PROBES: dict[type, tuple[Any, ...]] = {
    int: (-1, 10**9),
    float: (-1.0, 1e20),
    str: ("\x01?",),
}
"""Values each numeric or string field is tried with to read its range from the checks."""


def probed_range(root: Any, path: str, typ: type) -> str:
    """What the checks of ``root``'s class say when ``path`` takes an out-of-range
    value: each message that names the field, cut to its rule (``must be in (0, 1]``)."""
    said: list[str] = []
    names = {path, path.rsplit(".", 1)[-1].replace("_", " ")} if "." not in path else {path}
    for value in PROBES.get(typ, ()):
        try:
            probe = _replace_path(root, path.split("."), value)
        except (TypeError, ValueError):
            continue
        for check in _validators(type(root)):
            try:
                check(probe)
            except ConfigError as exc:
                msg = str(exc)
                if "must" in msg and any(
                    re.search(rf"(?<![\w.]){re.escape(n)}(?![\w])", msg) for n in names
                ):
                    rule = re.sub(r",? got .*$", "", msg)
                    rule = rule[rule.find("must") :].removeprefix("must ").removeprefix("be ")
                    said.append(rule.strip())
                break
    return "; ".join(dict.fromkeys(said))


@contextlib.contextmanager
def _cached_type_hints() -> Iterator[None]:
    """While probing: the config module's per-call type-hint lookup, cached (the checks
    resolve every dataclass's hints on each call, most of the probing's time)."""
    module = importlib.import_module(CONFIG_MODULES[0])
    original = getattr(module, "_field_types", None)
    if original is None:
        yield
        return
    module._field_types = functools.cache(original)
    try:
        yield
    finally:
        module._field_types = original


@functools.cache
def config_fields() -> dict[str, list[FieldDoc]]:
    """Section title -> its fields, for every config dataclass. A top-level dataclass
    (one no other config dataclass holds) is a section; its nested dataclasses are
    sections named by their dotted path."""
    classes = _config_classes()
    nested = {h for c in classes for h in _hints(c).values() if inspect.isclass(h) and h in classes}
    sections: dict[str, list[FieldDoc]] = {}
    with _cached_type_hints():
        for cls in classes:
            if cls not in nested:
                root = _default_instance(cls)
                _walk(cls, root, "", cls.__name__, sections, root)
    return sections


def _walk(cls: type, inst: Any, prefix: str, title: str, sections: dict, root: Any) -> None:
    docs, hints = field_docs(cls), _hints(cls)
    rows = sections.setdefault(title, [])
    later = []
    for f in dataclasses.fields(cls):
        typ = hints.get(f.name, f.type)
        value = getattr(inst, f.name) if inst is not None else f.default
        path = f"{prefix}{f.name}"
        help_text = str(f.metadata.get("help", "") or docs.get(f.name, ""))
        if inspect.isclass(typ) and dataclasses.is_dataclass(typ):
            later.append((typ, value, path))
            continue
        if value is dataclasses.MISSING:
            value = "required"
        rows.append(
            FieldDoc(
                path=path,
                type=_type_name(typ),
                default=value,
                unit=str(f.metadata.get("unit", "") or unit_of(help_text)),
                range=str(
                    f.metadata.get("range", "")
                    or (probed_range(root, path, typ) if root is not None else "")
                    or range_of(help_text)
                ),
                help=help_text,
            )
        )
    # A nested dataclass is a section of its own, titled by its TOML table: [plant.quad].
    for typ, value, path in later:
        _walk(typ, value, f"{path}.", f"[{path}]", sections, root)


def _fmt_default(value: Any) -> str:
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, float):
        return f"`{value:g}`"
    return f"`{value}`"


def config_markdown() -> str:
    """The config reference page: a table per section (unit, default, range, meaning)."""
    out = [
        "# Config fields",
        "",
        "Generated from the config dataclasses (`"
        + "`, `".join(CONFIG_MODULES)
        + "`) when the site is built. A run's `config.toml` has one table per section "
        "below (`[scenario]`, `[plant]`, ...); `--set SECTION.FIELD=VALUE` overrides one "
        "field on the command line. Units are the simulation's: lengths and times in the "
        "paper's units (one time unit is one second for the quadrotor, lengths then in "
        "metres). A range the text does not state is checked as the meaning says (a count "
        "is at least 1, a weight at least 0); every value is checked for its type and "
        "finiteness before a run starts.",
        "",
    ]
    for title, rows in config_fields().items():
        if not rows:
            continue
        out += [f"## `{title}`", "", "| field | type | default | unit | range | meaning |"]
        out.append("|---|---|---|---|---|---|")
        for r in rows:
            out.append(
                f"| `{r.path}` | {r.type} | {_cell(_fmt_default(r.default))} | {_cell(r.unit)} "
                f"| {_cell(r.range)} | {_cell(r.help)} |"
            )
        out.append("")
    return "\n".join(out)


def config_missing_help() -> list[str]:
    """Every config field without help text."""
    return [r.path for rows in config_fields().values() for r in rows if not r.help.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("cli", "config", "check"), help="page to print, or check")
    args = ap.parse_args(argv)
    if args.what == "cli":
        print(cli_markdown())
    elif args.what == "config":
        print(config_markdown())
    else:
        missing = cli_missing_help() + config_missing_help()
        for m in missing:
            print(f"no help text: {m}")
        return 1 if missing else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
