"""Flags that cannot act together: one rule, an error naming both, never a silent drop.

Some subcommands have modes chosen by a flag (``evaluate --sizes``, ``--sweep``,
``--compare-plants``; ``reproduce --plan``; ``generate --ray ADDRESS``), and some flags
act only in some of them (``--mpc-max-agents`` only in a size sweep, ``--no-animation``
only in the one-table evaluation). :data:`MODES` declares, per subcommand, its mode
flags (at most one of them may be given) and, for every other flag, the modes it acts
in; :func:`check_flags` refuses a command line that gives a flag outside them, naming
both flags. ``tests/test_cli.py`` walks every declared subcommand's flags pairwise, and
fails when a subcommand has a flag its declaration does not classify, so a new flag
cannot be ignored unnoticed.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from neuroflock.core.errors import ConfigError

DEFAULT = ""
"""The mode of a command line that gives none of its subcommand's mode flags."""


@dataclass(frozen=True)
class Modes:
    """A subcommand's modes and where each of its flags acts.

    ``modes``: the mode flags, mutually exclusive; a mode may also be ``FLAG=VALUE``
    (that flag given that value: ``--ray=local``), which takes precedence over ``FLAG``.
    ``only``: flag -> the modes it acts in (:data:`DEFAULT` for no mode flag).
    ``everywhere``: the flags that act in every mode. Every option of the subcommand is
    in exactly one of the three (help excepted).
    """

    modes: tuple[str, ...] = ()
    only: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    everywhere: frozenset[str] = frozenset()

    def classified(self) -> set[str]:
        """Every flag this declaration names."""
        mode_flags = {m.split("=", 1)[0] for m in self.modes}
        return mode_flags | set(self.only) | set(self.everywhere)


RUN_FLAGS = frozenset(
    {
        "--config",
        "--controller",
        "--model",
        "--agents",
        "--obstacles",
        "--runs",
        "--time",
        "--seed",
        "--dt",
        "--vmax",
        "--amax",
        "--plant",
        "--safety",
        "--scenario-module",
        "--set",
    }
)
"""The run flags every run-taking subcommand shares (commands.common.add_run_flags)."""
_SWEEPS = ("--sizes", "--sweep", "--compare-plants")

MODES: dict[str, Modes] = {
    "evaluate": Modes(
        modes=_SWEEPS,
        only={
            # A size sweep sets the flock size per point, a plant comparison the plant.
            "--agents": (DEFAULT, "--sweep", "--compare-plants"),
            "--plant": (DEFAULT, "--sizes", "--sweep"),
            "--mpc-max-agents": ("--sizes",),
            "--no-animation": (DEFAULT,),  # only the one-table evaluation animates
        },
        everywhere=(RUN_FLAGS - {"--agents", "--plant"}) | {"--controllers", "--out", "--quiet"},
    ),
    "reproduce": Modes(
        modes=("--plan",),
        # --plan prints times on 1-8 workers and Ray nodes itself and runs nothing.
        only={"--workers": (DEFAULT,), "--ray": (DEFAULT,)},
        everywhere=frozenset({"--profile", "--out", "--only", "--train-seeds"}),
    ),
    "generate": Modes(
        modes=("--ray", "--ray=local"),
        # A remote cluster brings its own CPUs; --workers sizes the local pool or
        # a local Ray instance only.
        only={"--workers": (DEFAULT, "--ray=local")},
        everywhere=RUN_FLAGS | {"--out", "--chunk-runs", "--encoding", "--neighbors", "--quiet"},
    ),
}
"""Per subcommand, its modes; subcommands not named here have one mode."""


def given_flags(parser: argparse.ArgumentParser, argv: Sequence[str]) -> dict[str, str | None]:
    """The options ``argv`` gives, by their long name, with the value given (or None).

    Abbreviations resolve as argparse resolves them; tokens after ``--`` are values.
    """
    known = parser._option_string_actions  # argparse's own table of option strings
    found: dict[str, str | None] = {}
    tokens = list(argv)
    for i, tok in enumerate(tokens):
        if tok == "--":
            break
        if not tok.startswith("--"):
            continue
        name, eq, value = tok.partition("=")
        matches = [o for o in known if o == name] or [o for o in known if o.startswith(name)]
        actions = {id(known[o]): known[o] for o in matches}
        if len(actions) != 1:
            continue  # argparse has already refused an unknown or ambiguous option
        action = next(iter(actions.values()))
        long = max(action.option_strings, key=len)
        if not eq and action.nargs != 0 and i + 1 < len(tokens):
            value = tokens[i + 1]
        found[long] = value if (eq or action.nargs != 0) else None
    return found


def _mode_of(modes: Modes, given: Mapping[str, str | None]) -> tuple[str, str]:
    """``(mode, the flag that chose it)``; ConfigError when two mode flags are given."""
    chosen: list[tuple[str, str]] = []
    for flag in dict.fromkeys(m.split("=", 1)[0] for m in modes.modes):
        if flag in given:
            valued = f"{flag}={given[flag]}"
            chosen.append((valued if valued in modes.modes else flag, flag))
    if len(chosen) > 1:
        (_, a), (_, b) = chosen[:2]
        raise ConfigError(f"{a} and {b} cannot be given together: each chooses what runs")
    return chosen[0] if chosen else (DEFAULT, "")


def check_flags(command: str, parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """ConfigError naming both flags when ``argv`` gives a flag that does not act in
    the mode its other flags choose (:data:`MODES`); nothing for other subcommands."""
    modes = MODES.get(command)
    if modes is None:
        return
    given = given_flags(parser, argv)
    mode, chooser = _mode_of(modes, given)
    for flag in given:
        acts = modes.only.get(flag)
        if acts is None or mode in acts:
            continue
        if mode == DEFAULT:
            need = " or ".join(m.replace("=", " ") for m in acts)
            raise ConfigError(f"{flag} acts only with {need}; it would be ignored here")
        shown = mode.replace("=", " ") if "=" in mode else chooser
        raise ConfigError(f"{flag} has no effect with {shown}: give one or the other")
