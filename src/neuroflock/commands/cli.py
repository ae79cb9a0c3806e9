"""neuroflock: learn distributed flocking controllers from a centralized MPC.

The command line is a thin layer over the package's API (neuroflock.api).

Every user error (unknown name, bad value, unreadable or foreign file) prints one
line ``neuroflock: error: ...`` on stderr and exits with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from neuroflock.api import save_result, simulate
from neuroflock.commands import data, evaluate, learn, models
from neuroflock.commands.common import (
    Parser,
    add_run_flags,
    build_config,
    enable_compilation_cache,
    run_budget,
    scenario_help,
)
from neuroflock.commands.modes import check_flags
from neuroflock.core.errors import ConfigError, NeuroflockError
from neuroflock.core.io import load_trajectory
from neuroflock.core.locks import folder_lock
from neuroflock.core.paths import check_output_dir, check_output_file
from neuroflock.core.progress import progress_bar
from neuroflock.core.version import __version__
from neuroflock.scenarios import get_scenario, scenario_names
from neuroflock.viz.animate import MAX_FRAMES, animate, frame_steps

FRAME_BYTES = 480 * 480
"""Upper estimate of one animation frame on disk (one byte per pixel at dpi 80)."""


def _cmd_simulate(args: argparse.Namespace) -> int:
    cfg = build_config(args)
    est = run_budget(cfg)
    # Before the work: a bad --out must not cost the simulation.
    check_output_dir(args.out, est.disk)
    with folder_lock(args.out, what="simulate"):
        with progress_bar(
            total=cfg.control_steps,
            desc=f"{cfg.scenario.name}/{cfg.controller}",
            unit="step",
            disable=args.quiet,
            file=sys.stderr,
        ) as bar:
            result = simulate(cfg, progress=bar.update)
        out = save_result(result, args.out)
    if result.nonfinite is not None:  # after saving: the finite part is kept
        raise NeuroflockError(result.nonfinite_message(out))
    s = result.summary()
    if not args.quiet:
        print(
            f"wrote {out}: final diameter {s['final_diameter_mean']:.3f} +- "
            f"{s['final_diameter_sd']:.3f}, VC {s['final_vc_mean']:.4f}, "
            f"IC {s['ic_count']}, OC {s['oc_count']}, PC {s['pc_count']}"
        )
    return 0


def _cmd_animate(args: argparse.Namespace) -> int:

    if args.fps < 1:
        raise ConfigError(f"--fps must be a positive integer, got {args.fps}")
    suffix = Path(args.out).suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise NeuroflockError(f"--out must end in .gif or .mp4, got {args.out!r}")
    src = Path(args.dir)
    path = src / "trajectories.npz" if src.is_dir() else src
    traj, config = load_trajectory(path)
    name = str(config.get("scenario", {}).get("name", "basic"))
    # A user's scenario is not imported on a file's word: without it, no target is drawn.
    scen = get_scenario(name) if name in scenario_names() else None
    if not 0 <= args.run < traj.pos.shape[0]:
        raise NeuroflockError(
            f"--run {args.run} out of range: the file has {traj.pos.shape[0]} runs"
        )
    frames = len(frame_steps(traj.pos.shape[1] - 1, int(traj.eta), None, MAX_FRAMES))
    check_output_file(args.out, frames * FRAME_BYTES)
    title = f"{name} / {config.get('controller', '?')} / run {args.run}"
    animate(
        traj,
        args.run,
        args.out,
        has_target=scen is not None and scen.has_target,
        fps=args.fps,
        title=title,
        progress=not args.quiet,
    )
    if not args.quiet:
        print(f"wrote {args.out}")
    return 0


COMMAND_MODULES = (evaluate, data, learn, models)
"""Modules contributing subcommands (generate, dataset, train, evaluate, ...)."""


def make_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="neuroflock", description=__doc__.splitlines()[0])

    parser.add_argument("--version", action="version", version=f"neuroflock {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("simulate", help="simulate flocks under a controller, write trajectories")
    p.add_argument("scenario", help=scenario_help())
    add_run_flags(p)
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

    # Each command module adds its own subcommands: ``register(sub, add_run_flags)``.
    for module in COMMAND_MODULES:
        module.register(sub, add_run_flags)
    return parser


def subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    """The parser of subcommand ``command`` of :func:`make_parser`'s ``parser``."""
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return subs.choices[command]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``neuroflock`` console script; returns the exit status."""
    parser = make_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version (0) or a usage error (2)
        return int(exc.code or 0)
    try:
        # Flags that cannot act together are refused before any work (commands/modes.py).
        check_flags(args.command, subparser(parser, args.command), argv)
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
