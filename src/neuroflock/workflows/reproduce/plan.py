"""``neuroflock reproduce --plan``: the stage graph of a profile, each stage's estimated
cost, the critical path, and how long N workers (local processes or Ray nodes) would take.

The graph holds the stages :func:`neuroflock.workflows.reproduce.orchestrate.reproduce` runs (the
same folders, the same count as :func:`~neuroflock.workflows.reproduce.orchestrate.planned_stages`),
each with the stages whose outputs it reads:

- ``data/SCEN``: none; ``models/NAME``: its scenario's data;
- ``eval/KEY``, ``eval/sizes``, ``eval/robustness``: the models they fly (none for a
  shipped model); ``eval/fig5``: the 3D model; ``eval/chain``: the chain check's model.

Costs are estimates, good to a factor of about two on the 2-core machine they were
calibrated on (docs/cluster.md compares them with measured runs):

- training: per fit, epochs x optimiser steps x seconds per step (:data:`STEP_SECONDS`,
  one XLA thread), capped by the profile's minutes per fit, plus each DAgger round's
  rollout and CMPC labels (:data:`LABEL_SECONDS`) and the compiles (the first fit, the
  first retraining, and every one whose data shapes change);
- data generation: CMPC's flocks x control steps at :data:`LABEL_SECONDS`;
- evaluations, the size sweep, Fig. 5 and robustness: :func:`neuroflock.core.budget.
  run_estimate` per controller plus a compile each (:data:`COMPILE_SECONDS`).

Memory per stage (bytes, the peak resident estimate Ray tasks declare): the budget
module's estimate of an evaluation's controllers, of a data chunk, and of a training's
data plus its DAgger aggregate (as ``neuroflock train`` checks it).

Two schedules are estimated for N workers, both greedy list scheduling (the ready stage
with the longest remaining path first): ``graph``, only the dependencies (what a
scheduler following the graph could reach), and ``reproduce``, the order the stage
runner keeps today (all data, one stage at a time with its chunks spread; then every
model; then the untimed evaluations; the timed ones, the size sweep and robustness one
at a time, so that step times are not shared).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from neuroflock.core.budget import RUNTIME_BYTES, fmt_bytes, run_estimate, sequence_estimate
from neuroflock.core.config import TRAIN_SEED, RunConfig
from neuroflock.learning.features import feature_size
from neuroflock.scenarios import scenario_of
from neuroflock.workflows.evaluate import parse_controllers
from neuroflock.workflows.reproduce import orchestrate, profiles
from neuroflock.workflows.robustness import parse_sweep
from neuroflock.workflows.sizes import MPC_MAX_AGENTS, MPC_NAMES

STEP_SECONDS = {"dnn": 1.55e-3, "lstm": 3.5e-3}
"""Seconds per optimiser step with one XLA thread on this project's 2-core machine: a DNN
step 1.55 ms (docs/learning.md 2e), an LSTM epoch of 2000 steps 7 s."""
LABEL_SECONDS = 1.9e-3
"""Seconds per (flock, control step) of a DAgger round's learner rollout and CMPC labels
at 30 agents (10 flocks x 334 steps took 6.3 s, docs/learning.md 2e); scaled with the
square of the agents (CMPC's pair terms). Also used for CMPC's training data."""
COMPILE_SECONDS = 6.0
"""Seconds of tracing and compiling per fit or controller (a rough, warm-cache figure)."""
SAFETY_FACTOR = 3.0
"""An ``@cbf`` row (the safety filter's QP each step) against its controller alone."""
WORKERS = (1, 2, 4, 8)
"""Worker counts the plan estimates."""
_PHASES = ("data", "train", "eval", "timed", "sizes", "robustness")
"""The stage runner's phases, in order (``reproduce`` schedule)."""


@dataclass(frozen=True)
class PlanStage:
    """One stage of the graph."""

    name: str
    """``PARENT/FOLDER`` as the stage runner names it, e.g. ``models/basic-dnn-s0``."""
    kind: str
    """``data``, ``train``, ``eval``, ``fig5``, ``sizes`` or ``robustness``."""
    deps: tuple[str, ...]
    """Stages whose outputs this one reads."""
    seconds: float
    """Estimated wall seconds on one CPU (one XLA thread)."""
    memory: int
    """Estimated peak resident bytes."""
    phase: str
    """The stage runner's phase (:data:`_PHASES`)."""
    parallel: int = 1
    """Workers the stage itself can use (a data stage's chunks), 1 otherwise."""
    measured: float | None = None
    """Seconds of a finished stage of the same name in the plan's output folder."""

    @property
    def cost(self) -> float:
        """The seconds the schedules use: measured where known, else the estimate."""
        return self.estimate if self.measured is None else self.measured

    @property
    def estimate(self) -> float:
        return self.seconds


@dataclass
class Plan:
    """The stages of one ``reproduce`` invocation and their schedule estimates."""

    profile: str
    stages: list[PlanStage] = field(default_factory=list)

    def by_name(self) -> dict[str, PlanStage]:
        return {s.name: s for s in self.stages}

    def order(self) -> list[PlanStage]:
        """The stages in a topological order (every stage after its dependencies);
        ValueError on a cycle or an unknown dependency."""
        names = self.by_name()
        for s in self.stages:
            missing = [d for d in s.deps if d not in names]
            if missing:
                raise ValueError(f"stage {s.name} depends on unknown {', '.join(missing)}")
        out: list[PlanStage] = []
        state: dict[str, int] = {}

        def visit(s: PlanStage) -> None:
            if state.get(s.name) == 2:
                return
            if state.get(s.name) == 1:
                raise ValueError(f"the stage graph has a cycle through {s.name}")
            state[s.name] = 1
            for d in s.deps:
                visit(names[d])
            state[s.name] = 2
            out.append(s)

        for s in self.stages:
            visit(s)
        return out

    def _tails(self) -> dict[str, float]:
        """Per stage, the seconds of the longest path from its start to the end."""
        users: dict[str, list[str]] = {s.name: [] for s in self.stages}
        for s in self.stages:
            for d in s.deps:
                users[d].append(s.name)
        tail: dict[str, float] = {}
        for s in reversed(self.order()):
            tail[s.name] = s.cost + max((tail[u] for u in users[s.name]), default=0.0)
        return tail

    def critical_path(self) -> tuple[float, list[str]]:
        """(seconds, stage names) of the longest dependency chain: no number of
        workers runs the graph faster than this."""
        if not self.stages:
            return 0.0, []
        names, tail = self.by_name(), self._tails()
        users: dict[str, list[str]] = {s.name: [] for s in self.stages}
        for s in self.stages:
            for d in s.deps:
                users[d].append(s.name)
        roots = [s.name for s in self.stages if not s.deps]
        node = max(roots, key=lambda n: tail[n])
        path = [node]
        while users[node]:
            node = max(users[node], key=lambda n: tail[n])
            path.append(node)
        return tail[path[0]], [names[n].name for n in path]

    def total(self) -> float:
        """Seconds of every stage one after another (one worker)."""
        return sum(s.cost for s in self.stages)

    def schedule(self, workers: int, phased: bool = False) -> float:
        """Makespan (seconds) of greedy list scheduling on ``workers`` workers.

        ``phased``: the order the stage runner keeps (:data:`_PHASES`; a phase starts
        when the one before it has ended; data, timed evaluations, the size sweep and
        robustness one at a time, a data stage over ``min(workers, parallel)``)."""
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        if not phased:
            return _list_schedule(self.stages, workers, self._tails())
        t = 0.0
        for phase in _PHASES:
            group = [s for s in self.stages if s.phase == phase]
            if phase in ("train", "eval"):
                t += _list_schedule(group, workers, self._tails(), inside=True)
            else:
                t += sum(s.cost / min(workers, s.parallel) for s in group)
        return t


def _list_schedule(
    stages: list[PlanStage], workers: int, tail: dict[str, float], inside: bool = False
) -> float:
    """Makespan of ``stages`` on ``workers``: whenever a worker is free, start the ready
    stage with the longest tail. ``inside``: dependencies outside ``stages`` count as
    done (an earlier phase)."""
    names = {s.name for s in stages}
    done_at: dict[str, float] = {}
    pending = sorted(stages, key=lambda s: -tail[s.name])
    free = [0.0] * workers
    while pending:
        w = min(range(workers), key=lambda i: free[i])

        def ready_at(s: PlanStage) -> float | None:
            deps = [d for d in s.deps if d in names or not inside]
            if any(d not in done_at for d in deps):
                return None
            return max((done_at[d] for d in deps), default=0.0)

        ready = [(s, r) for s in pending if (r := ready_at(s)) is not None]
        # The longest tail among stages ready by the time the worker is free; if none
        # is, the one that becomes ready first.
        now = [x for x in ready if x[1] <= free[w]]
        s, r = max(now, key=lambda x: tail[x[0].name]) if now else min(ready, key=lambda x: x[1])
        start = max(free[w], r)
        free[w] = done_at[s.name] = start + s.cost
        pending.remove(s)
    return max(done_at.values(), default=0.0)


def _cmpc_seconds(flocks: int, steps: int, agents: int) -> float:
    """CMPC-labelled flocks' seconds at :data:`LABEL_SECONDS`."""
    return flocks * steps * LABEL_SECONDS * (agents / 30.0) ** 2


def _fit_seconds(
    tcfg: Any,
    epochs: int,
    runs: int,
    steps_per_run: int,
    agents: int,
    minutes: float,
    compiled: bool = False,
) -> float:
    """One fit: ``epochs`` epochs on ``runs`` runs, capped by ``minutes``; a compile
    unless ``compiled`` (a retraining with fixed ``epoch_steps`` reuses its program; on
    passes over the growing aggregate every round has new shapes)."""
    if tcfg.epoch_steps:
        steps = tcfg.epoch_steps
    else:
        train_runs = max(1, runs - max(1, round(tcfg.val_fraction * runs)))
        steps = max(1, train_runs * steps_per_run * agents // tcfg.batch)
    seconds = epochs * steps * STEP_SECONDS[tcfg.arch]
    compile_s = 0.0 if compiled and tcfg.epoch_steps else COMPILE_SECONDS
    return compile_s + min(seconds, minutes * 60.0 if minutes else seconds)


def train_seconds(profile: profiles.Profile, scen: str, arch: str, data_cfg: RunConfig) -> float:
    """Estimated seconds of one model stage: the first fit and every DAgger round."""
    minutes, epochs, rounds, retrain = profile.budget(arch, scen)
    tcfg = dataclasses.replace(profile.train_for(scen), arch=arch)
    k, n = data_cfg.control_steps, data_cfg.scenario.agents
    total = _fit_seconds(tcfg, epochs, data_cfg.runs, k, n, minutes)
    for r in range(1, rounds + 1):
        total += _cmpc_seconds(profile.dagger_runs, k, n)
        runs = data_cfg.runs + r * profile.dagger_runs
        total += _fit_seconds(tcfg, retrain, runs, k, n, minutes, compiled=r > 1)
    return total


def train_memory(profile: profiles.Profile, scen: str, arch: str, data_cfg: RunConfig) -> int:
    """Estimated peak bytes of one model stage: its data and DAgger aggregate, twice
    (the float32 splits beside the buffers; ``neuroflock train``'s estimate)."""
    _, _, rounds, _ = profile.budget(arch, scen)
    scenario = scenario_of(data_cfg)
    per_run = data_cfg.control_steps * data_cfg.scenario.agents
    per_run *= (feature_size(scenario) + scenario.dim) * 4
    return RUNTIME_BYTES + 2 * (data_cfg.runs + rounds * profile.dagger_runs) * per_run


def _controllers_seconds(cfg: RunConfig, specs: Iterable[str], runs: int | None = None) -> float:
    dim = scenario_of(cfg).dim
    total = 0.0
    for spec in parse_controllers(",".join(specs)):
        one = run_estimate(spec.config(cfg), dim, runs=runs).seconds + COMPILE_SECONDS
        total += one * (SAFETY_FACTOR if spec.safety else 1.0)
    return total


def _controllers_memory(cfg: RunConfig, specs: Iterable[str]) -> int:
    dim = scenario_of(cfg).dim
    ests = [run_estimate(s.config(cfg), dim) for s in parse_controllers(",".join(specs))]
    return sequence_estimate(ests, "evaluation", keep_results=True).memory


def build_plan(
    profile_name: str | profiles.Profile,
    *,
    only: tuple[str, ...] = (),
    train_seeds: int | None = None,
    out: str | Path | None = None,
    config_dir: Traversable | Path = profiles.CONFIG_DIR,
) -> Plan:
    """The stage graph of ``reproduce(profile_name, out, only=..., train_seeds=...)``.

    ``out``: a report folder; stages it records as done (``stage.json``) carry their
    measured seconds (:attr:`PlanStage.measured`), which the schedules then use."""
    profile, keys, fig5, scenarios, shipped = orchestrate.select(profile_name, only, train_seeds)
    root = Path(out) if out is not None else Path("REPORT")
    b = _Builder(profile, root, config_dir)
    for scen in scenarios:
        if shipped.get(scen):
            b.models[scen] = shipped[scen]
        else:
            b.data_and_models(scen, b.data_config(scen), profiles.model_names(profile, scen))
    model3d: Path | None = None
    if fig5:
        if shipped.get("basic3d"):
            model3d = shipped["basic3d"][0]
        else:
            base = profiles.paper_config(profile.fig5_config, config_dir)
            cfg3 = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
            b.data_and_models("basic3d", cfg3, [("basic3d-dnn", "dnn", 0)])
            model3d = b.models.pop("basic3d")[0]
    chain_model: Path | None = None
    if profile.chain_check and "basic" in keys:
        before = list(b.models.get("basic", []))
        b.data_and_models("basic", b.data_config("basic"), [("chain-basic-dnn", "dnn", 0)])
        chain_model = b.models["basic"][-1]
        b.models["basic"] = before
    for key in keys:
        b.evaluation(key)
    if model3d is not None:
        b.fig5(model3d)
    if chain_model is not None:
        b.chain(chain_model)
    if profile.sizes_evaluation in keys and profile.sizes:
        b.sizes()
    if profile.robustness_evaluation in keys and profile.robustness_sweeps:
        b.robustness()
    plan = Plan(profile.name)
    done = b.stages.values()
    plan.stages = [_with_measured(s, root) for s in done] if out else list(done)
    return plan


class _Builder:
    """The stages of one plan as :func:`build_plan` adds them, in reproduce's order."""

    def __init__(self, profile: profiles.Profile, root: Path, config_dir: Traversable | Path):
        self.profile = profile
        self.root = root
        self.config_dir = config_dir
        self.stages: dict[str, PlanStage] = {}
        self.models: dict[str, list[Path]] = {}
        """Per scenario, the model paths its evaluations fly."""
        self.model_stage: dict[Path, str] = {}
        """The stage that trains each model path (none for a shipped one)."""

    def add(self, stage: PlanStage) -> None:
        # The chain check's data folder is its scenario's (data/basic): one stage.
        self.stages.setdefault(stage.name, stage)

    def deps(self, paths: Iterable[Path]) -> tuple[str, ...]:
        return tuple(self.model_stage[p] for p in paths if p in self.model_stage)

    def config(self, key: str, **changes: Any) -> RunConfig:
        cfg = profiles.eval_config(key, self.profile, self.config_dir)
        return dataclasses.replace(cfg, **changes) if changes else cfg

    def data_config(self, scen: str) -> RunConfig:
        p = self.profile
        return self.config(scen, runs=p.data_runs, time=p.data_time)

    def data_and_models(self, scen: str, cfg: RunConfig, names: list[tuple[str, str, int]]) -> None:
        p = self.profile
        cfg = p.teacher_config(
            scen, dataclasses.replace(cfg, controller="cmpc", seed=TRAIN_SEED, first_run=0)
        )
        data = f"data/{scen}"
        chunks = -(-cfg.runs // p.chunk_runs)
        seconds = COMPILE_SECONDS + _cmpc_seconds(cfg.runs, cfg.control_steps, cfg.scenario.agents)
        memory = run_estimate(cfg, scenario_of(cfg).dim, runs=p.chunk_runs).memory
        self.add(PlanStage(data, "data", (), seconds, memory, "data", parallel=chunks))
        for name, arch, _ in names:
            seconds, memory = train_seconds(p, scen, arch, cfg), train_memory(p, scen, arch, cfg)
            self.add(PlanStage(f"models/{name}", "train", (data,), seconds, memory, "train"))
            path = self.root / "models" / name / "model"
            self.models.setdefault(scen, []).append(path)
            self.model_stage[path] = f"models/{name}"

    def evaluation(self, key: str) -> None:
        p = self.profile
        cfg = self.config(key)
        models = self.models[p.evaluations[key][1]]
        specs = orchestrate.eval_specs(p, key, models)
        timed = key in p.timed_evaluations
        seconds = _controllers_seconds(cfg, specs) + (COMPILE_SECONDS * len(specs) if timed else 0)
        memory = _controllers_memory(cfg, specs)
        kind = "timed" if timed else "eval"
        self.add(PlanStage(f"eval/{key}", "eval", self.deps(models), seconds, memory, kind))

    def fig5(self, model3d: Path) -> None:
        p = self.profile
        cfg = dataclasses.replace(
            profiles.paper_config(p.fig5_config, self.config_dir),
            runs=p.fig5_runs,
            time=p.fig5_time,
        )
        specs = ["cmpc", f"dnc:{model3d}"]
        point = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, kind="point"))
        seconds = _controllers_seconds(cfg, specs) + _controllers_seconds(point, specs)
        memory = _controllers_memory(cfg, specs)
        self.add(PlanStage("eval/fig5", "fig5", self.deps([model3d]), seconds, memory, "eval"))

    def chain(self, model: Path) -> None:
        cfg = self.config("basic", runs=profiles.CHAIN_RUNS)
        specs = [f"dnc:{model}"]
        seconds, memory = _controllers_seconds(cfg, specs), _controllers_memory(cfg, specs)
        self.add(PlanStage("eval/chain", "eval", self.deps([model]), seconds, memory, "eval"))

    def _sweep(self, kind: str) -> tuple[RunConfig, list[Path], list[str]]:
        """The config, models and controllers of sweep stage ``eval/KIND``, as run."""
        key, cfg = orchestrate.sweep_config(self.profile, kind, self.config_dir)
        models = self.models[self.profile.evaluations[key][1]]
        return cfg, models, orchestrate.sweep_specs(self.profile, models)

    def sizes(self) -> None:
        p = self.profile
        cfg, models, specs = self._sweep("sizes")
        seconds, memory = 0.0, RUNTIME_BYTES
        for n in p.sizes:
            # size_sweep's defaults: 2 flocks from 500 agents, no MPC above its cap.
            at = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, agents=n))
            runs = 2 if n >= 500 else cfg.runs
            kept = [s for s in specs if not (s.split(":")[0] in MPC_NAMES and n > MPC_MAX_AGENTS)]
            seconds += _controllers_seconds(at, kept, runs=runs) + COMPILE_SECONDS * len(kept)
            memory = max(memory, _controllers_memory(at, kept[:1]))
        self.add(PlanStage("eval/sizes", "sizes", self.deps(models), seconds, memory, "sizes"))

    def robustness(self) -> None:
        p = self.profile
        cfg, models, specs = self._sweep("robustness")
        # Level 0 is shared between the sweeps: one pass of it, then the other levels.
        levels = 1 + sum(len([x for x in parse_sweep(t)[1] if x != 0]) for t in p.robustness_sweeps)
        seconds = levels * _controllers_seconds(cfg, specs)
        memory = _controllers_memory(cfg, specs)
        deps = self.deps(models)
        self.add(PlanStage("eval/robustness", "robustness", deps, seconds, memory, "robustness"))


def _with_measured(stage: PlanStage, root: Path) -> PlanStage:
    """``stage`` with the seconds its finished ``stage.json`` under ``root`` records."""
    try:
        doc = json.loads((root / stage.name / "stage.json").read_text())
        seconds = float(doc["seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return stage
    return dataclasses.replace(stage, measured=seconds)


def _fmt(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def format_plan(plan: Plan, workers: Iterable[int] = WORKERS) -> str:
    """The plan in words: a table of stages, the critical path and the schedules."""
    crit, path = plan.critical_path()
    on_path = set(path)
    measured = any(s.measured is not None for s in plan.stages)
    lines = [f"plan of reproduce --profile {plan.profile}: {len(plan.stages)} stages", ""]
    head = f"{'stage':<28} {'estimate':>9} {'measured':>9} {'memory':>9}  after"
    lines += [head if measured else head.replace(f" {'measured':>9}", ""), "-" * len(head)]
    for s in plan.order():
        mark = "*" if s.name in on_path else " "
        cells = [f"{mark}{s.name:<27}", f"{_fmt(s.seconds):>9}"]
        if measured:
            cells.append(f"{_fmt(s.measured) if s.measured is not None else '-':>9}")
        cells.append(f"{fmt_bytes(s.memory):>9}")
        cells.append(" " + (", ".join(s.deps) or "-"))
        lines.append(" ".join(cells))
    basis = (
        "measured seconds where a stage is done in --out, else estimates"
        if measured
        else ("estimates")
    )
    lines += [
        "",
        f"(* on the critical path; one CPU per stage; {basis})",
        f"all stages one after another: {_fmt(plan.total())}",
        f"critical path (any number of workers): {_fmt(crit)}: {' -> '.join(path)}",
        "",
        f"{'workers':>7} {'graph order':>12} {'reproduce order':>16}",
    ]
    for n in workers:
        lines.append(f"{n:>7} {_fmt(plan.schedule(n)):>12} {_fmt(plan.schedule(n, True)):>16}")
    lines.append(
        "graph order: stages start when their inputs are done; reproduce order: the "
        "stage runner's phases (data, models, untimed evaluations, then timed "
        "evaluations, sizes and robustness one at a time), with --workers N or --ray."
    )
    return "\n".join(lines)
