"""What every ``neuroflock`` command shares: the one-line error parser, the run flags
and the run config they build."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

import jax

from neuroflock.api import check_config
from neuroflock.core.config import RunConfig, load_config, override
from neuroflock.core.errors import NeuroflockError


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
    """The run config: defaults or ``--config FILE``, then the flags, then the scenario."""

    cfg = load_config(args.config) if args.config else RunConfig()
    overrides = _run_overrides(args)
    if getattr(args, "scenario", None):
        overrides["scenario.name"] = args.scenario
    module = str(overrides.get("scenario.module", ""))
    if module.endswith(".py"):
        # An absolute path: the saved config and worker processes find it from anywhere.
        overrides["scenario.module"] = str(Path(module).expanduser().resolve())
    return check_config(override(cfg, overrides))


def add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML config file; flags override its fields")
    p.add_argument("--controller", help="reynolds | cmpc | dmpc | dnc")
    p.add_argument("--model", help="trained model folder (controller dnc)")
    p.add_argument("--agents", type=int, help="agents per flock (default 30)")
    p.add_argument("--obstacles", type=int, help="obstacles (scenario obstacles, default 5)")
    p.add_argument("--runs", type=int, help="flocks simulated side by side (default 1)")
    p.add_argument("--time", type=float, help="simulated time in time units (default 100)")
    p.add_argument("--seed", type=int, help="seed of the initial states (default 0)")
    p.add_argument("--dt", type=float, help="time step (default 0.1)")
    p.add_argument("--vmax", type=float, help="speed bound (default 2.0)")
    p.add_argument("--amax", type=float, help="acceleration bound (default 1.5)")
    p.add_argument("--plant", help="plant model: point (default) or quadrotor")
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
