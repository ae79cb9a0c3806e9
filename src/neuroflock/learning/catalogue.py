"""The model catalogue: what ships, what each model is, and which one to use.

Every shipped model folder (``learning/shipped/NAME``) is one :class:`Entry`; an
ensemble is an entry of its own whose ``members`` are shipped models, flown as one
controller (``dnc:A+B+C``, the mean of the members' accelerations). Names say what a
model is, never when it was made:

- a model: ``SCENARIO-ARCH[-VARIANT]`` (``basic-set``, ``basic-dnn-robust``);
- an ensemble: the same form (``obstacles-set``); its members are
  ``ENSEMBLE-seedK``, K the training seed (``fit.seed`` of the member's recipe).

Each scenario has one recommended entry (``neuroflock simulate SCEN --controller dnc``
without ``--model`` flies it) and one paper-style model (the paper's architecture, what
the reproduction checks the paper's claims with). Old names that a rename retired
resolve through :data:`ALIASES`. Plain data: no file is read here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from neuroflock.core.errors import ConfigError

SCENARIOS = ("basic", "basic3d", "collision", "obstacles", "predator")
"""Scenarios with shipped models (basic3d: the 3D basic flock, the paper's Fig. 5)."""
ARCHS = ("dnn", "lstm", "set", "message")
"""Architectures a catalogue name may say (``message``: the message-passing controller,
docs/message_passing.md)."""
NAME = re.compile(rf"^({'|'.join(SCENARIOS)})-({'|'.join(ARCHS)})(-[a-z][a-z0-9]*)?$")
"""A model's or an ensemble's name: SCENARIO-ARCH[-VARIANT]."""
MEMBER = re.compile(r"^(?P<ensemble>.+)-seed(?P<seed>[0-9]+)$")
"""An ensemble member's name: ENSEMBLE-seedK."""


@dataclass(frozen=True)
class Entry:
    """One catalogue entry: a shipped model, or an ensemble of shipped models."""

    name: str
    scenario: str
    role: str
    """paper (the paper's architecture), set (the set architecture), variant, member."""
    about: str
    """One line: what the model is and what it is for."""
    members: tuple[str, ...] = ()
    """An ensemble's members, in the order their accelerations are summed."""
    held_out: tuple[tuple[str, float], ...] = ()
    """An ensemble's held-out figures (a model's are in its model.json ``held_out``):
    model.json's keys, from the evaluation ``held_out_source`` names."""
    held_out_source: str = ""

    @property
    def is_ensemble(self) -> bool:
        """Whether the entry flies several shipped models as one controller."""
        return bool(self.members)


def _members(ensemble: str, seeds: tuple[int, ...]) -> tuple[str, ...]:
    return tuple(f"{ensemble}-seed{k}" for k in seeds)


def _seed_members(ensemble: str, scenario: str, seeds: tuple[int, ...]) -> list[Entry]:
    return [
        Entry(m, scenario, "member", f"training seed {k} of the {ensemble} ensemble")
        for m, k in zip(_members(ensemble, seeds), seeds, strict=True)
    ]


ENTRIES: tuple[Entry, ...] = (
    Entry("basic-dnn", "basic", "paper", "the paper's DNN (Sec. IV), its Table I row"),
    Entry("basic-lstm", "basic", "paper", "the paper's LSTM (Sec. IV), its Table I row"),
    Entry(
        "basic-dnn-robust",
        "basic",
        "variant",
        "the paper's DNN with DAgger under sensing noise, delay and dropout",
    ),
    Entry("basic-set", "basic", "set", "set model: 24 neighbour tokens within 20"),
    Entry(
        "basic-message",
        "basic",
        "variant",
        "message passing: 2 rounds of 16 values between sensed neighbours, 24 tokens within 20",
    ),
    Entry("basic3d-dnn", "basic3d", "paper", "the paper's 3D DNN (Fig. 5)"),
    Entry("basic3d-set", "basic3d", "set", "set model in 3D: neighbour tokens, pooled"),
    Entry("collision-dnn", "collision", "paper", "the paper's DNN, its Table II row"),
    Entry("collision-lstm", "collision", "paper", "the paper's LSTM, its Table II row"),
    Entry("collision-set", "collision", "set", "set model: 24 neighbour tokens within 20"),
    Entry("obstacles-dnn", "obstacles", "paper", "the paper's DNN, its Table III row"),
    Entry(
        "obstacles-set",
        "obstacles",
        "set",
        "ensemble of three set models (training seeds 0, 1, 2), hazard-weighted loss",
        _members("obstacles-set", (0, 1, 2)),
        (
            ("diameter", 23.74),
            ("cmpc_diameter", 21.88),
            ("ic_rate", 0.0009),
            ("cmpc_ic_rate", 0.0005),
            ("oc_rate", 0.0010),
            ("cmpc_oc_rate", 0.0023),
            ("runs", 100),
            ("seed", 0),
        ),
        "docs/results.md, the three seeds as one ensemble: neuroflock evaluate obstacles "
        "--config table3_obstacles.toml --controllers dnc:obstacles-set --runs 100 --seed 0",
    ),
    *_seed_members("obstacles-set", "obstacles", (0, 1, 2)),
    Entry("predator-dnn", "predator", "paper", "the paper's DNN, its Table III row"),
    Entry(
        "predator-set",
        "predator",
        "set",
        "ensemble of three set models (training seeds 0, 1, 2), hazard-weighted loss",
        _members("predator-set", (0, 1, 2)),
        (
            ("diameter", 36.27),
            ("cmpc_diameter", 26.43),
            ("ic_rate", 0.0008),
            ("cmpc_ic_rate", 0.0),
            ("pc_rate", 0.0026),
            ("cmpc_pc_rate", 0.0064),
            ("runs", 100),
            ("seed", 0),
        ),
        "docs/results.md, the three seeds as one ensemble: neuroflock evaluate predator "
        "--config table3_predator.toml --controllers dnc:predator-set --runs 100 --seed 0",
    ),
    *_seed_members("predator-set", "predator", (0, 1, 2)),
    Entry(
        "predator-message",
        "predator",
        "variant",
        "message passing: 2 rounds of 16 values between sensed neighbours and a carried "
        "state trained through time, 24 tokens within 20, CMPC teacher margins 6/3",
    ),
)
"""Every entry, models and ensembles."""

RECOMMENDED: dict[str, str] = {
    # The set models: at 30 agents each is within 0.4% of CMPC's diameter (basic3d 2.5%
    # below it) with no collision on the held-out runs, where the paper-style DNNs are
    # 7-8% above CMPC (basic3d 28%, with split flocks).
    "basic": "basic-set",
    "basic3d": "basic3d-set",
    "collision": "collision-set",
    # The seed ensembles: on the held-out runs they meet the obstacle (OC, IC) and the
    # predator (PC, IC) lines that no single seed meets (docs/results.md), for 1.3x the
    # control step's time.
    "obstacles": "obstacles-set",
    "predator": "predator-set",
}
"""The entry to use, per scenario (and so per dimension: basic3d is the 3D one)."""

PAPER: dict[str, str] = {
    "basic": "basic-dnn",
    "basic3d": "basic3d-dnn",
    "collision": "collision-dnn",
    "obstacles": "obstacles-dnn",
    "predator": "predator-dnn",
}
"""The paper-style model per scenario: the paper's DNN, what the reproduction checks."""

ALIASES: dict[str, str] = {
    "obstacles-set-s0": "obstacles-set-seed0",
    "obstacles-set-s1": "obstacles-set-seed1",
    "predator-set-s1": "predator-set-seed1",
    "predator-set-s2": "predator-set-seed2",
}
"""Retired names of shipped models -> their names now. (``obstacles-set`` and
``predator-set`` once named a single seed, 2 and 0; they name the ensembles now.)"""

BY_NAME: dict[str, Entry] = {e.name: e for e in ENTRIES}


def canonical(name: str) -> str:
    """``name`` with a retired name replaced by today's (any other name unchanged)."""
    return ALIASES.get(name, name)


def entry(name: str) -> Entry | None:
    """The catalogue entry of ``name`` (or of the name it was retired for), or None."""
    return BY_NAME.get(canonical(name))


def ensemble_members(name: str) -> tuple[str, ...]:
    """An ensemble entry's members; () for anything else."""
    e = entry(name)
    return e.members if e is not None else ()


def recommended(scenario: str) -> str:
    """The recommended entry of ``scenario``; ConfigError (one line) when none ships."""
    try:
        return RECOMMENDED[scenario]
    except KeyError:
        have = ", ".join(sorted(RECOMMENDED))
        raise ConfigError(
            f"no recommended model for scenario {scenario!r} (shipped for: {have}): "
            "pass --model MODEL"
        ) from None


def name_problem(e: Entry) -> str:
    """Why ``e``'s name breaks the convention ('' when it follows it)."""
    if e.role == "member":
        m = MEMBER.match(e.name)
        if m is None:
            return f"{e.name}: an ensemble member is named ENSEMBLE-seedK"
        owner = BY_NAME.get(m["ensemble"])
        if owner is None or e.name not in owner.members:
            return f"{e.name}: no ensemble {m['ensemble']!r} lists it as a member"
        return ""
    m = NAME.match(e.name)
    if m is None:
        return f"{e.name}: a model is named SCENARIO-ARCH[-VARIANT]"
    if m[1] != e.scenario:
        return f"{e.name}: the name says scenario {m[1]}, the entry {e.scenario}"
    return ""
