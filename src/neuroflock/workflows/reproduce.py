"""``neuroflock reproduce``: the paper's whole chain in one command, stage by stage.

Stages (each in its own folder under REPORT, each skipped on a rerun when its
config hash matches a finished stage; generation and training also resume inside a
stage after a kill):

1. ``data/SCENARIO``: CMPC training data (seed 1; evaluation uses seed 0, so no
   evaluation state was seen in training);
2. ``models/SCENARIO-ARCH[-sSEED]``: DNN and LSTM DNCs;
3. ``eval/KEY``: every controller (CMPC, DMPC, Reynolds, the DNCs) from the same
   initial states: Tables I-III, Fig. 3, generalisation to 35 agents and to 10
   obstacles, with step times;
4. ``index.html``: the self-contained report with the paper's numbers beside ours and
   a PASS/FAIL line per claim.

The evaluation configs are package data, ``neuroflock/configs/paper/*.toml`` (one per
table/figure); a profile, ``neuroflock/configs/profiles/NAME.toml``, chooses the
evaluations and scales them: ``quick`` (10 runs per controller, shorter data and
training budgets; about 10 minutes on 2 cores) or ``paper`` (the paper's sizes). Both
are read through :mod:`importlib.resources`, so they work from an installed wheel.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from neuroflock.core.config import (
    TRAIN_SEED,
    RunConfig,
    from_dict,
    load_config,
    override,
    to_dict,
)
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json
from neuroflock.core.progress import ControllerBars
from neuroflock.core.version import __version__
from neuroflock.learning.modelio import read_meta, shipped_models
from neuroflock.workflows.compare_plants import compare_plants
from neuroflock.workflows.dagger import dagger
from neuroflock.workflows.dataset import generate, open_dataset
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.report import write_report
from neuroflock.workflows.sizes import size_sweep
from neuroflock.workflows.train import TrainConfig, check_train_config, config_identity, fit

CONFIGS: Traversable = resources.files("neuroflock") / "configs"
"""The package's config data (a folder in a checkout and in an installed wheel)."""
CONFIG_DIR: Traversable = CONFIGS / "paper"
"""The per-table run configs."""
PROFILE_DIR: Traversable = CONFIGS / "profiles"
"""One TOML per profile."""
ARCHS = ("dnn", "lstm")
CHAIN_RUNS = 10
"""Evaluation runs of the chain check's model (it shows the chain runs, nothing more)."""

# Set per model by the profile's per-architecture fields, so [train] may not set them.
_PER_MODEL = ("arch", "seed", "epochs", "budget_minutes")


@dataclass(frozen=True)
class Profile:
    """How far a reproduction scales the paper's experiment.

    The values live in ``configs/profiles/NAME.toml`` (:func:`load_profile`); the
    fields are documented there, beside the numbers.
    """

    name: str
    scenarios: tuple[str, ...]
    """Scenarios trained and evaluated, in order (generalisation follows its scenario)."""
    evaluations: dict[str, tuple[str, str]]
    """Evaluation key -> (config file in ``configs/paper``, scenario trained on)."""
    baselines: tuple[str, ...]
    """Controllers evaluated beside the DNCs."""
    timed_evaluations: tuple[str, ...]
    """Evaluations whose step times make the report's timing table."""
    sizes_evaluation: str
    sizes: tuple[int, ...]
    """Flock sizes of the size sweep of ``sizes_evaluation`` (empty: none)."""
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
    teacher: dict[str, dict[str, Any]]
    """Per scenario, dotted RunConfig fields of the CMPC that labels its training data
    and DAgger rounds (``[teacher]``, e.g. a safety margin ``scenario.dmin``); the
    evaluation keeps its own config, so its metrics are the paper's."""
    shipped: bool
    """Evaluate the models that ship with the package (``neuroflock models``) instead of
    training them; a scenario with no shipped model trains its own at this profile's
    budgets."""
    chain_check: bool
    """Also train one small basic DNN end to end (data, fit, DAgger) and evaluate it, to
    show that the chain runs; reported apart from the paper's claims."""

    def train_for(self, scenario: str) -> TrainConfig:
        """``train`` with ``scenario``'s ``[scenario_train]`` fields."""
        return dataclasses.replace(self.train, **self.scenario_train.get(scenario, {}))

    def teacher_config(self, scenario: str, cfg: RunConfig) -> RunConfig:
        """``cfg`` (a training-data config) with ``scenario``'s ``[teacher]`` fields."""
        return override(cfg, self.teacher.get(scenario, {}))

    def budget(self, arch: str) -> tuple[float, int, int, int]:
        """``(minutes per fit, first-fit epochs, DAgger rounds, epochs per retraining)``."""
        return (
            getattr(self, f"{arch}_minutes"),
            getattr(self, f"{arch}_epochs"),
            getattr(self, f"{arch}_dagger_rounds"),
            getattr(self, f"{arch}_dagger_epochs"),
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
    evals = data["evaluations"]
    if not all(
        isinstance(v, list) and len(v) == 2 and all(isinstance(x, str) for x in v)
        for v in evals.values()
    ):
        raise ConfigError(f"profile {name!r}: each evaluation is [config file, scenario]")
    data["evaluations"] = {k: (v[0], v[1]) for k, v in evals.items()}
    for table in ("scenario_train", "teacher"):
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
    for scen in profile.teacher:
        profile.teacher_config(scen, RunConfig())  # unknown keys and bad values: errors
    for scen in profile.scenarios:
        # A scenario's training data use its own evaluation config.
        if profile.evaluations.get(scen, ("", ""))[1] != scen:
            raise ConfigError(f"profile {name!r}: no evaluation {scen!r} trained on {scen!r}")
    return profile


PROFILES: dict[str, Profile] = {name: load_profile(name) for name in profile_names()}
"""Every shipped profile by name, read once at import."""


def _hash(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def run_stage(
    folder: Path,
    spec: dict[str, Any],
    work: Callable[[Path], None],
    log: Callable[[str], None],
    resumable: tuple[str, ...] = (),
) -> bool:
    """Run ``work(folder)`` unless ``folder/stage.json`` records the same spec as done.

    A folder left by a stage with another spec is cleared first; one left by an
    interrupted stage with the same spec is kept, so generation and training resume.
    So is a folder whose spec differs only in the ``resumable`` keys (work that picks
    up what it finds, as DAgger's kept rounds when only their number changes).
    Returns True if the stage ran.
    """
    marker = folder / "stage.json"
    h = _hash(spec)
    base = _hash({k: v for k, v in spec.items() if k not in resumable})
    if marker.exists():
        done = json.loads(marker.read_text())
        if done.get("hash") == h:
            log(f"skip {folder.name}: done with the same config")
            return False
        if done.get("base") != base:
            shutil.rmtree(folder)
    started = folder / "stage-started.json"
    if started.exists() and json.loads(started.read_text()).get("base") != base:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(started, {"hash": h, "base": base})
    t0 = time.perf_counter()
    work(folder)
    write_json(
        marker,
        {
            "hash": h,
            "base": base,
            "spec": spec,
            "seconds": time.perf_counter() - t0,
            "version": __version__,
        },
    )
    return True


class Stages:
    """:func:`run_stage` with a counter and timings: ``[3/14] eval/basic`` when a stage
    starts, ``[3/14] eval/basic: done in 42 s (6.1 min so far)`` when it ends.

    ``total`` is the number of stages the run plans (:func:`planned_stages`).
    """

    def __init__(self, total: int, say: Callable[[str], None]) -> None:
        self.total = total
        self.say = say
        self.done = 0
        self.t0 = time.perf_counter()

    def __call__(
        self,
        folder: Path,
        spec: dict[str, Any],
        work: Callable[[Path], None],
        resumable: tuple[str, ...] = (),
    ) -> bool:
        """Run one stage as :func:`run_stage` does; returns whether it ran."""
        self.done += 1
        name = f"{folder.parent.name}/{folder.name}"
        head = f"[{self.done}/{max(self.total, self.done)}] {name}"
        self.say(head)
        t = time.perf_counter()
        ran = run_stage(folder, spec, work, self.say, resumable)
        dt = time.perf_counter() - t
        so_far = (time.perf_counter() - self.t0) / 60
        self.say(f"{head}: {'done' if ran else 'skipped'} in {dt:.0f} s ({so_far:.1f} min so far)")
        return ran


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
    for arch in ARCHS:
        if arch == "lstm" and scenario not in profile.lstm_scenarios:
            continue
        for s in range(seeds):
            suffix = f"-s{s}" if seeds > 1 else ""
            out.append((f"{scenario}-{arch}{suffix}", arch, s))
    return out


def reproduce(
    profile_name: str | Profile,
    out: str | Path,
    *,
    config_dir: Traversable | Path = CONFIG_DIR,
    log: Callable[[str], None] | None = None,
    only: tuple[str, ...] = (),
    train_seeds: int | None = None,
    workers: int = 1,
) -> Path:
    """Run the chain of ``profile_name`` (a name in :data:`PROFILES` or a Profile) into
    ``out``; return the report's path.

    ``only`` restricts the evaluations (keys of the profile's ``evaluations``, and
    ``fig5`` for Section V), e.g. ``("basic", "collision")``; ``train_seeds`` overrides the
    profile's models per (scenario, architecture); ``workers`` local processes
    generate the data (the stores are identical for any number).
    """

    if isinstance(profile_name, Profile):
        profile = profile_name
    elif profile_name in PROFILES:
        profile = PROFILES[profile_name]
    else:
        raise ConfigError(f"unknown profile {profile_name!r} (known: {', '.join(PROFILES)})")
    if train_seeds is not None:
        if train_seeds < 1:
            raise ConfigError(f"train seeds must be at least 1, got {train_seeds}")
        profile = dataclasses.replace(profile, train_seeds=train_seeds)
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    root = Path(out)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    evaluations = profile.evaluations
    keys = [k for k in evaluations if evaluations[k][1] in profile.scenarios]
    fig5 = True
    if only:
        unknown = set(only) - set(evaluations) - {"fig5"}
        if unknown:
            raise ConfigError(f"unknown evaluation(s) {sorted(unknown)}")
        keys = [k for k in keys if k in only]
        fig5 = "fig5" in only
    scenarios = sorted({evaluations[k][1] for k in keys}, key=profile.scenarios.index)
    shipped = shipped_for(profile, [*scenarios, *(["basic3d"] if fig5 else [])])
    sized = profile.sizes_evaluation in keys and bool(profile.sizes)
    # The chain check goes with the basic evaluation (``--only fig5`` trains nothing).
    chained = profile.chain_check and "basic" in keys
    stage = Stages(planned_stages(profile, scenarios, keys, fig5, shipped, sized, chained), say)
    timings: list[dict[str, Any]] = []

    models: dict[str, list[Path]] = {}
    for scen in scenarios:
        if shipped.get(scen):
            models[scen] = shipped[scen]
            say(f"== {scen}: shipped models {', '.join(m.name for m in shipped[scen])}")
            continue
        data_cfg = dataclasses.replace(
            eval_config(scen, profile, config_dir), runs=profile.data_runs, time=profile.data_time
        )
        models[scen] = _data_and_models(
            root, scen, data_cfg, model_names(profile, scen), profile, workers, say, stage
        )

    evals: dict[str, Path] = {}
    for key in keys:
        cfg = eval_config(key, profile, config_dir)
        scen = evaluations[key][1]
        specs = [*profile.baselines] + [f"dnc:{m}" for m in models[scen]]
        folder = root / "eval" / key
        labels = [c.label for c in parse_controllers(",".join(specs))]
        say(f"== evaluate {key}: {', '.join(labels)} ({cfg.runs} runs each)")
        spec = {
            "stage": "eval",
            "config": to_dict(cfg),
            "controllers": specs,
            "models": [_model_hash(m) for m in models[scen]],
            "animate": profile.animate,
            # Step times only where the timing table reads them (each costs a compile).
            "timed": key in profile.timed_evaluations,
        }
        stage(
            folder,
            spec,
            _evaluation_work(cfg, specs, profile.animate, key, spec["timed"]),
        )
        evals[key] = folder
        if key in profile.timed_evaluations:
            rows = json.loads((folder / "evaluation.json").read_text())["rows"]
            timings += [
                {"label": f"{label} ({key})", "step_ms": r["step_ms"]} for label, r in rows.items()
            ]
    if fig5:
        evals["fig5"] = _fig5(root, profile, config_dir, workers, say, stage, shipped)
    sizes_rows, sizes_plot = None, None
    sizes_key = profile.sizes_evaluation
    if sized:
        cfg = dataclasses.replace(
            eval_config(sizes_key, profile, config_dir), runs=min(profile.eval_runs, 10)
        )
        sweep = models[evaluations[sizes_key][1]]
        specs = [*profile.baselines] + [f"dnc:{m}" for m in sweep]
        folder = root / "eval" / "sizes"
        say(f"== flock sizes {', '.join(map(str, profile.sizes))}: {sizes_key}")
        stage(
            folder,
            {
                "stage": "sizes",
                "config": to_dict(cfg),
                "sizes": list(profile.sizes),
                "controllers": specs,
                "models": [_model_hash(m) for m in sweep],
            },
            _sizes_work(cfg, specs, profile.sizes),
        )
        sizes_rows = json.loads((folder / "sizes.json").read_text())["rows"]
        sizes_plot = folder / "sizes_ms.png"
    chain = _chain_check(root, profile, config_dir, workers, say, stage) if chained else None
    _, dnn_epochs, dnn_rounds, dnn_retrain = profile.budget("dnn")
    _, lstm_epochs, lstm_rounds, lstm_retrain = profile.budget("lstm")
    t = profile.train
    schedule = "with cosine decay" if t.lr_schedule == "cosine" else f"({t.lr_schedule})"
    trained_here = [s for s in scenarios if not shipped.get(s)]
    notes = [
        f"profile {profile.name}: evaluation {profile.eval_runs} runs x "
        f"{profile.eval_time:g} time units per controller (seed 0)."
    ]
    if trained_here:
        notes.append(
            f"Models trained in this run ({', '.join(trained_here)}): training data "
            f"{profile.data_runs} runs x {profile.data_time:g} time units per scenario (seed "
            f"{TRAIN_SEED}); DNN budget {profile.dnn_minutes:g} min, LSTM "
            f"{profile.lstm_minutes:g} min per fit; Adam lr {t.lr:g} {schedule}, {dnn_epochs} "
            f"epochs, then {dnn_rounds} DAgger rounds of {profile.dagger_runs} learner-flown "
            f"flocks labelled by CMPC ({dnn_retrain} epochs each; LSTM {lstm_epochs} epochs, "
            f"{lstm_rounds} rounds, {lstm_retrain} epochs each)."
        )
        if t.epoch_steps:
            notes.append(f"Every epoch is {t.epoch_steps} optimiser steps (constant-cost rounds).")
        for scen in trained_here:
            extra = [
                *(f"{k} {v}" for k, v in profile.scenario_train.get(scen, {}).items()),
                *(f"teacher {k} {v}" for k, v in profile.teacher.get(scen, {}).items()),
            ]
            if extra:
                notes.append(f"{scen} models: {', '.join(extra)}.")
    notes.append(
        "Step times: median wall-clock ms of one jitted control step for one flock on this "
        "machine; the paper's are mean CPU ms on theirs."
    )
    trained = _training_times(root / "models")
    if trained:
        notes.append(
            "Training wall time per model (data labelling and DAgger included): "
            + ", ".join(f"{name} {sec / 60:.1f} min" for name, sec in trained)
            + "."
        )
    return write_report(
        root,
        evals,
        profile=profile.name,
        notes=notes,
        timing_rows=timings,
        sizes_rows=sizes_rows,
        sizes_plot=sizes_plot,
        chain=chain,
    )


def _evaluation_work(
    cfg: RunConfig, specs: list[str], animate: bool, name: str, timed: bool = False
) -> Callable[[Path], None]:
    """The work of an evaluation stage: every controller of ``specs`` with a progress
    bar each (``NAME: LABEL``), closed before the stage reports its end."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix=f"{name}: ")
        try:
            evaluate(
                cfg,
                parse_controllers(",".join(specs)),
                folder,
                animate_run=0 if animate else None,
                progress=bars,
                time_steps=timed,
            )
        finally:
            bars.close()

    return work


def _sizes_work(cfg: RunConfig, specs: list[str], sizes: tuple[int, ...]) -> Callable[[Path], None]:
    """The work of the size-sweep stage, with a progress bar per (size, controller)."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix="sizes: ")
        try:
            size_sweep(cfg, parse_controllers(",".join(specs)), sizes, folder, progress=bars)
        finally:
            bars.close()

    return work


def shipped_for(profile: Profile, scenarios: list[str]) -> dict[str, list[Path]]:
    """Scenario -> the shipped model folders a ``shipped`` profile evaluates for it (DNNs
    before LSTMs, by name); empty for a profile that trains its own."""
    if not profile.shipped:
        return {}
    found = []
    for folder in shipped_models().values():
        doc = read_meta(folder)
        if doc["scenario"]["name"] in scenarios:
            arch = ARCHS.index(doc["architecture"]["arch"])
            found.append((doc["scenario"]["name"], arch, folder.name, folder))
    out: dict[str, list[Path]] = {}
    for scen, _, _, folder in sorted(found, key=lambda f: f[1:3]):
        out.setdefault(scen, []).append(folder)
    return out


def planned_stages(
    profile: Profile,
    scenarios: list[str],
    keys: list[str],
    fig5: bool,
    shipped: dict[str, list[Path]],
    sized: bool,
    chained: bool,
) -> int:
    """How many stages :func:`reproduce` runs (for its ``[k/N]`` counter)."""
    n = sum(1 + len(model_names(profile, s)) for s in scenarios if not shipped.get(s))
    n += len(keys) + int(sized)
    if fig5:
        n += 1 if shipped.get("basic3d") else 3
    if chained:
        n += 3
    return n


def _training_times(models: Path) -> list[tuple[str, float]]:
    """(model name, seconds of its finished training stage) for every model folder.

    The seconds of the session that finished the stage (a resumed stage counts from its
    resumption)."""
    out = []
    for marker in sorted(models.glob("*/stage.json")):
        try:
            out.append((marker.parent.name, float(json.loads(marker.read_text())["seconds"])))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def _model_hash(model: Path) -> str:
    meta = model / "model.json"
    return hashlib.sha256(meta.read_bytes()).hexdigest() if meta.exists() else ""


def _fig5(
    root: Path,
    profile: Profile,
    config_dir: Traversable | Path,
    workers: int,
    say: Callable[[str], None],
    stage: Stages,
    shipped: dict[str, list[Path]],
) -> Path:
    """Section V: 3D data and DNN (or the shipped 3D DNN), then CMPC and the DNC on point
    masses and quadrotors."""

    base = paper_config(profile.fig5_config, config_dir)
    if shipped.get("basic3d"):
        model = shipped["basic3d"][0]
    else:
        data_cfg = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
        (model,) = _data_and_models(
            root, "basic3d", data_cfg, [("basic3d-dnn", "dnn", 0)], profile, workers, say, stage
        )
    cfg = dataclasses.replace(base, runs=profile.fig5_runs, time=profile.fig5_time)
    specs = ["cmpc", f"dnc:{model}"]
    folder = root / "eval" / "fig5"
    say(f"== Fig. 5: cmpc and dnc {model.name} on point masses and quadrotors")
    stage(
        folder,
        {
            "stage": "fig5",
            "config": to_dict(cfg),
            "controllers": specs,
            "model": _model_hash(model),
        },
        lambda f: compare_plants(cfg, parse_controllers(",".join(specs)), f),
    )
    return folder


def _chain_check(
    root: Path,
    profile: Profile,
    config_dir: Traversable | Path,
    workers: int,
    say: Callable[[str], None],
    stage: Stages,
) -> Path:
    """Data, a small DNN (fit and DAgger at the profile's budgets) and its evaluation
    on the basic scenario: the chain end to end, not a paper claim."""
    data_cfg = dataclasses.replace(
        eval_config("basic", profile, config_dir), runs=profile.data_runs, time=profile.data_time
    )
    say("== chain check: a small basic DNN trained end to end in this run")
    (model,) = _data_and_models(
        root, "basic", data_cfg, [("chain-basic-dnn", "dnn", 0)], profile, workers, say, stage
    )
    cfg = dataclasses.replace(eval_config("basic", profile, config_dir), runs=CHAIN_RUNS)
    specs = [f"dnc:{model}"]
    folder = root / "eval" / "chain"
    spec = {
        "stage": "eval",
        "config": to_dict(cfg),
        "controllers": specs,
        "models": [_model_hash(model)],
        "animate": False,
    }
    stage(folder, spec, _evaluation_work(cfg, specs, False, "chain"))
    return folder


def _data_and_models(
    root: Path,
    scen: str,
    data_cfg: RunConfig,
    names: list[tuple[str, str, int]],
    profile: Profile,
    workers: int,
    say: Callable[[str], None],
    stage: Stages | None = None,
) -> list[Path]:
    """Stages ``data/SCEN`` (CMPC on the training seed) and ``models/NAME``; model paths.

    ``stage`` runs each stage (counted and timed); None: plain :func:`run_stage`."""
    if stage is None:
        stage = Stages(0, say)  # no planned total: its counter reads [k/k]

    data_cfg = dataclasses.replace(data_cfg, controller="cmpc", seed=TRAIN_SEED, first_run=0)
    # The teacher's own settings (DAgger labels with the dataset's config, so they too).
    data_cfg = profile.teacher_config(scen, data_cfg)
    data_dir = root / "data" / scen
    say(f"== data {scen}: {data_cfg.runs} CMPC runs x {data_cfg.time:g} time units")
    stage(
        data_dir,
        {"stage": "data", "config": to_dict(data_cfg), "chunk_runs": profile.chunk_runs},
        lambda folder: generate(
            data_cfg, folder / "store", chunk_runs=profile.chunk_runs, workers=workers
        ),
    )
    paths = []
    for name, arch, seed in names:
        minutes, epochs, rounds, retrain_epochs = profile.budget(arch)
        # The profile's [train] overrides, completed per model: the spec hashes all of it.
        tcfg = dataclasses.replace(
            profile.train_for(scen), arch=arch, seed=seed, budget_minutes=minutes, epochs=epochs
        )

        def train_work(
            folder: Path, t: TrainConfig = tcfg, re: int = retrain_epochs, k: int = rounds
        ) -> None:
            ds = open_dataset(data_dir / "store")
            model = fit(ds.features, ds.labels, ds.meta, t, folder / "model")
            if k:
                dagger(
                    model,
                    ds,
                    t,
                    folder / "model",
                    rounds=k,
                    runs=profile.dagger_runs,
                    epochs=re,
                )

        say(f"== train {name}: {arch}, {minutes:g} min budget per fit")
        mdir = root / "models" / name
        stage(
            mdir,
            {
                "stage": "train",
                "train": config_identity(tcfg),
                "dagger": [profile.dagger_runs, retrain_epochs],
                "dagger_rounds": rounds,
                # The LSTM's minibatch became batch // window windows (was: batch windows).
                **({"minibatch": "samples"} if arch == "lstm" else {}),
                "data": _hash({"c": to_dict(data_cfg)}),
            },
            train_work,
            # Kept DAgger rounds are reused when only their number changes.
            resumable=("dagger_rounds",),
        )
        paths.append(mdir / "model")
    return paths
