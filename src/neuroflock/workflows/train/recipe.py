"""The training recipe: everything that makes a trained model, as one typed config.

A :class:`Recipe` names the data (the CMPC runs ``neuroflock generate`` records, by their
run config), the architecture, the fit, the hazard weighting of the loss and the DAgger
rounds (with the perturbations its rollouts fly). It is read from TOML
(:func:`load_recipe`), overridden field by field (``--set fit.lr=1e-3``, or the flags
``neuroflock train`` generates from these fields), stored whole in every ``model.json``
it trains (``recipe``) and replayed by ``neuroflock train --recipe MODEL|FILE``.
Types, ranges and allowed values are the fields' (:func:`~neuroflock.core.fields.setting`),
checked by the package's one mechanism; :func:`check_recipe` adds the rules across fields.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from neuroflock.core.config import TRAIN_SEED, PerturbConfig, RunConfig, load_config
from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import (
    check_fields,
    dumps_toml,
    from_dict,
    override,
    read_toml,
    setting,
    to_dict,
)
from neuroflock.learning.modelspec import ACTIVATIONS, FILE_ARCHS, MESSAGE_ARCH, PHI_INPUTS

SCHEDULES = ("constant", "cosine")
"""Learning-rate schedules of the fit."""
REENCODINGS = ("", "relative", "absolute", "tokens")
"""Feature encodings a fit may re-encode the data to ('': the data's own)."""
PAPER_CONFIGS = resources.files("neuroflock") / "configs" / "paper"
"""The paper's run configs, by file name (a recipe's ``data.config``)."""


@dataclass(frozen=True)
class DataRecipe:
    """The training data: CMPC runs recorded by ``neuroflock generate``."""

    scenario: str = "basic"
    """Scenario of the data (and of DAgger's rollouts)."""
    config: str = "table1_basic.toml"
    """Run config of the data: a file of the package's configs/paper, or a path."""
    set: tuple[str, ...] = ()
    """Dotted overrides of that config, KEY=VALUE (the teacher's, e.g. scenario.dmin=3.0)."""
    runs: int = setting(100, ge=1)
    """CMPC runs (flocks) recorded."""
    time: float = setting(100.0, gt=0, unit="time units")
    """Time of each run."""
    seed: int = setting(TRAIN_SEED, ge=0)
    """Seed of the runs' initial states (evaluation uses seed 0)."""
    path: str = ""
    """Where the data are read, or generated when absent (empty: runs/data/SCENARIO)."""
    fingerprint: str = ""
    """The data's fingerprint when recorded (Dataset.fingerprint): a replay compares it."""
    encoding: str = setting("", choices=REENCODINGS, flag="encoding")
    """Re-encode the data's features for the fit ('': the data's own; set: tokens)."""


@dataclass(frozen=True)
class ArchRecipe:
    """The network (paper Sec. IV; set: neighbourhood tokens, not the paper's)."""

    arch: str = setting("dnn", choices=FILE_ARCHS)
    """dnn, lstm (the paper's), set (tokens within radius, at most tokens, pooled) or
    message (the set model's tokens plus learned messages, trained by state)."""
    hidden: int = setting(0, ge=0, le=4096)
    """Units per hidden layer; 0: the paper's (DNN 64, 3D DNN 84, LSTM 34; message 64)."""
    layers: int = setting(0, ge=0, le=64)
    """Hidden layers; 0: the paper's (DNN 5, LSTM 2; message: rho's, 2)."""
    activation: str = setting("", choices=("", *ACTIVATIONS))
    """Hidden (DNN) or cell (LSTM) activation; '': the paper's (sigmoid; 3D DNN relu)."""
    window: int = setting(16, ge=1, le=100_000, unit="control steps")
    """LSTM training window W; message with a carry: the consecutive control steps the
    loss unrolls the carry through (1: single states, the carry zero in the loss)."""
    tokens: int = setting(24, ge=1, le=1024)
    """set, message: the most neighbour tokens K an agent sees."""
    radius: float = setting(20.0, gt=0, le=1e6, unit="length")
    """set, message: sensing radius; the 5 nearest are in view beyond it."""
    phi_inputs: str = setting("geo", choices=PHI_INPUTS)
    """set: what phi sees of a token: geo (also distance, inverse-distance vector, radial
    speed, a sum pool) or pv (position and velocity only, the first set models)."""
    rounds: int = setting(2, ge=0, le=64, flag="message-rounds")
    """message: rounds M of message exchange per control step (0: the set view only)."""
    width: int = setting(16, ge=1, le=4096, flag="message-width")
    """message: values W (float32) of each message an agent sends."""
    carry: bool = setting(False, flag="message-carry")
    """message: keep a message state of width W from one control step to the next."""


@dataclass(frozen=True)
class FitRecipe:
    """Supervised learning on the data: Adam, minibatches, early stopping."""

    lr: float = setting(1e-4, gt=0, le=1.0)
    """Adam learning rate (the paper's 1e-4)."""
    lr_schedule: str = setting("constant", choices=SCHEDULES)
    """constant (the paper's) or cosine decay over the epochs to 1% of lr (message:
    over all its steps, the fit's and DAgger's, to 0)."""
    b1: float = setting(0.9, ge=0, lt=1)
    """Adam's first-moment decay."""
    b2: float = setting(0.999, ge=0, lt=1)
    """Adam's second-moment decay."""
    eps: float = setting(1e-8, gt=0, le=1)
    """Adam's epsilon."""
    batch: int = setting(500, ge=1)
    """Minibatch size in (state, action) samples (LSTM: batch // window windows;
    message: batch // n whole flock states of n agents, at least one)."""
    epochs: int = setting(10_000, ge=1)
    """Epoch budget of the first fit (the paper's 10,000)."""
    budget_minutes: float = setting(0.0, ge=0, unit="minutes")
    """Wall-clock budget of each fit; 0: 15 for the DNN and set, 30 for the LSTM."""
    patience: int = setting(100, ge=1, unit="epochs")
    """Stop after this many epochs without a better validation loss."""
    val_fraction: float = setting(0.2, gt=0, lt=1)
    """Fraction of the runs held out for validation (at least one run)."""
    seed: int = setting(0, ge=0)
    """Seed of the split, the initial weights and the shuffles."""
    std_floor: float = setting(1e-3, gt=0, le=1e6)
    """Floor under every normaliser std."""
    eval_chunk: int = setting(8192, ge=1)
    """Samples (windows) per chunk of the validation pass."""
    epoch_steps: int = setting(0, ge=0)
    """Optimiser steps per epoch, minibatches drawn from all the data; 0: one pass."""
    val_max: int = setting(0, ge=0)
    """Validation samples per epoch at most, a seeded subset; 0: all."""
    steps: int = setting(4000, ge=1, le=10_000_000)
    """message: optimiser steps of the first fit (it trains by steps, not epochs)."""


@dataclass(frozen=True)
class HazardRecipe:
    """Loss weights of the states a collision comes from."""

    weight: float = setting(0.0, ge=0, le=1e6, flag="hazard-weight")
    """Samples nearer than radius to an obstacle or the predator count 1 + weight times."""
    radius: float = setting(4.0, gt=0, le=1e6, unit="length", flag="hazard-radius")
    """Distance to a hazard under which weight applies."""
    pair_weight: float = setting(0.0, ge=0, le=1e6, flag="pair-weight")
    """Samples whose nearest neighbour is nearer than pair_radius count 1 + this times."""
    pair_radius: float = setting(3.0, gt=0, le=1e6, unit="length", flag="pair-radius")
    """Nearest-neighbour distance under which pair_weight applies."""


@dataclass(frozen=True)
class DaggerRecipe:
    """DAgger after the fit: roll out the learner, label its states with CMPC, aggregate,
    retrain from the current weights (finished rounds are kept and reused)."""

    rounds: int = setting(0, ge=0, le=10_000, flag="dagger")
    """DAgger rounds (0: behaviour cloning only, the paper's)."""
    runs: int = setting(10, ge=1, le=100_000)
    """Flocks rolled out per round."""
    agents: str = ""
    """Flock size of the rollouts, a multiple of the data's n: N, or NxR,... for R rounds
    at N each (summing to rounds); '': the data's n."""
    epochs: int = setting(0, ge=0)
    """Epoch budget of each retraining; 0: fit.epochs."""
    steps: int = setting(1500, ge=1, le=10_000_000, flag="dagger-steps")
    """message: optimiser steps of each retraining."""
    perturb_every: int = setting(1, ge=1)
    """Only rounds 1, 1+K, ... fly perturbed, the others clean."""
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    """Perturbations the rollouts fly (fields of [perturb]): the learner trains on what
    it sensed, CMPC labels the true state."""


@dataclass(frozen=True)
class Recipe:
    """A whole training recipe (:mod:`neuroflock.workflows.train.recipe`)."""

    data: DataRecipe = field(default_factory=DataRecipe)
    arch: ArchRecipe = field(default_factory=ArchRecipe)
    fit: FitRecipe = field(default_factory=FitRecipe)
    hazard: HazardRecipe = field(default_factory=HazardRecipe)
    dagger: DaggerRecipe = field(default_factory=DaggerRecipe)


SECTIONS: dict[str, str] = {"arch": "", "fit": "", "hazard": "hazard-", "dagger": "dagger-"}
"""Recipe sections with command-line flags, and their flags' prefix (data: --set only)."""


def parse_agents(text: str, rounds: int) -> tuple[int, ...] | int:
    """``dagger.agents``: '' (the data's n: 0), ``N`` (every round) or ``NxR,...``
    (R rounds at N, in order, summing to ``rounds``); ConfigError, one line."""
    if not text:
        return 0
    sizes: list[int] = []
    for item in (t.strip() for t in text.split(",")):
        size, sep, count = item.partition("x")
        try:
            n, r = int(size), int(count) if sep else 1
        except ValueError:
            n = r = 0
        if n < 1 or r < 1:
            raise ConfigError(f"dagger.agents takes N or NxR,NxR,..., got {text!r}")
        sizes += [n] * r
    if "x" not in text and len(sizes) == 1:
        return sizes[0]
    if len(sizes) != rounds:
        raise ConfigError(
            f"dagger.agents {text!r} gives {len(sizes)} rounds, dagger.rounds is {rounds}"
        )
    return tuple(sizes)


@dataclass(frozen=True)
class _PerturbOnly:
    """A one-section config, so messages name a key as ``perturb.X``."""

    perturb: PerturbConfig = field(default_factory=PerturbConfig)


def parse_perturb(text: str) -> PerturbConfig:
    """``FIELD=V,FIELD=V`` -> a checked :class:`PerturbConfig` (ConfigError, one line)."""
    pairs = {}
    for item in (t.strip() for t in text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"a perturbation takes FIELD=V,FIELD=V, got {text!r}")
        pairs[f"perturb.{key.strip()}"] = value.strip()
    q = override(_PerturbOnly(), pairs).perturb
    check_fields(q, "perturb")
    return q


MESSAGE_ONLY = ("arch.rounds", "arch.width", "arch.carry", "fit.steps", "dagger.steps")
"""Recipe fields only the message arch reads."""
MESSAGE_UNREAD = (
    "data.path",
    "data.fingerprint",
    "arch.window",
    "fit.epochs",
    "fit.budget_minutes",
    "fit.patience",
    "fit.val_fraction",
    "fit.eval_chunk",
    "fit.epoch_steps",
    "fit.val_max",
    "hazard.pair_weight",
    "hazard.pair_radius",
    "dagger.agents",
    "dagger.epochs",
    "dagger.perturb_every",
    "dagger.perturb",
)
"""Recipe fields the message arch's trainer (by state: it flies its own flocks, trains
by steps) does not read: given, a mistake."""


def _field(r: Any, dotted: str) -> Any:
    section, name = dotted.split(".")
    return getattr(getattr(r, section), name)


def check_message(r: Recipe) -> None:
    """The rules of the message arch (trained by state, :mod:`.message`); ConfigError."""
    base = Recipe()
    if r.arch.arch != MESSAGE_ARCH:
        own = [k for k in MESSAGE_ONLY if _field(r, k) != _field(base, k)]
        if own:
            raise ConfigError(f"{', '.join(own)}: the message arch's fields; add --arch message")
        return
    # The window is read only to unroll a carry through time.
    skip = ("arch.window",) if r.arch.carry else ()
    unread = [k for k in MESSAGE_UNREAD if k not in skip and _field(r, k) != _field(base, k)]
    if unread:
        raise ConfigError(
            f"{', '.join(unread)}: not read by the message arch (it trains by state on "
            "flocks it flies itself, by steps); leave them out"
        )
    if r.arch.activation not in ("", "relu"):
        raise ConfigError(f"arch message takes relu only, not arch.activation {r.arch.activation}")
    if r.data.encoding not in ("", "tokens"):
        raise ConfigError(f"arch message takes token features, not data.encoding {r.data.encoding}")


def recipe_dict(r: Recipe) -> dict[str, Any]:
    """The recipe as stored in ``model.json``: another arch's without the message
    arch's fields (so its dict, and a fit's identity, stay as before they existed)."""
    out = to_dict(r)
    if r.arch.arch != MESSAGE_ARCH:
        for key in MESSAGE_ONLY:
            section, name = key.split(".")
            out[section].pop(name, None)
    return out


def check_recipe(r: Recipe) -> Recipe:
    """Every field's type, range and allowed value, then the rules across fields;
    ConfigError (one line). Returns ``r``."""
    check_fields(r)
    for item in r.data.set:
        if "=" not in item:
            raise ConfigError(f"data.set takes KEY=VALUE items, got {item!r}")
    if r.dagger.rounds == 0 and r.dagger.agents:
        raise ConfigError("dagger.agents sizes the DAgger rollouts: set dagger.rounds too")
    if r.dagger.rounds == 0 and r.dagger.perturb != PerturbConfig():
        raise ConfigError("dagger.perturb perturbs the DAgger rollouts: set dagger.rounds too")
    parse_agents(r.dagger.agents, r.dagger.rounds)
    if r.arch.arch == "set" and r.data.encoding not in ("", "tokens"):
        raise ConfigError(f"arch set takes token features, not data.encoding {r.data.encoding}")
    if r.arch.arch not in ("set", MESSAGE_ARCH) and r.data.encoding == "tokens":
        raise ConfigError("data.encoding tokens is the set arch's: set arch.arch = set")
    check_message(r)
    return r


def load_recipe(path: str | Path) -> Recipe:
    """A checked recipe from a TOML file (missing fields take the defaults)."""
    return check_recipe(from_dict(Recipe, read_toml(path, "recipe")))


def recipe_from_dict(data: dict[str, Any], where: str = "") -> Recipe:
    """A checked recipe from a nested dict (a ``model.json``'s ``recipe``)."""
    return check_recipe(from_dict(Recipe, data, where))


def recipe_toml(r: Recipe) -> str:
    """The recipe as TOML text, every field named."""
    return dumps_toml(r)


def apply(r: Recipe, dotted: dict[str, Any]) -> Recipe:
    """``r`` with dotted fields replaced (``fit.lr``: command-line text or a value)."""
    return check_recipe(override(r, dotted))


def data_config(r: Recipe, generate: dict[str, Any] | None = None) -> RunConfig:
    """The run config that generates the recipe's data: ``data.config`` (a paper config
    file name or a path; empty: ``generate``, a model's recorded run config) with the
    scenario, ``data.set``, runs, time and seed; controller cmpc."""
    d = r.data
    if d.config:
        res = PAPER_CONFIGS / d.config
        if res.is_file():
            with resources.as_file(res) as path:
                cfg = load_config(path)
        else:
            cfg = load_config(d.config)
    elif generate:
        cfg = from_dict(RunConfig, generate, "data.generate")
    else:
        raise ConfigError("the recipe names no data config (data.config) and none is recorded")
    sets = dict(item.split("=", 1) for item in d.set)
    sets.update(
        {
            "scenario.name": d.scenario,
            "controller": "cmpc",
            "runs": str(d.runs),
            "time": repr(d.time),
            "seed": str(d.seed),
        }
    )
    return override(cfg, sets)


def train_fields(r: Recipe) -> dict[str, Any]:
    """The flat fields of ``workflows.train.config.TrainConfig`` the recipe gives."""
    h = r.hazard
    arch, fit = to_dict(r.arch), to_dict(r.fit)
    for key in MESSAGE_ONLY:  # the message arch's, not TrainConfig's
        section, name = key.split(".")
        {"arch": arch, "fit": fit}.get(section, {}).pop(name, None)
    return {
        **arch,
        **fit,
        "hazard_weight": h.weight,
        "hazard_radius": h.radius,
        "pair_weight": h.pair_weight,
        "pair_radius": h.pair_radius,
    }


def recipe_of_training(training: dict[str, Any], base: Recipe | None = None) -> Recipe:
    """The recipe whose arch, fit and hazard sections are a flat training config
    (a ``TrainConfig``'s fields, a ``model.json``'s ``training``); unknown keys are
    errors, the other sections ``base``'s."""
    base = base or Recipe()
    sections: dict[str, dict[str, Any]] = {"arch": {}, "fit": {}, "hazard": {}}
    rename = {"hazard_weight": "weight", "hazard_radius": "radius"}
    names = {s: {f.name for f in dataclasses.fields(getattr(base, s))} for s in sections}
    for key, value in training.items():
        own = rename.get(key, key)
        where = "hazard" if key in rename else None
        where = where or next((s for s in ("arch", "fit", "hazard") if own in names[s]), None)
        if where is None:
            raise ConfigError(f"unknown config key {key!r} of a training config")
        sections[where][own] = value
    parts = {s: from_dict(type(getattr(base, s)), v, s) for s, v in sections.items()}
    return check_recipe(dataclasses.replace(base, **parts))
