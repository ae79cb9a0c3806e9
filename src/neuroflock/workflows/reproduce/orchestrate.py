""":func:`reproduce`: the paper's whole chain, stage by stage, into one report.

Data and models first (every scenario's data, then its models side by side, LSTMs
first), then the untimed evaluations side by side, the timed ones alone, the size and
robustness sweeps, and the report (:func:`~neuroflock.workflows.report.page.write_report`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.core.config import TRAIN_SEED, RunConfig, run_identity
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json
from neuroflock.core.version import STAMP_FILE, run_stamp
from neuroflock.learning import catalogue
from neuroflock.learning.modelio import read_meta, shipped_models
from neuroflock.learning.modelspec import FILE_ARCHS
from neuroflock.workflows.evaluate import parse_controllers
from neuroflock.workflows.report.page import ReportExtras, write_report
from neuroflock.workflows.report.tables import SEED_SUFFIX
from neuroflock.workflows.reproduce.profiles import (
    CHAIN_RUNS,
    CONFIG_DIR,
    PROFILES,
    Profile,
    eval_config,
    model_names,
    paper_config,
    profile_summary,
)
from neuroflock.workflows.reproduce.stages import WALL_FILE, StageJob, Stages, WallClock
from neuroflock.workflows.reproduce.work import (
    data_and_models,
    evaluation_work,
    fig5_work,
    model_hash,
    robustness_work,
    sizes_work,
)


def reproduce(
    profile_name: str | Profile,
    out: str | Path,
    *,
    config_dir: Traversable | Path = CONFIG_DIR,
    log: Callable[[str], None] | None = None,
    only: tuple[str, ...] = (),
    train_seeds: int | None = None,
    workers: int | None = None,
    executor: Any = None,
) -> Path:
    """Run the chain of ``profile_name`` (a name in :data:`PROFILES` or a Profile) into
    ``out``; return the report's path.

    ``only`` restricts the evaluations (keys of the profile's ``evaluations``, and
    ``fig5`` for Section V), e.g. ``("basic", "collision")``; ``train_seeds`` overrides the
    profile's models per (scenario, architecture); ``workers`` (default: the profile's)
    local processes generate the data (the stores are identical for any number), and
    as many train the models and run the untimed evaluations side by side, one XLA
    thread each (:func:`neuroflock.workflows.pool.run_jobs`). Stages run in this order:
    every scenario's data, every model (LSTMs first), the untimed evaluations, then
    alone the timed ones (step times) and the flock-size sweep. ``executor``: a started
    :class:`~neuroflock.workflows.reproduce.cluster.RayExecutor` runs every stage as a Ray task
    instead (the same order, records and folders; ``workers`` then only names the
    report's notes).
    """

    profile, keys, fig5, scenarios, shipped = select(profile_name, only, train_seeds)
    workers = profile.workers if workers is None else workers
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    root = Path(out)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    sized = profile.sizes_evaluation in keys and bool(profile.sizes)
    robust = profile.robustness_evaluation in keys and bool(profile.robustness_sweeps)
    # The chain check goes with the basic evaluation (``--only fig5`` trains nothing).
    chained = profile.chain_check and "basic" in keys
    n_stages = planned_stages(profile, scenarios, keys, fig5, shipped, sized, chained, robust)
    run = _Run(profile, root, config_dir, say, Stages(n_stages, say, executor), workers)
    clock = WallClock(root / WALL_FILE, workers)
    clock.start()
    # Where the folder's results come from (the results pages print it beside each table).
    write_json(root / STAMP_FILE, {"profile": profile.name, **run_stamp()})
    try:
        return _reproduce(run, keys, fig5, scenarios, shipped, sized, chained, clock)
    finally:
        clock.stop()


def select(
    profile_name: str | Profile, only: tuple[str, ...] = (), train_seeds: int | None = None
) -> tuple[Profile, list[str], bool, list[str], dict[str, list[Path]]]:
    """What a run of ``profile_name`` covers: ``(profile, evaluation keys, fig5,
    scenarios, shipped models per scenario)``, with ``only`` and ``train_seeds`` applied
    as :func:`reproduce` (and ``reproduce --plan``) apply them; bad values raise
    :class:`ConfigError`."""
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
    return profile, keys, fig5, scenarios, shipped


@dataclass
class _Run:
    """What every step of one :func:`reproduce` invocation shares, its arguments checked."""

    profile: Profile
    root: Path
    config_dir: Traversable | Path
    say: Callable[[str], None]
    stage: Stages
    workers: int


@dataclass
class _Models:
    """The models a run evaluates: per scenario, Fig. 5's 3D model, the chain check's."""

    by_scenario: dict[str, list[Path]]
    model3d: Path | None
    chain: Path | None


def _reproduce(
    run: _Run,
    keys: list[str],
    fig5: bool,
    scenarios: list[str],
    shipped: dict[str, list[Path]],
    sized: bool,
    chained: bool,
    clock: WallClock,
) -> Path:
    """The body of :func:`reproduce`: data and models, evaluations, sweeps, the report."""
    profile, root = run.profile, run.root
    models = _train_models(run, scenarios, shipped, fig5, chained)
    evals = _run_evaluations(run, keys, fig5, models)
    timings: list[dict[str, Any]] = []
    for key in keys:
        if key in profile.timed_evaluations:
            rows = json.loads((evals[key] / "evaluation.json").read_text())["rows"]
            timings += [
                {"label": f"{label} ({key})", "step_ms": r["step_ms"]} for label, r in rows.items()
            ]
    sizes_rows, sizes_plot = _sizes_stage(run, models) if sized else (None, None)
    robust_folder = None
    if profile.robustness_evaluation in keys and profile.robustness_sweeps:
        robust_folder = _robustness_stage(run, models)
    chain = (root / "eval" / "chain") if models.chain is not None else None
    notes = _notes(profile, root, scenarios, shipped, run.workers, clock)
    # Every model's folder and, for the shipped ones, their name: the header states
    # each model's origin from these, not from where it guesses a folder to be.
    every = [*(m for ms in models.by_scenario.values() for m in ms), models.model3d, models.chain]
    given = {_model_name(m): m for m in every if m is not None}
    ships = {m.name: m.name for ms in shipped.values() for m in ms}
    return write_report(
        root,
        evals,
        profile=profile.name,
        extras=ReportExtras(
            description=profile_summary(profile),
            notes=notes,
            timing_rows=timings,
            sizes_rows=sizes_rows,
            sizes_plot=sizes_plot,
            models=given,
            shipped=ships,
            chain=chain,
            robustness=robust_folder,
        ),
    )


def _train_models(
    run: _Run, scenarios: list[str], shipped: dict[str, list[Path]], fig5: bool, chained: bool
) -> _Models:
    """Every scenario's data stage now, then its model stages side by side (shipped
    models instead where the profile has them)."""
    profile, config_dir, say = run.profile, run.config_dir, run.say
    models: dict[str, list[Path]] = {}
    train_jobs: list[StageJob] = []

    def queue_models(
        scen: str, data_cfg: RunConfig, names: list[tuple[str, str, int]]
    ) -> list[Path]:
        """Run ``data/SCEN`` now; queue its model stages in ``train_jobs``."""
        paths, jobs = data_and_models(
            run.root, scen, data_cfg, names, profile, run.workers, say, run.stage
        )
        train_jobs.extend(jobs)
        return paths

    def data_config(scen: str) -> RunConfig:
        """The 2D training data's config: ``scen``'s evaluation at the data sizes."""
        return dataclasses.replace(
            eval_config(scen, profile, config_dir), runs=profile.data_runs, time=profile.data_time
        )

    for scen in scenarios:
        if shipped.get(scen):
            models[scen] = shipped[scen]
            say(f"== {scen}: shipped models {', '.join(m.name for m in shipped[scen])}")
            continue
        models[scen] = queue_models(scen, data_config(scen), model_names(profile, scen))
    model3d: Path | None = None
    if fig5:
        if shipped.get("basic3d"):
            model3d = shipped["basic3d"][0]
        else:
            base = paper_config(profile.fig5_config, config_dir)
            data_cfg = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
            (model3d,) = queue_models("basic3d", data_cfg, [("basic3d-dnn", "dnn", 0)])
    chain_model: Path | None = None
    if chained:
        # Data, a small DNN (fit and DAgger at the profile's budgets) and its evaluation
        # on the basic scenario: the chain end to end, not a paper claim.
        say("== chain check: a small basic DNN trained end to end in this run")
        (chain_model,) = queue_models(
            "basic", data_config("basic"), [("chain-basic-dnn", "dnn", 0)]
        )
    # Longest first, so that the last job to start is a short one (LSTMs cost more).
    train_jobs.sort(key=lambda j: j.spec["train"]["arch"] != "lstm")
    run.stage.run_all(train_jobs, run.workers)
    return _Models(models, model3d, chain_model)


def _run_evaluations(run: _Run, keys: list[str], fig5: bool, models: _Models) -> dict[str, Path]:
    """Every evaluation stage (Fig. 5's and the chain check's too): the untimed ones
    side by side, then the timed ones alone. Returns key -> folder (no chain check)."""
    profile, config_dir, say, root = run.profile, run.config_dir, run.say, run.root
    evals: dict[str, Path] = {}
    eval_jobs: list[StageJob] = []
    for key in keys:
        cfg = eval_config(key, profile, config_dir)
        scen = profile.evaluations[key][1]
        specs = eval_specs(profile, key, models.by_scenario[scen])
        labels = [c.label for c in parse_controllers(",".join(specs))]
        say(f"== evaluate {key}: {', '.join(labels)} ({cfg.runs} runs each)")
        spec = {
            "stage": "eval",
            "config": run_identity(cfg),
            "controllers": specs,
            "models": [model_hash(m) for m in models.by_scenario[scen]],
            "animate": profile.animate,
            # Step times only where the timing table reads them (each costs a compile).
            "timed": key in profile.timed_evaluations,
        }
        folder = root / "eval" / key
        work = evaluation_work(cfg, specs, profile.animate, key, spec["timed"])
        eval_jobs.append(StageJob(folder, spec, work))
        evals[key] = folder
    if fig5 and models.model3d is not None:
        model3d = models.model3d
        cfg = dataclasses.replace(
            paper_config(profile.fig5_config, config_dir),
            runs=profile.fig5_runs,
            time=profile.fig5_time,
        )
        specs = ["cmpc", f"dnc:{model3d}"]
        say(f"== Fig. 5: cmpc and dnc {model3d.name} on point masses and quadrotors")
        folder = root / "eval" / "fig5"
        spec = {
            "stage": "fig5",
            "config": run_identity(cfg),
            "controllers": specs,
            "model": model_hash(model3d),
            # fig5.json's bias-corrected means and intervals (#31): a folder written
            # before them reruns this stage instead of keeping intervals the report
            # does not show.
            "estimate": "bias-corrected",
        }
        eval_jobs.append(StageJob(folder, spec, functools.partial(fig5_work, cfg=cfg, specs=specs)))
        evals["fig5"] = folder
    if models.chain is not None:
        cfg = dataclasses.replace(eval_config("basic", profile, config_dir), runs=CHAIN_RUNS)
        specs = [f"dnc:{models.chain}"]
        spec = {
            "stage": "eval",
            "config": run_identity(cfg),
            "controllers": specs,
            "models": [model_hash(models.chain)],
            "animate": False,
        }
        chain_folder = root / "eval" / "chain"
        eval_jobs.append(StageJob(chain_folder, spec, evaluation_work(cfg, specs, False, "chain")))
    # Step times are measured with the machine to this process: timed stages run alone.
    timed = [j for j in eval_jobs if j.spec.get("timed")]
    run.stage.run_all([j for j in eval_jobs if not j.spec.get("timed")], run.workers)
    run.stage.run_all(timed, 1)
    return evals


def _sizes_stage(run: _Run, models: _Models) -> tuple[list[dict[str, Any]], Path]:
    """The flock-size sweep's stage; its rows and its ms-per-step figure."""
    folder = _sweep_stage(run, models, "sizes", {"sizes": list(run.profile.sizes)})
    return json.loads((folder / "sizes.json").read_text())["rows"], folder / "sizes_ms.png"


def _robustness_stage(run: _Run, models: _Models) -> Path:
    """The robustness sweeps' stage; its folder."""
    return _sweep_stage(run, models, "robustness", {"sweeps": list(run.profile.robustness_sweeps)})


def sweep_config(
    profile: Profile, kind: str, config_dir: Traversable | Path = CONFIG_DIR
) -> tuple[str, RunConfig]:
    """The evaluation key and config that sweep stage ``eval/KIND`` (``sizes`` or
    ``robustness``) flies, with its number of runs."""
    if kind == "sizes":
        key, runs = profile.sizes_evaluation, min(profile.eval_runs, 10)
    else:
        key, runs = profile.robustness_evaluation, profile.robustness_runs
    return key, dataclasses.replace(eval_config(key, profile, config_dir), runs=runs)


def sweep_specs(profile: Profile, models: list[Path]) -> list[str]:
    """The controllers of a sweep stage: the baselines and every DNC of ``models`` but
    the shipped ones of the profile's ``shipped_archs``, which fly in the scenario
    tables only (a message model refuses the delay's prediction)."""
    return [*profile.baselines] + [f"dnc:{m}" for m in models if not _extra_arch(profile, m)]


def _extra_arch(profile: Profile, model: Path) -> bool:
    """Whether ``model`` is a model folder of one of ``profile.shipped_archs``."""
    meta = model / "model.json"
    return (
        bool(profile.shipped_archs)
        and meta.is_file()
        and (read_meta(model)["architecture"]["arch"] in profile.shipped_archs)
    )


def _sweep_stage(run: _Run, models: _Models, kind: str, extra: dict[str, Any]) -> Path:
    """Stage ``eval/KIND`` (:func:`sweep_config`), swept over ``extra``; its folder."""
    profile = run.profile
    key, cfg = sweep_config(profile, kind, run.config_dir)
    swept = models.by_scenario[profile.evaluations[key][1]]
    specs = sweep_specs(profile, swept)
    folder = run.root / "eval" / kind
    if kind == "sizes":
        run.say(f"== flock sizes {', '.join(map(str, profile.sizes))}: {key}")
        work = sizes_work(cfg, specs, profile.sizes)
    else:
        run.say(f"== robustness {', '.join(profile.robustness_sweeps)}: {key}")
        work = robustness_work(cfg, specs, profile.robustness_sweeps)
    spec = {"stage": kind, "config": run_identity(cfg), **extra, "controllers": specs}
    run.stage(folder, {**spec, "models": [model_hash(m) for m in swept]}, work)
    return folder


def _notes(
    profile: Profile,
    root: Path,
    scenarios: list[str],
    shipped: dict[str, list[Path]],
    workers: int,
    clock: WallClock,
) -> list[str]:
    """The report's Notes: the sizes and budgets this run used, training and wall times."""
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
                *(f"{k} {v}" for k, v in profile.scenario_budget.get(scen, {}).items()),
                *(f"teacher {k} {v}" for k, v in profile.teacher.get(scen, {}).items()),
            ]
            if extra:
                notes.append(f"{scen} models: {', '.join(extra)}.")
    notes.append(
        "Step times: median wall-clock ms of one jitted control step for one flock on this "
        "machine; the paper's are mean CPU ms on theirs."
    )
    trained, unread = _training_times(root / "models")
    if trained:
        notes.append(
            f"Training wall time per model (data labelling and DAgger included; {workers} "
            "trained side by side, one XLA thread each): "
            + ", ".join(f"{name} {sec / 60:.1f} min" for name, sec in trained)
            + "."
        )
    notes += [f"Training time: {line}." for line in unread]
    notes.append(clock.summary())
    return notes


def eval_specs(profile: Profile, key: str, models: list[Path]) -> list[str]:
    """The controllers of evaluation ``key``: the baselines, each DNC of ``models``,
    their seed ensembles (trained ones, and shipped ones: :func:`shipped_ensembles`), and
    (in ``filtered_evaluations``) every baseline and single DNC again behind the safety
    filter (``NAME@cbf``)."""
    dncs = [*map(str, models), *seed_ensembles(models), *shipped_ensembles(models)]
    specs = [*profile.baselines] + [f"dnc:{m}" for m in dncs]
    if key in profile.filtered_evaluations:
        singles = [*profile.baselines] + [f"dnc:{m}" for m in models]
        specs += [f"{s}{SAFETY_SEP}cbf" for s in singles]
    return specs


def seed_ensembles(paths: list[Path]) -> list[str]:
    """``A+B+C`` of every model trained with several seeds among ``paths``
    (``models/NAME-sK/model``), one per (scenario, architecture), in order: its row
    flies the mean of the seeds' accelerations (docs/learning.md, 2d)."""
    groups: dict[str, list[Path]] = {}
    for p in paths:
        m = SEED_SUFFIX.match(p.parent.name if p.name == "model" else p.name)
        if m:
            groups.setdefault(m.group("model"), []).append(p)
    return [ENSEMBLE_SEP.join(map(str, g)) for g in groups.values() if len(g) > 1]


def shipped_ensembles(paths: list[Path]) -> list[str]:
    """``A+B+C`` of the recommended shipped ensemble (catalogue) of each scenario whose
    shipped models are among ``paths``: its members' folders in the catalogue's order,
    the order in which the mean is summed and docs/results.md measured them (#27)."""
    shipped = shipped_models()
    scenarios = []
    for p in paths:
        e = catalogue.entry(p.name)
        if shipped.get(p.name) == p and e is not None and e.scenario not in scenarios:
            scenarios.append(e.scenario)
    out = []
    for scen in scenarios:
        members = catalogue.ensemble_members(catalogue.RECOMMENDED.get(scen, ""))
        if members and all(m in shipped for m in members):
            out.append(ENSEMBLE_SEP.join(str(shipped[m]) for m in members))
    return out


def _model_name(model: Path) -> str:
    """The name of a model folder as its DNC label has it (``models/NAME/model`` or
    ``NAME``), see :class:`~neuroflock.workflows.evaluate.ControllerSpec`."""
    return model.parent.name if model.name == "model" else model.name


def shipped_for(profile: Profile, scenarios: list[str]) -> dict[str, list[Path]]:
    """Scenario -> the shipped model folders a ``shipped`` profile evaluates for it: the
    paper-style models (the catalogue's role ``paper``: DNNs, then LSTMs), the
    scenario's recommended model when it is one model (an ensemble's row:
    :func:`shipped_ensembles`) and every model of the profile's ``shipped_archs``
    (message models after the others); the other variants and ensemble members are the
    paper profile's and the studies' (docs/results.md, docs/robustness.md). Empty for a
    profile that trains its own."""
    if not profile.shipped:
        return {}
    shipped = shipped_models()
    found = []
    for e in catalogue.ENTRIES:
        if e.scenario not in scenarios or e.name not in shipped:
            continue
        arch = read_meta(shipped[e.name])["architecture"]["arch"]
        extra = arch in profile.shipped_archs and e.role != "member"
        if extra or e.role == "paper" or catalogue.RECOMMENDED.get(e.scenario) == e.name:
            found.append((e.scenario, FILE_ARCHS.index(arch), e.name, shipped[e.name]))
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
    robust: bool = False,
) -> int:
    """How many stages :func:`reproduce` runs (for its ``[k/N]`` counter)."""
    n = sum(1 + len(model_names(profile, s)) for s in scenarios if not shipped.get(s))
    n += len(keys) + int(sized) + int(robust)
    if fig5:
        n += 1 if shipped.get("basic3d") else 3
    if chained:
        n += 3
    return n


def _training_times(models: Path) -> tuple[list[tuple[str, float]], list[str]]:
    """(model name, training wall seconds) for every finished model stage, and a line
    per file that could not be read (for the report's notes: none is skipped unsaid).

    The seconds recorded in the model's provenance (its first fit plus every DAgger
    round, also the rounds a resumed stage kept from an earlier invocation); the stage's
    own seconds where the model records none (older code). An unreadable stage.json
    leaves the model's time unknown; an unreadable model.json leaves the stage's."""
    out, problems = [], []
    for marker in sorted(models.glob("*/stage.json")):
        name = marker.parent.name
        try:
            seconds = float(json.loads(marker.read_text())["seconds"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problems.append(f"{name}: training time unknown, {_unreadable(marker, exc)}")
            continue
        meta_path = marker.parent / "model" / "model.json"
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            problems.append(
                f"{name}: the stage's {seconds / 60:.1f} min shown, {_unreadable(meta_path, exc)}"
            )
        else:
            prov = meta.get("provenance") if isinstance(meta, dict) else None
            wall = prov.get("training_wall_seconds") if isinstance(prov, dict) else None
            if isinstance(wall, int | float) and not isinstance(wall, bool):
                seconds = float(wall)
        out.append((name, seconds))
    return out, problems


def _unreadable(path: Path, exc: BaseException) -> str:
    """``PATH unreadable (Error: why)`` for a note."""
    return f"{path} unreadable ({type(exc).__name__}: {exc})"
