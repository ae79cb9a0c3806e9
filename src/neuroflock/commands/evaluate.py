"""``neuroflock evaluate``: controllers side by side on the same initial states."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path

from neuroflock.api import check_config
from neuroflock.commands.common import build_config, check_budget, check_controller, scenario_help
from neuroflock.core.budget import Estimate, run_estimate, sequence_estimate
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.locks import folder_lock
from neuroflock.core.paths import check_output_dir
from neuroflock.core.progress import ControllerBars
from neuroflock.scenarios import scenario_of
from neuroflock.workflows.compare_plants import compare_plants, markdown
from neuroflock.workflows.evaluate import (
    ANIMATION_FRAMES,
    ControllerSpec,
    check_seeds,
    evaluate,
    parse_controllers,
)
from neuroflock.workflows.reproduce.cluster import RayExecutor
from neuroflock.workflows.reproduce.orchestrate import reproduce
from neuroflock.workflows.reproduce.plan import build_plan, format_plan
from neuroflock.workflows.reproduce.profiles import (
    PROFILES,
    eval_config,
    model_names,
    profile_names,
)
from neuroflock.workflows.robustness import (
    parse_sweep,
    perturb_sweep,
    perturbed,
    robustness_markdown,
)
from neuroflock.workflows.sizes import (
    MPC_MAX_AGENTS,
    MPC_NAMES,
    SweepLimits,
    size_sweep,
    sizes_markdown,
)

ANIMATION_BYTES = ANIMATION_FRAMES * 270 * 270
"""Upper estimate of one evaluation animation on disk (270 x 270 pixels a frame)."""
FIGURE_BYTES = 2 * 2**20
"""Upper estimate of the figures and tables an evaluation writes beside its runs."""
_SWEEP = SweepLimits()
"""The size sweep's defaults (its flocks per size at large sizes)."""


def _parse_sizes(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--sizes takes a comma list of integers, got {text!r}") from None
    if not sizes or min(sizes) < 2:
        raise ConfigError(f"--sizes takes flock sizes of at least 2 agents, got {text!r}")
    return sizes


def _variant(cfg: RunConfig, spec: ControllerSpec, **changes: object) -> RunConfig:
    """``cfg`` under ``spec``'s controller, checked whole (a dnc model must load)."""
    c = spec.config(cfg, **changes)
    return check_controller(check_config(c))


def _plan(
    cfg: RunConfig, specs: list[ControllerSpec], args: argparse.Namespace
) -> tuple[list[RunConfig], bool, int]:
    """Every run the evaluation will simulate, checked, before any of them starts.

    Returns the runs' configs, whether their results are kept in memory together,
    and the bytes written beside their trajectories.
    """
    if args.sizes:
        sizes = _parse_sizes(args.sizes)
        runs = []
        for n in sizes:
            for spec in specs:
                if spec.name in MPC_NAMES and n > args.mpc_max_agents:
                    continue  # skipped by the sweep (and said so in its table)
                scen = dataclasses.replace(cfg.scenario, agents=n)
                b = _SWEEP.large_runs if n >= _SWEEP.large_from else cfg.runs
                runs.append(_variant(cfg, spec, runs=b, scenario=scen))
        return runs, False, 0
    if args.sweep:
        kind, levels = parse_sweep(args.sweep)
        runs = [_variant(perturbed(cfg, kind, lv), spec) for lv in levels for spec in specs]
        return runs, False, FIGURE_BYTES
    if args.compare_plants:
        runs = [
            _variant(cfg, spec, plant=dataclasses.replace(cfg.plant, kind=kind))
            for spec in specs
            for kind in ("point", "quadrotor")
        ]
        return runs, False, FIGURE_BYTES
    runs = [_variant(cfg, spec) for spec in specs]
    gifs = 0 if args.no_animation else len(runs) * ANIMATION_BYTES
    return runs, True, FIGURE_BYTES + gifs


def _cmd_evaluate(args: argparse.Namespace) -> int:

    if args.model is not None:
        raise ConfigError("evaluate takes its models in --controllers dnc:MODEL, not --model")
    specs = parse_controllers(args.controllers)
    cfg = build_config(args)
    # Every controller, size and plant is checked before the first simulation: a bad
    # dnc model or size must not surface after minutes of work or a partial folder.
    runs, kept, extra = _plan(cfg, specs, args)
    check_seeds(cfg, specs)
    ests = [run_estimate(c, scenario_of(c).dim) for c in runs]
    what = (
        f"evaluate {cfg.scenario.name}, {len(runs)} closed loops of "
        f"{', '.join(s.label for s in specs)}"
    )
    est = check_budget(sequence_estimate(ests, what, keep_results=kept, extra_disk=extra))
    check_output_dir(args.out, est.disk)
    if args.sizes:
        sizes = _parse_sizes(args.sizes)
        bars = ControllerBars(cfg.control_steps, disable=args.quiet)
        rows = size_sweep(
            cfg,
            specs,
            sizes,
            args.out,
            limits=SweepLimits(mpc_max_agents=args.mpc_max_agents),
            progress=bars,
        )
        bars.close()
        if not args.quiet:
            print(sizes_markdown(rows), end="")
            print(f"wrote {args.out}/sizes.json")
        return 0
    if args.sweep:
        kind, levels = parse_sweep(args.sweep)
        bars = ControllerBars(cfg.control_steps, disable=args.quiet)
        with folder_lock(args.out, what="evaluate"):
            rows = perturb_sweep(cfg, specs, kind, levels, args.out, progress=bars)
        bars.close()
        if not args.quiet:
            print(robustness_markdown(rows, kind), end="")
            print(f"wrote {args.out}/robustness_{kind}.json")
        return 0
    if args.compare_plants:
        comp = compare_plants(cfg, specs, args.out)
        if not args.quiet:
            print(markdown(comp.table), end="")
            print(f"wrote {args.out}/fig5.png")
        return 0
    bars = ControllerBars(cfg.control_steps, disable=args.quiet)
    with folder_lock(args.out, what="evaluate"):
        ev = evaluate(
            cfg, specs, args.out, animate_run=None if args.no_animation else 0, progress=bars
        )
    bars.close()
    if not args.quiet:
        print((ev.out / "table.md").read_text(), end="")
        print(f"wrote {ev.out}")
    return 0


def reproduce_estimate(name: str, only: tuple[str, ...]) -> Estimate:
    """A lower estimate of what ``reproduce`` writes: each evaluation's trajectories
    (every baseline and model) and each scenario's training data at the profile's
    sizes. Models, size sweeps and figures come on top."""
    profile = PROFILES[name]
    keys = [k for k, (_, scen) in profile.evaluations.items() if scen in profile.scenarios]
    if only:
        keys = [k for k in keys if k in only]
    ests = []
    for key in keys:
        cfg = eval_config(key, profile)
        scen = scenario_of(cfg)
        models = model_names(profile, profile.evaluations[key][1])
        controllers = len(profile.baselines) + len(models)
        one = run_estimate(cfg, scen.dim)
        ests += [one] * controllers
        if key in profile.scenarios:
            data = dataclasses.replace(cfg, runs=profile.data_runs, time=profile.data_time)
            ests.append(run_estimate(data, scen.dim))
    return sequence_estimate(ests, f"reproduce {name}", keep_results=False)


def _cmd_reproduce(args: argparse.Namespace) -> int:

    if args.plan:
        only = tuple(k.strip() for k in (args.only or "").split(",") if k.strip())
        plan = build_plan(args.profile, only=only, train_seeds=args.train_seeds, out=args.out)
        print(format_plan(plan))
        return 0
    if args.out is None:
        raise ConfigError("reproduce needs --out REPORT (only --plan runs without one)")
    profile = PROFILES[args.profile]
    known = [*profile.evaluations, "fig5"]
    only: tuple[str, ...] = ()
    if args.only is not None:
        only = tuple(k.strip() for k in args.only.split(",") if k.strip())
        if not only:
            raise ConfigError(f"--only names no evaluation (known: {', '.join(known)})")
        unknown = [k for k in only if k not in known]
        if unknown:
            raise ConfigError(
                f"--only: unknown evaluation {', '.join(unknown)} (known: {', '.join(known)})"
            )
    if args.train_seeds is not None and args.train_seeds < 1:
        raise ConfigError(f"--train-seeds must be at least 1, got {args.train_seeds}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    check_output_dir(args.out, reproduce_estimate(args.profile, only).disk)
    with folder_lock(args.out, what="reproduce"):
        if args.ray is None:
            index = reproduce(
                args.profile,
                args.out,
                only=only,
                train_seeds=args.train_seeds,
                workers=args.workers,
            )
        else:
            index = _reproduce_on_ray(args, only)
    print(f"wrote {index}")
    return 0


def _reproduce_on_ray(args: argparse.Namespace, only: tuple[str, ...]) -> Path:
    """``reproduce --ray``: every stage a Ray task declaring the plan's memory."""
    # RayExecutor imports Ray when it starts: a local run never does.
    plan = build_plan(args.profile, only=only, train_seeds=args.train_seeds)
    memory = {s.name: s.memory for s in plan.stages}
    with RayExecutor(args.ray, Path(args.out), memory=memory, cpus=args.workers) as executor:
        return reproduce(
            args.profile,
            args.out,
            only=only,
            train_seeds=args.train_seeds,
            workers=args.workers,
            executor=executor,
        )


def _per_profile(field: str) -> str:
    """``paper 3, quick 1``: a profile field's value in each shipped profile."""
    return ", ".join(f"{name} {getattr(prof, field)}" for name, prof in sorted(PROFILES.items()))


def register(sub: argparse._SubParsersAction, add_run_flags: Callable) -> None:
    p = sub.add_parser("evaluate", help="compare controllers on the same initial states")
    p.add_argument("scenario", help=scenario_help())
    p.add_argument(
        "--controllers",
        default="cmpc,dmpc,reynolds",
        help="comma list: cmpc,dmpc,reynolds,dnc:MODEL[,dnc:MODEL2] (default %(default)s)",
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
        "--sweep",
        metavar="KIND=LEVELS",
        help="robustness sweep instead of one table, e.g. noise=0,0.1,0.2,0.5 (KIND: "
        "noise, delay, dropout, wind, actuation, and delay+predict, wind+observer with "
        "their compensation on; docs/robustness.md): metrics per controller and level, "
        "resumable",
    )
    p.add_argument(
        "--mpc-max-agents",
        type=int,
        default=MPC_MAX_AGENTS,
        help="with --sizes: skip CMPC/DMPC above this many agents (default %(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("reproduce", help="the paper's chain: data, training, evaluation, report")
    p.add_argument(
        "--profile",
        choices=profile_names(),
        default="quick",
        help="a profile of src/neuroflock/configs/profiles/: quick (the shipped models, 10 runs "
        "per controller) or paper (the paper's sizes)",
    )
    p.add_argument("--out", metavar="REPORT", help="report folder (required unless --plan)")
    p.add_argument(
        "--plan",
        action="store_true",
        help="print the stages, their dependencies, estimated costs and critical path, and "
        "how long 1-8 workers or Ray nodes would take; runs nothing (with --out: measured "
        "seconds of the stages done there)",
    )
    names = sorted({k for prof in PROFILES.values() for k in prof.evaluations} | {"fig5"})
    p.add_argument(
        "--only",
        help=f"comma list of evaluations to run: {', '.join(names)} (default: all of the "
        "profile's)",
    )
    p.add_argument(
        "--train-seeds",
        type=int,
        help="models per (scenario, architecture) for basic and collision "
        f"(default: the profile's; {_per_profile('train_seeds')})",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local processes generating data, then training the models and running the "
        "untimed evaluations side by side, one XLA thread each (default: the profile's; "
        f"{_per_profile('workers')})",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run every stage as a Ray task (one CPU, the plan's memory; retried on a "
        "lost node): 'local' starts a cluster of --workers CPUs here, else "
        "ray.init(address=ADDRESS); REPORT on a disk every node shares (docs/cluster.md; "
        "needs neuroflock[cluster])",
    )
    p.set_defaults(func=_cmd_reproduce)
