"""``neuroflock evaluate``: controllers side by side on the same initial states."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from neuroflock.commands.common import build_config
from neuroflock.core.errors import ConfigError
from neuroflock.workflows.compare_plants import compare_plants, markdown
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.reproduce import profile_names, reproduce
from neuroflock.workflows.sizes import size_sweep, sizes_markdown


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    specs = parse_controllers(args.controllers)
    cfg = build_config(args)
    if args.sizes:
        try:
            sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        except ValueError:
            msg = f"--sizes takes a comma list of integers, got {args.sizes!r}"
            raise ConfigError(msg) from None
        rows = size_sweep(cfg, specs, sizes, args.out, mpc_max_agents=args.mpc_max_agents)
        if not args.quiet:
            print(sizes_markdown(rows), end="")
            print(f"wrote {args.out}/sizes.json")
        return 0
    if args.compare_plants:
        comp = compare_plants(cfg, specs, args.out)
        if not args.quiet:
            print(markdown(comp.table), end="")
            print(f"wrote {args.out}/fig5.png")
        return 0
    bars: list[tqdm] = []

    def progress(label: str) -> Callable[[int], None]:
        for bar in bars:
            bar.close()
        bar = tqdm(
            total=cfg.control_steps, desc=label, unit="step", file=sys.stderr, disable=args.quiet
        )
        bars.append(bar)
        return bar.update

    ev = evaluate(
        cfg, specs, args.out, animate_run=None if args.no_animation else 0, progress=progress
    )
    for bar in bars:
        bar.close()
    if not args.quiet:
        print((ev.out / "table.md").read_text(), end="")
        print(f"wrote {ev.out}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:

    only = tuple(k.strip() for k in args.only.split(",") if k.strip()) if args.only else ()
    index = reproduce(
        args.profile, args.out, only=only, train_seeds=args.train_seeds, workers=args.workers
    )
    print(f"wrote {index}")
    return 0


def register(sub: argparse._SubParsersAction, add_run_flags: Callable) -> None:
    p = sub.add_parser("evaluate", help="compare controllers on the same initial states")
    p.add_argument("scenario", help="basic | collision | obstacles | predator | basic3d | ...")
    p.add_argument(
        "--controllers",
        default="cmpc,dmpc,reynolds",
        help="comma list: cmpc,dmpc,reynolds,dnc:MODEL[,dnc:MODEL2] (default cmpc,dmpc,reynolds)",
    )
    add_run_flags(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-animation", action="store_true", help="skip the per-controller GIFs")
    p.add_argument(
        "--compare-plants",
        action="store_true",
        help="paper Fig. 5 (3D scenarios): each controller on point masses and on quadrotors",
    )
    p.add_argument(
        "--sizes",
        help="flock-size sweep instead of one table, e.g. 30,35,100,1000: metrics and "
        "step time per controller and size (2 runs at 500 agents and more)",
    )
    p.add_argument(
        "--mpc-max-agents",
        type=int,
        default=100,
        help="with --sizes: skip CMPC/DMPC above this many agents (default 100)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("reproduce", help="the paper's chain: data, training, evaluation, report")
    p.add_argument(
        "--profile",
        choices=profile_names(),
        default="quick",
        help="a profile of src/neuroflock/configs/profiles/: quick (~10 minutes, 10 runs "
        "per controller) or paper (the paper's sizes)",
    )
    p.add_argument("--out", required=True, metavar="REPORT", help="report folder")
    p.add_argument("--only", help="comma list of evaluations, e.g. basic,collision")
    p.add_argument(
        "--train-seeds",
        type=int,
        help="models per (scenario, architecture) for basic and collision "
        "(default: the profile's; paper 3, quick 1)",
    )
    p.add_argument(
        "--workers", type=int, default=1, help="local processes generating data (default 1)"
    )
    p.set_defaults(func=_cmd_reproduce)
