"""What every ``neuroflock`` command shares: the one-line error parser, the run flags,
the run config they build and the checks made before any work (the controller can be
built, the run fits in memory, the output can be written)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

import jax

from neuroflock.api import check_config
from neuroflock.controllers import make_controller
from neuroflock.controllers.dnc import member_models
from neuroflock.core.budget import (
    Estimate,
    check_memory,
    long_run_warning,
    run_estimate,
)
from neuroflock.core.config import RunConfig, load_config, override
from neuroflock.core.errors import ConfigError, NeuroflockError
from neuroflock.core.paths import check_output_dir
from neuroflock.learning.catalogue import recommended
from neuroflock.learning.features import DEFAULT_NEIGHBORS, feature_size
from neuroflock.learning.modelio import load_model
from neuroflock.scenarios import scenario_names, scenario_of
from neuroflock.workflows.dataset.generation import check_request


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block) and exit 2."""

    def error(self, message: str) -> NoReturn:
        print(f"neuroflock: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def enable_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache (``NEUROFLOCK_JAX_CACHE`` or ~/.cache)."""
    path = os.environ.get("NEUROFLOCK_JAX_CACHE") or str(
        Path.home() / ".cache" / "neuroflock" / "jax"
    )
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _run_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Dotted config overrides from the run flags that were given."""
    flags = {
        "controller": "controller",
        "agents": "scenario.agents",
        "obstacles": "scenario.obstacles",
        "runs": "runs",
        "time": "time",
        "seed": "seed",
        "dt": "plant.dt",
        "vmax": "plant.vmax",
        "amax": "plant.amax",
        "plant": "plant.kind",
        "model": "model",
        "scenario_module": "scenario.module",
        "safety": "safety.filter",
    }
    out: dict[str, Any] = {}
    for attr, key in flags.items():
        value = getattr(args, attr, None)
        if value is not None:
            out[key] = value
    for item in args.set or []:
        if "=" not in item:
            raise NeuroflockError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def build_config(args: argparse.Namespace) -> Any:
    """The run config: defaults or ``--config FILE``, then the flags, then the scenario.

    Checked whole before it is returned: ranges and names (:func:`check_config`),
    ``--model`` only with controller dnc, and the controller built once
    (:func:`check_controller`: a dnc model loads and fits the flock).
    """

    cfg = load_config(args.config) if args.config else RunConfig()
    overrides = _run_overrides(args)
    if getattr(args, "scenario", None):
        overrides["scenario.name"] = args.scenario
    module = str(overrides.get("scenario.module", ""))
    if module.endswith(".py"):
        # An absolute path: the saved config and worker processes find it from anywhere.
        overrides["scenario.module"] = str(Path(module).expanduser().resolve())
    cfg = override(cfg, overrides)
    if getattr(args, "model", None) is not None and cfg.controller != "dnc":
        raise ConfigError(f"--model is only for controller dnc, not {cfg.controller!r}")
    return check_controller(check_config(cfg))


def check_controller(cfg: RunConfig) -> RunConfig:
    """Build ``cfg``'s controller once, before any work: every setting it reads is
    checked, and a dnc model is loaded and must fit the flock. Returns ``cfg`` (a dnc
    without a model: with the scenario's recommended one)."""
    scen = scenario_of(cfg)
    if cfg.controller == "dnc":
        if not cfg.model:
            # No --model: the scenario's recommended model (catalogue), said once.
            name = recommended(cfg.scenario.name)
            print(
                f"controller dnc: no --model, flying the {cfg.scenario.name} scenario's "
                f"recommended model {name} (neuroflock models)",
                file=sys.stderr,
            )
            cfg = dataclasses.replace(cfg, model=name)
        # An ensemble's members share their neighbourhood (checked when it is built).
        first = load_model(member_models(cfg.model)[0])
        # A set model pads what a small flock lacks; make_controller checks it below.
        k = first.neighbors if first.encoding != "tokens" else 0
        if cfg.scenario.agents <= k:
            # The network reads exactly its k nearest neighbours: smaller flocks have none
            # to give it (unlike Reynolds and DMPC, which use the n - 1 others).
            raise ConfigError(
                f"model {cfg.model!r} reads its {k} nearest neighbours: it needs flocks of "
                f"at least {k + 1} agents, got {cfg.scenario.agents}"
            )
    make_controller(cfg, scen)
    return cfg


def warn(line: str | None) -> None:
    """Print a one-line warning on stderr (nothing for None)."""
    if line:
        print(line, file=sys.stderr)


def check_budget(est: Estimate) -> Estimate:
    """Refuse ``est`` when it needs more memory than the machine has (ConfigError);
    warn on stderr when it will obviously take long on a CPU. Returns ``est``."""
    check_memory(est)
    if jax.default_backend() == "cpu":
        # Calibrated on CPUs: an accelerator runs the MPCs' pair arrays far faster.
        warn(long_run_warning(est))
    return est


def run_budget(cfg: RunConfig) -> Estimate:
    """:func:`check_budget` of one closed loop of ``cfg`` (simulate)."""
    return check_budget(run_estimate(cfg, scenario_of(cfg).dim))


def generate_estimate(
    cfg: RunConfig, *, chunk_runs: int, workers: int = 1, neighbors: int = DEFAULT_NEIGHBORS
) -> Estimate:
    """The estimate of ``generate``: each worker holds one chunk of ``chunk_runs``
    flocks (trajectory, CMPC working set, features); the store holds features, labels
    and positions and velocities at every control step of every run."""
    cfg = dataclasses.replace(cfg, controller="cmpc")
    scen = scenario_of(cfg)
    d, n, k = scen.dim, cfg.scenario.agents, cfg.control_steps
    f = feature_size(scen, neighbors)
    batch = max(1, min(chunk_runs, cfg.runs))
    one = run_estimate(cfg, d, runs=batch)
    # A chunk's features (and their float32 copy) beside its closed loop.
    per_worker = one.memory + 2 * batch * k * n * f * 4
    # features and labels per control step; pos, vel and the predator's at K + 1 steps.
    stored = cfg.runs * (k * n * (f + d) + 2 * (k + 1) * (n + 1) * d) * 4
    return Estimate(
        memory=per_worker * max(1, workers),
        disk=stored,
        seconds=run_estimate(cfg, d).seconds / max(1, workers),
        step_seconds=one.step_seconds,
        what=(
            f"generate, {cfg.runs} runs x {n} agents x {k} control steps (chunks of {batch} runs)"
        ),
    )


def check_generate(
    cfg: RunConfig,
    out: str | Path,
    *,
    chunk_runs: int,
    workers: int = 1,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
) -> Path:
    """Every check of ``neuroflock generate`` that must come before the store exists.

    Those of :func:`~neuroflock.workflows.dataset.generation.check_request` (chunk and worker
    counts, encoding, enough agents for the features' ``neighbors``), then the memory
    of a chunk per worker, a warning for a long run, and the output folder (created,
    probed, free space for the whole store unless it is resumed). ``workers``: the
    processes on this machine (1 when the chunks run on a remote Ray cluster).
    Returns the folder.
    """
    check_request(cfg, chunk_runs, workers, encoding, neighbors)
    est = check_budget(
        generate_estimate(cfg, chunk_runs=chunk_runs, workers=workers, neighbors=neighbors)
    )
    path = Path(out)
    # A store being resumed already holds its layout: only probe the folder then.
    resumed = path.is_dir() and any(path.iterdir())
    return check_output_dir(path, 0 if resumed else est.disk)


def scenario_help() -> str:
    """Help text of a scenario argument: every registered scenario, by name."""
    return " | ".join(scenario_names()) + " (or your own, with --scenario-module)"


def add_run_flags(p: argparse.ArgumentParser) -> None:
    """The run config's flags; each help's default is read from :class:`RunConfig`."""
    d = RunConfig()
    p.add_argument("--config", help="TOML config file; flags override its fields")
    p.add_argument("--controller", help="reynolds | cmpc | dmpc | dnc")
    p.add_argument(
        "--model", help="trained model folder, or a shipped model name (see: neuroflock models)"
    )
    p.add_argument("--agents", type=int, help=f"agents per flock (default {d.scenario.agents})")
    p.add_argument(
        "--obstacles",
        type=int,
        help=f"obstacles (scenario obstacles, default {d.scenario.obstacles})",
    )
    p.add_argument("--runs", type=int, help=f"flocks simulated side by side (default {d.runs})")
    p.add_argument("--time", type=float, help=f"simulated time in time units (default {d.time:g})")
    p.add_argument("--seed", type=int, help=f"seed of the initial states (default {d.seed})")
    p.add_argument("--dt", type=float, help=f"time step (default {d.plant.dt:g})")
    p.add_argument("--vmax", type=float, help=f"speed bound (default {d.plant.vmax:g})")
    p.add_argument("--amax", type=float, help=f"acceleration bound (default {d.plant.amax:g})")
    p.add_argument("--plant", help=f"plant model: point or quadrotor (default {d.plant.kind})")
    p.add_argument(
        "--safety",
        metavar="FILTER",
        help=f"safety filter around the controller: none or cbf (docs/safety.md; default "
        f"{d.safety.filter})",
    )
    p.add_argument(
        "--scenario-module",
        metavar="FILE.py|MODULE",
        help="a scenario of your own: the Python file or module that registers it",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override any config field, e.g. --set scenario.r=7 (repeatable)",
    )
