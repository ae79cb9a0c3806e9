"""Reproduce profiles: how far a reproduction scales the paper's experiment.

A profile is ``neuroflock/configs/profiles/NAME.toml`` (read through
:mod:`importlib.resources`, so it works from an installed wheel); the evaluation
configs it scales are ``neuroflock/configs/paper/*.toml``, one per table or figure.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from neuroflock.core.config import RunConfig, from_dict, load_config, override
from neuroflock.core.errors import ConfigError
from neuroflock.learning.modelio import PAPER_ARCHS
from neuroflock.learning.modelspec import FILE_ARCHS
from neuroflock.workflows.robustness import parse_sweep
from neuroflock.workflows.train.config import TrainConfig, check_train_config

CONFIGS: Traversable = resources.files("neuroflock") / "configs"
"""The package's config data (a folder in a checkout and in an installed wheel)."""
CONFIG_DIR: Traversable = CONFIGS / "paper"
"""The per-table run configs."""
PROFILE_DIR: Traversable = CONFIGS / "profiles"
"""One TOML per profile."""
CHAIN_RUNS = 10
"""Evaluation runs of the chain check's model (it shows the chain runs, nothing more)."""


# Set per model by the profile's per-architecture fields, so [train] may not set them.
_PER_MODEL = ("arch", "seed", "epochs", "budget_minutes")
_BUDGET_KEYS = ("minutes", "epochs", "dagger_rounds", "dagger_epochs")
"""Per architecture ``ARCH_KEY``: the Profile fields of :meth:`Profile.budget`, in order."""
BUDGET_FIELDS = tuple(f"{arch}_{key}" for arch in PAPER_ARCHS for key in _BUDGET_KEYS)
"""The Profile fields that ``[scenario_budget]`` may set per scenario."""


@dataclass(frozen=True)
class Profile:
    """How far a reproduction scales the paper's experiment.

    The values live in ``configs/profiles/NAME.toml`` (:func:`load_profile`); the
    fields are documented there, beside the numbers.
    """

    name: str
    description: str
    """What the profile runs and what its results mean, in words (the report's header
    adds the numbers, :func:`profile_summary`)."""
    scenarios: tuple[str, ...]
    """Scenarios trained and evaluated, in order (generalisation follows its scenario)."""
    evaluations: dict[str, tuple[str, str]]
    """Evaluation key -> (config file in ``configs/paper``, scenario trained on)."""
    baselines: tuple[str, ...]
    """Controllers evaluated beside the DNCs."""
    timed_evaluations: tuple[str, ...]
    """Evaluations whose step times make the report's timing table."""
    filtered_evaluations: tuple[str, ...]
    """Evaluations where every baseline and DNC (ensembles aside) also flies behind the
    safety filter, as ``NAME@cbf`` rows (Table III's filtered rows, docs/safety.md)."""
    sizes_evaluation: str
    sizes: tuple[int, ...]
    """Flock sizes of the size sweep of ``sizes_evaluation`` (empty: none)."""
    robustness_evaluation: str
    robustness_sweeps: tuple[str, ...]
    """Perturbation sweeps (``KIND=L1,L2,...``, docs/robustness.md) of the baselines and
    DNCs of ``robustness_evaluation`` (empty: none), into one folder."""
    robustness_runs: int
    """Runs per (level, controller) of the robustness sweeps."""
    animate: bool
    data_runs: int
    """CMPC training runs per scenario."""
    data_time: float
    """Time units per training run."""
    chunk_runs: int
    data3d_runs: int
    data3d_time: float
    eval_runs: int
    """Evaluation runs per controller (never below 10)."""
    eval_time: float
    fig5_config: str
    fig5_runs: int
    fig5_time: float
    train_seeds: int
    """Models per (scenario, architecture) for ``seeded_scenarios`` (others: one)."""
    seeded_scenarios: tuple[str, ...]
    lstm_scenarios: tuple[str, ...]
    dnn_minutes: float
    """Wall-clock budget of each DNN fit (the first and every DAgger retraining)."""
    dnn_epochs: int
    """Epoch budget of the DNN's first fit."""
    dnn_dagger_rounds: int
    """DAgger rounds after the first fit (0: plain behaviour cloning, as the paper)."""
    dnn_dagger_epochs: int
    """Epoch budget of each DAgger retraining."""
    lstm_minutes: float
    lstm_epochs: int
    lstm_dagger_rounds: int
    lstm_dagger_epochs: int
    dagger_runs: int
    """New flocks rolled out by the learner and labelled by CMPC per round."""
    train: TrainConfig
    """TrainConfig with the profile's ``[train]`` overrides (shared by every model)."""
    scenario_train: dict[str, dict[str, Any]]
    """Per scenario, TrainConfig fields that differ for its models from ``train``
    (``[scenario_train]``: hazard weighting for obstacles and predator)."""
    scenario_budget: dict[str, dict[str, Any]]
    """Per scenario (``basic3d`` for the 3D model), budget fields of this profile
    (:data:`BUDGET_FIELDS`, e.g. ``dnn_dagger_rounds``) that differ for its models
    (``[scenario_budget]``: fewer rounds where CMPC's labels cost more)."""
    teacher: dict[str, dict[str, Any]]
    """Per scenario, dotted RunConfig fields of the CMPC that labels its training data
    and DAgger rounds (``[teacher]``, e.g. a safety margin ``scenario.dmin``); the
    evaluation keeps its own config, so its metrics are the paper's."""
    shipped: bool
    """Evaluate the models that ship with the package (``neuroflock models``) instead of
    training them; a scenario with no shipped model trains its own at this profile's
    budgets."""
    shipped_archs: tuple[str, ...]
    """With ``shipped``: architectures whose every shipped catalogue entry (variants
    included, ensemble members aside) also flies in its scenario's table, beside the
    paper-style and recommended models (e.g. ``message``, docs/message_passing.md)."""
    chain_check: bool
    """Also train one small basic DNN end to end (data, fit, DAgger) and evaluate it, to
    show that the chain runs; reported apart from the paper's claims."""
    workers: int
    """Local processes by default (``--workers``): data generation, and the models and
    untimed evaluations side by side, one XLA thread each."""

    def train_for(self, scenario: str) -> TrainConfig:
        """``train`` with ``scenario``'s ``[scenario_train]`` fields."""
        return dataclasses.replace(self.train, **self.scenario_train.get(scenario, {}))

    def teacher_config(self, scenario: str, cfg: RunConfig) -> RunConfig:
        """``cfg`` (a training-data config) with ``scenario``'s ``[teacher]`` fields."""
        return override(cfg, self.teacher.get(scenario, {}))

    def budget(self, arch: str, scenario: str = "") -> tuple[float, int, int, int]:
        """``(minutes per fit, first-fit epochs, DAgger rounds, epochs per retraining)``
        of ``arch``, with ``scenario``'s ``[scenario_budget]`` fields where it sets them."""
        own = self.scenario_budget.get(scenario, {})
        return tuple(  # type: ignore[return-value]
            own.get(f"{arch}_{key}", getattr(self, f"{arch}_{key}")) for key in _BUDGET_KEYS
        )


def profile_names() -> list[str]:
    """The profiles shipped with the package (``configs/profiles/*.toml``)."""
    return sorted(
        p.name[: -len(".toml")] for p in PROFILE_DIR.iterdir() if p.name.endswith(".toml")
    )


def _profile_table(name: str, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    """The TOML table of profile ``name`` with its ``extends`` chain merged in."""
    res = PROFILE_DIR / f"{name}.toml"
    if not res.is_file():
        raise ConfigError(f"unknown profile {name!r} (known: {', '.join(profile_names())})")
    try:
        data = tomllib.loads(res.read_text())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read profile {name!r}: {exc}") from None
    base = data.pop("extends", None)
    if base is None:
        return data
    if base in (*seen, name):
        raise ConfigError(f"profile {name!r} extends itself through {base!r}")
    merged = _profile_table(str(base), (*seen, name))
    for key, value in data.items():
        # Tables ([train], [evaluations]) merge key by key; everything else replaces.
        old = merged.get(key)
        merged[key] = (
            {**old, **value} if isinstance(old, dict) and isinstance(value, dict) else value
        )
    return merged


def load_profile(name: str) -> Profile:
    """Profile ``name`` from ``configs/profiles/NAME.toml``; ConfigError if bad or unknown."""
    data = _profile_table(name)
    data["name"] = name
    data.setdefault("train", {})
    fixed = sorted(set(data["train"]) & set(_PER_MODEL))
    if fixed:
        raise ConfigError(f"profile {name!r}: [train] may not set {', '.join(fixed)}")
    missing = sorted({f.name for f in dataclasses.fields(Profile)} - set(data))
    if missing:
        raise ConfigError(f"profile {name!r} lacks {', '.join(missing)}")
    # An empty entry drops an evaluation the extended profile has (tables merge key by
    # key, so a profile could not leave one out otherwise).
    evals = {k: v for k, v in data["evaluations"].items() if v != []}
    if not all(
        isinstance(v, list) and len(v) == 2 and all(isinstance(x, str) for x in v)
        for v in evals.values()
    ):
        raise ConfigError(
            f"profile {name!r}: each evaluation is [config file, scenario] ([] drops one)"
        )
    data["evaluations"] = {k: (v[0], v[1]) for k, v in evals.items()}
    for table in ("scenario_train", "scenario_budget", "teacher"):
        data.setdefault(table, {})
        if not all(isinstance(v, dict) for v in data[table].values()):
            raise ConfigError(f"profile {name!r}: [{table}] holds one table per scenario")
    profile = from_dict(Profile, data, f"profile {name}")
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - set(_PER_MODEL)
    for scen, fields in profile.scenario_train.items():
        unknown = sorted(set(fields) - train_fields)
        if unknown:
            raise ConfigError(
                f"profile {name!r}: [scenario_train.{scen}] may not set {', '.join(unknown)}"
            )
        check_train_config(profile.train_for(scen))
    for scen, fields in profile.scenario_budget.items():
        unknown = sorted(set(fields) - set(BUDGET_FIELDS))
        if unknown:
            raise ConfigError(
                f"profile {name!r}: [scenario_budget.{scen}] may not set {', '.join(unknown)} "
                f"(budget fields: {', '.join(BUDGET_FIELDS)})"
            )
        for key, value in fields.items():
            kind = float if key.endswith("minutes") else int
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ConfigError(
                    f"profile {name!r}: [scenario_budget.{scen}] {key} must be a number >= 0, "
                    f"got {value!r}"
                )
            if kind is int and value != int(value):
                raise ConfigError(
                    f"profile {name!r}: [scenario_budget.{scen}] {key} must be a whole "
                    f"number, got {value!r}"
                )
            fields[key] = kind(value)
    for scen in profile.teacher:
        profile.teacher_config(scen, RunConfig())  # unknown keys and bad values: errors
    if profile.robustness_evaluation and profile.robustness_evaluation not in profile.evaluations:
        raise ConfigError(
            f"profile {name!r}: robustness_evaluation names no evaluation "
            f"{profile.robustness_evaluation!r}"
        )
    for text in profile.robustness_sweeps:
        parse_sweep(text)  # a bad sweep is an error on load, not after hours of work
    if profile.robustness_runs < 1:
        raise ConfigError(f"profile {name!r}: robustness_runs must be at least 1")
    unknown = sorted(set(profile.shipped_archs) - set(FILE_ARCHS))
    if unknown:
        raise ConfigError(
            f"profile {name!r}: shipped_archs names no architecture {', '.join(unknown)} "
            f"(known: {', '.join(FILE_ARCHS)})"
        )
    unknown = sorted(set(profile.filtered_evaluations) - set(profile.evaluations))
    if unknown:
        raise ConfigError(
            f"profile {name!r}: filtered_evaluations names no evaluation {', '.join(unknown)}"
        )
    for scen in profile.scenarios:
        # A scenario's training data use its own evaluation config.
        if profile.evaluations.get(scen, ("", ""))[1] != scen:
            raise ConfigError(f"profile {name!r}: no evaluation {scen!r} trained on {scen!r}")
    return profile


PROFILES: dict[str, Profile] = {name: load_profile(name) for name in profile_names()}
"""Every shipped profile by name, read once at import."""


def paper_config(name: str, config_dir: Traversable | Path = CONFIG_DIR) -> RunConfig:
    """The config in ``config_dir/name`` (a ``configs/paper`` file); ConfigError if missing."""
    res = config_dir / name
    if not res.is_file():
        raise ConfigError(f"missing paper config {str(res)!r}")
    # A real file for load_config also when the package is imported from a zip.
    with resources.as_file(res) as path:
        return load_config(path)


def eval_config(
    key: str, profile: Profile, config_dir: Traversable | Path = CONFIG_DIR
) -> RunConfig:
    """The evaluation config of ``key`` from its TOML file, scaled by ``profile``."""
    cfg = paper_config(profile.evaluations[key][0], config_dir)
    return dataclasses.replace(cfg, runs=profile.eval_runs, time=profile.eval_time)


def model_names(profile: Profile, scenario: str) -> list[tuple[str, str, int]]:
    """(folder name, arch, training seed) of every model trained for ``scenario``."""
    seeds = profile.train_seeds if scenario in profile.seeded_scenarios else 1
    out = []
    for arch in PAPER_ARCHS:
        if arch == "lstm" and scenario not in profile.lstm_scenarios:
            continue
        for s in range(seeds):
            suffix = f"-s{s}" if seeds > 1 else ""
            out.append((f"{scenario}-{arch}{suffix}", arch, s))
    return out


def profile_summary(profile: Profile) -> str:
    """The report header's sentence on ``profile``: its own description, then the
    numbers it runs, read from its fields (never a copy that can fall behind)."""
    trained = (
        "shipped (a scenario with no shipped model trains its own at the profile's budgets)"
        if profile.shipped
        else "models trained in this run"
    )
    parts = [
        profile.description.strip(),
        f"Learned controllers: {trained}; evaluation {profile.eval_runs} runs x "
        f"{profile.eval_time:g} time units per controller (seed 0), Fig. 5 "
        f"{profile.fig5_runs} runs per plant.",
    ]
    if profile.chain_check:
        _, epochs, rounds, retrain = profile.budget("dnn", "basic")
        parts.append(
            f"Chain check: a basic DNN trained here on {profile.data_runs} CMPC runs x "
            f"{profile.data_time:g} time units ({epochs} epochs, then {rounds} DAgger rounds "
            f"of {profile.dagger_runs} flocks, {retrain} epochs each), flown on {CHAIN_RUNS} "
            "runs."
        )
    return " ".join(p for p in parts if p)
