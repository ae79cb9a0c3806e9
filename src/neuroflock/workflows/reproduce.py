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
evaluations and scales them: ``quick`` (the shipped models on fewer evaluation runs,
and a chain check trained at small budgets) or ``paper`` (the paper's sizes, every
model trained); each file states its numbers, and the report's header repeats them
from the loaded profile (:func:`profile_summary`). Both are read through
:mod:`importlib.resources`, so they work from an installed wheel.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.core.config import (
    TRAIN_SEED,
    RunConfig,
    from_dict,
    load_config,
    override,
    run_identity,
)
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json
from neuroflock.core.progress import ControllerBars
from neuroflock.core.version import __version__
from neuroflock.learning.modelio import read_meta, shipped_models
from neuroflock.workflows.compare_plants import compare_plants
from neuroflock.workflows.dagger import dagger
from neuroflock.workflows.dataset.generation import generate
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.evaluate import SAFETY_SEP, evaluate, parse_controllers
from neuroflock.workflows.pool import run_jobs
from neuroflock.workflows.report.page import write_report
from neuroflock.workflows.report.tables import SEED_SUFFIX
from neuroflock.workflows.robustness import parse_sweep, perturb_sweep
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
WALL_FILE = "wall.json"
"""In a reproduce folder: the wall time of every invocation that wrote into it."""

# Set per model by the profile's per-architecture fields, so [train] may not set them.
_PER_MODEL = ("arch", "seed", "epochs", "budget_minutes")
_BUDGET_KEYS = ("minutes", "epochs", "dagger_rounds", "dagger_epochs")
"""Per architecture ``ARCH_KEY``: the Profile fields of :meth:`Profile.budget`, in order."""
BUDGET_FIELDS = tuple(f"{arch}_{key}" for arch in ARCHS for key in _BUDGET_KEYS)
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


def eval_specs(profile: Profile, key: str, models: list[Path]) -> list[str]:
    """The controllers of evaluation ``key``: the baselines, each DNC of ``models``,
    their seed ensembles, and (in ``filtered_evaluations``) every baseline and single
    DNC again behind the safety filter (``NAME@cbf``)."""
    dncs = [*map(str, models), *seed_ensembles(models)]
    specs = [*profile.baselines] + [f"dnc:{m}" for m in dncs]
    if key in profile.filtered_evaluations:
        singles = [*profile.baselines] + [f"dnc:{m}" for m in models]
        specs += [f"{s}{SAFETY_SEP}cbf" for s in singles]
    return specs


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
        done = _read_marker(marker, log)
        if done.get("hash") == h:
            log(f"skip {folder.name}: done with the same config")
            return False
        if done.get("base") != base:
            shutil.rmtree(folder)
    started = folder / "stage-started.json"
    if started.exists() and _read_marker(started, log).get("base") != base:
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


def _read_marker(path: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """A stage marker's content; {} (the stage reruns from scratch) when it cannot be
    read, and ``log`` says so: a damaged marker is never taken as done in silence."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        log(f"{path} unreadable ({type(exc).__name__}: {exc}): the stage runs again")
        return {}
    if not isinstance(doc, dict):
        log(f"{path} unreadable (a JSON {type(doc).__name__}): the stage runs again")
        return {}
    return doc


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
        head = self._count(f"{folder.parent.name}/{folder.name}")
        self.say(head)
        t = time.perf_counter()
        ran = run_stage(folder, spec, work, self.say, resumable)
        self._ended(head, ran, time.perf_counter() - t)
        return ran

    def _count(self, name: str) -> str:
        """Count one more stage; its head, ``[k/n] NAME``."""
        self.done += 1
        return f"[{self.done}/{max(self.total, self.done)}] {name}"

    def _ended(self, head: str, ran: bool, seconds: float) -> None:
        so_far = (time.perf_counter() - self.t0) / 60
        self.say(
            f"{head}: {'done' if ran else 'skipped'} in {seconds:.0f} s ({so_far:.1f} min so far)"
        )

    def run_all(self, jobs: list[StageJob], workers: int) -> None:
        """Run ``jobs``, ``workers`` at a time in spawned processes (one: here, in
        order). Stages already done are skipped here, without a process."""
        todo = []
        for job in jobs:
            if stage_done(job.folder, job.spec):
                self(job.folder, job.spec, job.work, job.resumable)  # says skipped
            else:
                todo.append(job)
        if workers == 1 or len(todo) <= 1:
            for job in todo:
                self(job.folder, job.spec, job.work, job.resumable)
            return
        names = [job.name for job in todo]
        self.say(f"{len(todo)} stages, {min(workers, len(todo))} at a time: {', '.join(names)}")

        def done(name: str, result: tuple[bool, float]) -> None:
            self._ended(self._count(name), *result)

        run_jobs([(job.name, job) for job in todo], workers, done)


@dataclass(frozen=True)
class StageJob:
    """A stage that can run in another process: :func:`run_stage` of ``folder``, ``spec``
    and ``work`` (picklable: a module-level function or a partial of one)."""

    folder: Path
    spec: dict[str, Any]
    work: Callable[[Path], None]
    resumable: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """``PARENT/FOLDER``, e.g. ``models/basic-dnn-s0``."""
        return f"{self.folder.parent.name}/{self.folder.name}"

    def __call__(self) -> tuple[bool, float]:
        """Run the stage; (whether it ran, its seconds)."""
        t = time.perf_counter()
        ran = run_stage(self.folder, self.spec, self.work, _say, self.resumable)
        return ran, time.perf_counter() - t


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def stage_done(folder: Path, spec: dict[str, Any]) -> bool:
    """Whether ``folder/stage.json`` records ``spec`` as done (:func:`run_stage` would
    skip it)."""
    try:
        return json.loads((folder / "stage.json").read_text()).get("hash") == _hash(spec)
    except (OSError, ValueError, AttributeError):
        return False


class WallClock:
    """The wall time of a reproduce invocation, kept in ``path`` (``wall.json``) beside
    every earlier invocation's: rewritten every ``every`` seconds while it runs, so a
    killed invocation counts up to its last write, and once more when it ends.
    """

    def __init__(self, path: Path, workers: int, every: float = 30.0) -> None:
        self.path = path
        self.workers = workers
        self.every = every
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def earlier(self) -> list[dict[str, Any]]:
        """The invocations recorded before this one (none if the file is unreadable)."""
        try:
            entries = json.loads(self.path.read_text())["invocations"]
        except (OSError, ValueError, KeyError, TypeError):
            return []
        return [e for e in entries if isinstance(e, dict) and e.get("started") != self.started]

    def write(self, finished: bool = False) -> None:
        """Record this invocation's seconds so far."""
        entry = {
            "started": self.started,
            "seconds": round(time.perf_counter() - self.t0, 1),
            "finished": finished,
            "workers": self.workers,
            "version": __version__,
        }
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_json(self.path, {"invocations": [*self.earlier(), entry]})

    def start(self) -> None:
        """Write now and then every ``every`` seconds, from a daemon thread."""
        self.write()

        def beat() -> None:
            while not self._stop.wait(self.every):
                self.write()

        self._thread = threading.Thread(target=beat, name="neuroflock-wall", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the heartbeat and write the final figure."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.write(finished=True)

    def summary(self) -> str:
        """One sentence for the report: this invocation's wall time and the folder's."""
        now = time.perf_counter() - self.t0
        before = self.earlier()
        total = now + sum(float(e.get("seconds", 0.0)) for e in before)
        text = f"Wall time of this invocation {now / 60:.1f} min ({self.workers} workers)"
        if before:
            text += (
                f"; of all {len(before) + 1} invocations that wrote this folder "
                f"{total / 60:.1f} min (a resumed invocation counts only its own time)"
            )
        return text + "."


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


def reproduce(
    profile_name: str | Profile,
    out: str | Path,
    *,
    config_dir: Traversable | Path = CONFIG_DIR,
    log: Callable[[str], None] | None = None,
    only: tuple[str, ...] = (),
    train_seeds: int | None = None,
    workers: int | None = None,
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
    alone the timed ones (step times) and the flock-size sweep.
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
    workers = profile.workers if workers is None else workers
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
    robust = profile.robustness_evaluation in keys and bool(profile.robustness_sweeps)
    # The chain check goes with the basic evaluation (``--only fig5`` trains nothing).
    chained = profile.chain_check and "basic" in keys
    n_stages = planned_stages(profile, scenarios, keys, fig5, shipped, sized, chained, robust)
    stage = Stages(n_stages, say)
    clock = WallClock(root / WALL_FILE, workers)
    clock.start()
    try:
        return _reproduce(
            profile,
            root,
            config_dir,
            say,
            keys,
            fig5,
            scenarios,
            shipped,
            sized,
            chained,
            stage,
            workers,
            clock,
        )
    finally:
        clock.stop()


def _reproduce(
    profile: Profile,
    root: Path,
    config_dir: Traversable | Path,
    say: Callable[[str], None],
    keys: list[str],
    fig5: bool,
    scenarios: list[str],
    shipped: dict[str, list[Path]],
    sized: bool,
    chained: bool,
    stage: Stages,
    workers: int,
    clock: WallClock,
) -> Path:
    """The body of :func:`reproduce`, its arguments checked."""
    evaluations = profile.evaluations
    models: dict[str, list[Path]] = {}
    train_jobs: list[StageJob] = []

    def data_and_models(
        scen: str, data_cfg: RunConfig, names: list[tuple[str, str, int]]
    ) -> list[Path]:
        """Run ``data/SCEN`` now; queue its model stages in ``train_jobs``."""
        paths, jobs = _data_and_models(root, scen, data_cfg, names, profile, workers, say, stage)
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
        models[scen] = data_and_models(scen, data_config(scen), model_names(profile, scen))
    model3d: Path | None = None
    if fig5:
        if shipped.get("basic3d"):
            model3d = shipped["basic3d"][0]
        else:
            base = paper_config(profile.fig5_config, config_dir)
            data_cfg = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
            (model3d,) = data_and_models("basic3d", data_cfg, [("basic3d-dnn", "dnn", 0)])
    chain_model: Path | None = None
    if chained:
        # Data, a small DNN (fit and DAgger at the profile's budgets) and its evaluation
        # on the basic scenario: the chain end to end, not a paper claim.
        say("== chain check: a small basic DNN trained end to end in this run")
        (chain_model,) = data_and_models(
            "basic", data_config("basic"), [("chain-basic-dnn", "dnn", 0)]
        )
    # Longest first, so that the last job to start is a short one (LSTMs cost more).
    train_jobs.sort(key=lambda j: j.spec["train"]["arch"] != "lstm")
    stage.run_all(train_jobs, workers)

    evals: dict[str, Path] = {}
    eval_jobs: list[StageJob] = []
    for key in keys:
        cfg = eval_config(key, profile, config_dir)
        scen = evaluations[key][1]
        specs = eval_specs(profile, key, models[scen])
        labels = [c.label for c in parse_controllers(",".join(specs))]
        say(f"== evaluate {key}: {', '.join(labels)} ({cfg.runs} runs each)")
        spec = {
            "stage": "eval",
            "config": run_identity(cfg),
            "controllers": specs,
            "models": [_model_hash(m) for m in models[scen]],
            "animate": profile.animate,
            # Step times only where the timing table reads them (each costs a compile).
            "timed": key in profile.timed_evaluations,
        }
        folder = root / "eval" / key
        work = _evaluation_work(cfg, specs, profile.animate, key, spec["timed"])
        eval_jobs.append(StageJob(folder, spec, work))
        evals[key] = folder
    if fig5 and model3d is not None:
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
            "model": _model_hash(model3d),
            # fig5.json's bias-corrected means and intervals (#31): a folder written
            # before them reruns this stage instead of keeping intervals the report
            # does not show.
            "estimate": "bias-corrected",
        }
        eval_jobs.append(
            StageJob(folder, spec, functools.partial(_fig5_work, cfg=cfg, specs=specs))
        )
        evals["fig5"] = folder
    if chain_model is not None:
        cfg = dataclasses.replace(eval_config("basic", profile, config_dir), runs=CHAIN_RUNS)
        specs = [f"dnc:{chain_model}"]
        spec = {
            "stage": "eval",
            "config": run_identity(cfg),
            "controllers": specs,
            "models": [_model_hash(chain_model)],
            "animate": False,
        }
        chain_folder = root / "eval" / "chain"
        eval_jobs.append(StageJob(chain_folder, spec, _evaluation_work(cfg, specs, False, "chain")))
    # Step times are measured with the machine to this process: timed stages run alone.
    timed = [j for j in eval_jobs if j.spec.get("timed")]
    stage.run_all([j for j in eval_jobs if not j.spec.get("timed")], workers)
    stage.run_all(timed, 1)
    timings: list[dict[str, Any]] = []
    for key in keys:
        if key in profile.timed_evaluations:
            rows = json.loads((evals[key] / "evaluation.json").read_text())["rows"]
            timings += [
                {"label": f"{label} ({key})", "step_ms": r["step_ms"]} for label, r in rows.items()
            ]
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
                "config": run_identity(cfg),
                "sizes": list(profile.sizes),
                "controllers": specs,
                "models": [_model_hash(m) for m in sweep],
            },
            _sizes_work(cfg, specs, profile.sizes),
        )
        sizes_rows = json.loads((folder / "sizes.json").read_text())["rows"]
        sizes_plot = folder / "sizes_ms.png"
    robust_folder = None
    rkey = profile.robustness_evaluation
    if rkey in keys and profile.robustness_sweeps:
        cfg = dataclasses.replace(
            eval_config(rkey, profile, config_dir), runs=profile.robustness_runs
        )
        swept = models[evaluations[rkey][1]]
        specs = [*profile.baselines] + [f"dnc:{m}" for m in swept]
        robust_folder = root / "eval" / "robustness"
        say(f"== robustness {', '.join(profile.robustness_sweeps)}: {rkey}")
        stage(
            robust_folder,
            {
                "stage": "robustness",
                "config": run_identity(cfg),
                "sweeps": list(profile.robustness_sweeps),
                "controllers": specs,
                "models": [_model_hash(m) for m in swept],
            },
            _robustness_work(cfg, specs, profile.robustness_sweeps),
        )
    chain = (root / "eval" / "chain") if chain_model is not None else None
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
    # Every model's folder and, for the shipped ones, their name: the header states
    # each model's origin from these, not from where it guesses a folder to be.
    every = [*(m for ms in models.values() for m in ms), model3d, chain_model]
    given = {_model_name(m): m for m in every if m is not None}
    ships = {m.name: m.name for ms in shipped.values() for m in ms}
    return write_report(
        root,
        evals,
        profile=profile.name,
        description=profile_summary(profile),
        notes=notes,
        timing_rows=timings,
        sizes_rows=sizes_rows,
        sizes_plot=sizes_plot,
        robustness=robust_folder,
        models=given,
        shipped=ships,
        chain=chain,
    )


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


def _model_name(model: Path) -> str:
    """The name of a model folder as its DNC label has it (``models/NAME/model`` or
    ``NAME``), see :class:`~neuroflock.workflows.evaluate.ControllerSpec`."""
    return model.parent.name if model.name == "model" else model.name


def _evaluate_stage(
    folder: Path, *, cfg: RunConfig, specs: list[str], animate: bool, name: str, timed: bool
) -> None:
    """An evaluation stage's work: every controller of ``specs`` with a progress bar
    each (``NAME: LABEL``), closed before the stage reports its end."""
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


def _evaluation_work(
    cfg: RunConfig, specs: list[str], animate: bool, name: str, timed: bool = False
) -> Callable[[Path], None]:
    """The (picklable) work of an evaluation stage, see :func:`_evaluate_stage`."""
    return functools.partial(
        _evaluate_stage, cfg=cfg, specs=list(specs), animate=animate, name=name, timed=timed
    )


def _fig5_work(folder: Path, *, cfg: RunConfig, specs: list[str]) -> None:
    """Fig. 5's stage: the controllers on point masses and quadrotors."""
    compare_plants(cfg, parse_controllers(",".join(specs)), folder)


def _sizes_work(cfg: RunConfig, specs: list[str], sizes: tuple[int, ...]) -> Callable[[Path], None]:
    """The work of the size-sweep stage, with a progress bar per (size, controller)."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix="sizes: ")
        try:
            size_sweep(cfg, parse_controllers(",".join(specs)), sizes, folder, progress=bars)
        finally:
            bars.close()

    return work


def _robustness_work(
    cfg: RunConfig, specs: list[str], sweeps: tuple[str, ...]
) -> Callable[[Path], None]:
    """The robustness stage's work: each sweep into one folder (shared level-0 rows;
    a killed stage resumes from its finished rows)."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix="robustness: ")
        try:
            for text in sweeps:
                kind, levels = parse_sweep(text)
                perturb_sweep(
                    cfg, parse_controllers(",".join(specs)), kind, levels, folder, progress=bars
                )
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
        # The paper's rows only: a set model (#27) is not the paper's DNC, and its rows of
        # their own in the report are not built yet.
        # Nor is a model trained under perturbations (#29: docs/robustness.md).
        if doc.get("dagger_perturb"):
            continue
        if doc["scenario"]["name"] in scenarios and doc["architecture"]["arch"] in ARCHS:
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
    round, also the rounds a resumed stage kept from an earlier session); the stage's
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


def _model_hash(model: Path) -> str:
    meta = model / "model.json"
    return hashlib.sha256(meta.read_bytes()).hexdigest() if meta.exists() else ""


def _train_work(
    folder: Path,
    *,
    data_dir: Path,
    cfg: TrainConfig,
    rounds: int,
    runs: int,
    epochs: int,
) -> None:
    """A model stage's work: the first fit on ``data_dir/store``, then ``rounds``
    DAgger rounds of ``runs`` flocks and ``epochs`` epochs each."""
    ds = open_dataset(data_dir / "store")
    model = fit(ds.features, ds.labels, ds.meta, cfg, folder / "model")
    if rounds:
        dagger(model, ds, cfg, folder / "model", rounds=rounds, runs=runs, epochs=epochs)


def _data_and_models(
    root: Path,
    scen: str,
    data_cfg: RunConfig,
    names: list[tuple[str, str, int]],
    profile: Profile,
    workers: int,
    say: Callable[[str], None],
    stage: Stages | None = None,
) -> tuple[list[Path], list[StageJob]]:
    """Run stage ``data/SCEN`` (CMPC on the training seed); return the model paths and
    the stages ``models/NAME`` that train them (for :meth:`Stages.run_all`).

    ``stage`` runs the data stage (counted and timed); None: plain :func:`run_stage`."""
    if stage is None:
        stage = Stages(0, say)  # no planned total: its counter reads [k/k]

    data_cfg = dataclasses.replace(data_cfg, controller="cmpc", seed=TRAIN_SEED, first_run=0)
    # The teacher's own settings (DAgger labels with the dataset's config, so they too).
    data_cfg = profile.teacher_config(scen, data_cfg)
    data_dir = root / "data" / scen
    say(f"== data {scen}: {data_cfg.runs} CMPC runs x {data_cfg.time:g} time units")
    stage(
        data_dir,
        {"stage": "data", "config": run_identity(data_cfg), "chunk_runs": profile.chunk_runs},
        lambda folder: generate(
            data_cfg, folder / "store", chunk_runs=profile.chunk_runs, workers=workers
        ),
    )
    paths, jobs = [], []
    for name, arch, seed in names:
        minutes, epochs, rounds, retrain_epochs = profile.budget(arch, scen)
        # The profile's [train] overrides, completed per model: the spec hashes all of it.
        tcfg = dataclasses.replace(
            profile.train_for(scen), arch=arch, seed=seed, budget_minutes=minutes, epochs=epochs
        )
        say(f"== train {name}: {arch}, {minutes:g} min budget per fit")
        mdir = root / "models" / name
        spec = {
            "stage": "train",
            "train": config_identity(tcfg),
            "dagger": [profile.dagger_runs, retrain_epochs],
            "dagger_rounds": rounds,
            # The LSTM's minibatch became batch // window windows (was: batch windows).
            **({"minibatch": "samples"} if arch == "lstm" else {}),
            "data": _hash({"c": run_identity(data_cfg)}),
        }
        work = functools.partial(
            _train_work,
            data_dir=data_dir,
            cfg=tcfg,
            rounds=rounds,
            runs=profile.dagger_runs,
            epochs=retrain_epochs,
        )
        # Kept DAgger rounds are reused when only their number changes.
        jobs.append(StageJob(mdir, spec, work, resumable=("dagger_rounds",)))
        paths.append(mdir / "model")
    return paths, jobs
