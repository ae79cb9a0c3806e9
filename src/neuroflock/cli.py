"""The ``neuroflock`` command line: a thin layer over :mod:`neuroflock.api`.

Every user error (unknown name, bad value, unreadable or foreign file) prints one
line ``neuroflock: error: ...`` on stderr and exits with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

from neuroflock.errors import NeuroflockError


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block) and exit 2."""

    def error(self, message: str) -> NoReturn:
        print(f"neuroflock: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def enable_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache (``NEUROFLOCK_JAX_CACHE`` or ~/.cache)."""
    import jax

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
    from neuroflock.api import check_config
    from neuroflock.config import RunConfig, load_config, override

    cfg = load_config(args.config) if args.config else RunConfig()
    overrides = _run_overrides(args)
    if getattr(args, "scenario", None):
        overrides["scenario.name"] = args.scenario
    return check_config(override(cfg, overrides))


def _add_run_flags(p: argparse.ArgumentParser) -> None:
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
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override any config field, e.g. --set scenario.r=7 (repeatable)",
    )


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from neuroflock.api import save_result, simulate

    cfg = build_config(args)
    with tqdm(
        total=cfg.control_steps,
        desc=f"{cfg.scenario.name}/{cfg.controller}",
        unit="step",
        disable=args.quiet,
        file=sys.stderr,
    ) as bar:
        result = simulate(cfg, progress=bar.update)
    out = save_result(result, args.out)
    s = result.summary()
    if not args.quiet:
        print(
            f"wrote {out}: final diameter {s['final_diameter_mean']:.3f} +- "
            f"{s['final_diameter_sd']:.3f}, VC {s['final_vc_mean']:.4f}, "
            f"IC {s['ic_count']}, OC {s['oc_count']}, PC {s['pc_count']}"
        )
    return 0


def _cmd_animate(args: argparse.Namespace) -> int:
    from neuroflock.io import load_trajectory
    from neuroflock.scenarios import get_scenario
    from neuroflock.viz.animate import animate

    src = Path(args.dir)
    path = src / "trajectories.npz" if src.is_dir() else src
    traj, config = load_trajectory(path)
    scen = get_scenario(config.get("scenario", {}).get("name", "basic"))
    if not 0 <= args.run < traj.pos.shape[0]:
        raise NeuroflockError(
            f"--run {args.run} out of range: the file has {traj.pos.shape[0]} runs"
        )
    suffix = Path(args.out).suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise NeuroflockError(f"--out must end in .gif or .mp4, got {args.out!r}")
    title = f"{scen.name} / {config.get('controller', '?')} / run {args.run}"
    animate(
        traj,
        args.run,
        args.out,
        has_target=scen.has_target,
        fps=args.fps,
        title=title,
        progress=not args.quiet,
    )
    if not args.quiet:
        print(f"wrote {args.out}")
    return 0


COMMAND_MODULES: tuple[str, ...] = (
    "neuroflock.evaluation.eval_cli",
    "neuroflock.learning.data_cli",
    "neuroflock.learning.learn_cli",
)
"""Modules contributing subcommands (generate, dataset, train, evaluate, ...)."""


def make_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="neuroflock", description=__doc__.splitlines()[0])
    from neuroflock._version import __version__

    parser.add_argument("--version", action="version", version=f"neuroflock {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate flocks under a controller, write trajectories")
    p.add_argument("scenario", help="basic | collision | obstacles | predator | basic3d | ...")
    _add_run_flags(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("animate", help="draw one run of a trajectory file as GIF or MP4")
    p.add_argument("dir", help="output folder of simulate (or its trajectories.npz)")
    p.add_argument("--run", type=int, default=0, help="which run (default 0)")
    p.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    p.add_argument("--fps", type=int, default=20, help="frames per second (default 20)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_animate)

    # Commands of other layers register themselves: each module has
    # ``register(sub, add_run_flags)``; they import heavy modules lazily, inside
    # their command functions, so ``neuroflock --help`` stays fast.
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, _add_run_flags)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``neuroflock`` console script; returns the exit status."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version (0) or a usage error (2)
        return int(exc.code or 0)
    try:
        enable_compilation_cache()
        return int(args.func(args))
    except NeuroflockError as exc:
        print(f"neuroflock: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("neuroflock: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
