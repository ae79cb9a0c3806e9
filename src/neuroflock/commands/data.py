"""``neuroflock generate`` and ``neuroflock dataset info``: CMPC training data on the CLI.

Registered through ``neuroflock.commands.cli.COMMAND_MODULES``; heavy modules (JAX, zarr,
Ray) are imported inside the command functions so that ``neuroflock --help`` stays
fast.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

from neuroflock.commands.common import build_config, check_generate, scenario_help
from neuroflock.core.config import TRAIN_SEED
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning.features import DEFAULT_NEIGHBORS
from neuroflock.workflows.dataset.generation import generate
from neuroflock.workflows.dataset.integrity import damage_message
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.pool import check_ray_address

ENCODING_CHOICES = ("relative", "absolute")  # = features.ENCODINGS, without importing JAX


def register(sub: Any, add_run_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add the ``generate`` and ``dataset`` subcommands to the subparsers ``sub``."""
    p = sub.add_parser(
        "generate",
        help="CMPC closed loops -> training data (features, labels, trajectories) in zarr",
        description="Run CMPC on seeded flocks and store every agent's features and "
        "CMPC's acceleration at every control step. Resumable: run the same command "
        "again to finish an interrupted store.",
    )
    p.add_argument("scenario", help=scenario_help())
    add_run_flags(p)
    p.add_argument("--out", required=True, help="the dataset's folder (a zarr v3 store)")
    p.add_argument(
        "--chunk-runs",
        type=int,
        default=10,
        help="runs per chunk: one zarr chunk and one jitted batch of flocks (default 10)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local processes computing chunks in parallel (default 1); with --ray local, "
        "the cluster's CPUs",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="spread chunks over a Ray cluster: 'local' starts one here, else "
        "ray.init(address=ADDRESS) (needs neuroflock[cluster]; DATA on a shared disk)",
    )
    p.add_argument(
        "--encoding",
        choices=ENCODING_CHOICES,
        default="relative",
        help="feature encoding (default relative: positions relative to the agent)",
    )
    p.add_argument(
        "--neighbors",
        type=int,
        default=DEFAULT_NEIGHBORS,
        help=f"nearest neighbours in each agent's features (default {DEFAULT_NEIGHBORS}, "
        "the paper's; more is a view beyond the paper)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("dataset", help="inspect a training data store")
    dsub = p.add_subparsers(dest="dataset_command", required=True, parser_class=type(p))
    q = dsub.add_parser("info", help="counts, shapes, config, seeds and label statistics")
    q.add_argument("data", metavar="DATA", help="the dataset's folder")
    q.add_argument("--json", action="store_true", help="print the info as JSON")
    q.add_argument(
        "--verify",
        action="store_true",
        help="check every finished chunk's files against their checksums; list the "
        "damaged ones (status 2); the same generate command regenerates them",
    )
    q.set_defaults(func=cmd_dataset_info)


def cmd_generate(args: argparse.Namespace) -> int:
    """``neuroflock generate``: build the config (controller cmpc) and run :func:`generate`."""

    if args.controller not in (None, "cmpc"):
        raise ConfigError(f"generate records CMPC, got --controller {args.controller}")
    args.controller = "cmpc"
    if args.seed is None and not args.config:
        args.seed = TRAIN_SEED  # training data stay off the evaluation seed 0
    cfg = build_config(args)
    # Before the store exists: chunk/worker counts, memory, a long-run warning, and --out
    # (created, probed, free space). A remote Ray cluster's memory is not this machine's.
    local = args.workers if args.ray in (None, "local") else 1
    check_generate(
        cfg,
        args.out,
        chunk_runs=args.chunk_runs,
        workers=local,
        encoding=args.encoding,
        neighbors=args.neighbors,
    )
    if args.ray not in (None, "local"):
        check_ray_address(args.ray)  # before the store exists: a typo costs seconds
    t0 = time.perf_counter()
    out = generate(
        cfg,
        args.out,
        chunk_runs=args.chunk_runs,
        workers=args.workers,
        ray_address=args.ray,
        encoding=args.encoding,
        neighbors=args.neighbors,
        progress=not args.quiet,
    )
    wall = time.perf_counter() - t0
    if not args.quiet:
        c = open_dataset(out).info()["counts"]
        print(
            f"wrote {out}: {c['runs']} runs x {c['control_steps']} control steps x "
            f"{c['agents']} agents = {c['samples']:,} samples, seed {cfg.seed}, "
            f"{args.encoding} encoding, {wall:.1f} s"
        )
    return 0


def _fmt(values: list[float], spec: str = "+.4f") -> str:
    return "[" + ", ".join(format(v, spec) for v in values) + "]"


def format_info(info: dict[str, Any]) -> str:
    """The human-readable text of ``dataset info``."""
    c, cfg, s, lab = info["counts"], info["config"], info["seeds"], info["labels"]
    lines = [
        f"dataset   {info['path']}",
        f"format    {info['format']} (neuroflock {info['version']}, "
        f"commit {info['git_commit'] or 'unknown'})",
        f"scenario  {info['scenario']}: {cfg['agents']} agents, time {cfg['time']:g} "
        f"(dt {cfg['dt']:g}, eta {cfg['eta']}), vmax {cfg['vmax']:g}, amax {cfg['amax']:g}"
        + (f", {cfg['obstacles']} obstacles" if cfg["obstacles"] else ""),
        "counts    "
        f"runs {c['runs']}, control steps {c['control_steps']}, agents {c['agents']}, "
        f"samples {c['samples']:,}",
        f"chunks    {c['chunks_done']}/{c['chunks']} done ({c['chunk_runs']} runs each); "
        f"runs done {c['runs_done']}, samples done {c['samples_done']:,}"
        + ("" if info["complete"] else "  [INCOMPLETE]"),
        f"features  {info['feature_size']} per sample, {info['encoding']} encoding, "
        f"self + {info['neighbors']} nearest neighbours",
        f"cmpc      {', '.join(f'{k} {v}' for k, v in cfg['cmpc'].items())}",
        f"predator  CMPC's prediction rule {info['predator_model']}"
        + ("" if info["shapes"]["pred_pos"][2] else " (no predator in this scenario)"),
        f"seeds     seed {s['seed']}, runs {s['first_run']}..{s['last_run']} ({s['runs']})",
        "shapes    " + ", ".join(f"{k} {tuple(v)}" for k, v in info["shapes"].items()),
        "integrity "
        + (
            f"{info['integrity']} checksum of every chunk file (checked with --verify)"
            if info.get("integrity")
            else "no checksums (written before they existed): altered bytes go unnoticed"
        ),
    ]
    if lab.get("samples"):
        lines += [
            f"labels    over {lab['samples']:,} samples (acceleration components)",
            f"  mean    {_fmt(lab['mean'])}",
            f"  sd      {_fmt(lab['sd'], '.4f')}",
            f"  min     {_fmt(lab['min'])}",
            f"  max     {_fmt(lab['max'])}",
            f"  at the amax bound ({lab['amax']:g}): {100 * lab['at_bound_fraction']:.2f}%",
        ]
    else:
        lines.append("labels    none written yet")
    return "\n".join(lines)


def cmd_dataset_info(args: argparse.Namespace) -> int:
    """``neuroflock dataset info DATA [--verify]``: print the store's summary.

    With ``--verify`` every done chunk's files are checked first; damaged ones are
    listed on stdout, one line each, and the command fails (status 2) with one error
    line naming them and the repair.
    """

    ds = open_dataset(args.data)
    verified = None
    if args.verify:
        damaged = ds.verify(full=True)
        if damaged:
            if not args.json:
                for d in damaged:
                    print(f"damaged   {d.describe()}")
            raise FileFormatError(damage_message(args.data, damaged, ds.layout.chunks))
        done = int(ds.chunks_done.sum())
        verified = {
            "chunks": done,
            "checksums": ds.checksums,
            "damaged": 0,
        }
    info = ds.info()
    if verified is not None:
        info["verified"] = verified
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        print()
    else:
        print(format_info(info))
        if verified is not None:
            how = (
                "sizes and checksums"
                if verified["checksums"]
                else "sizes and headers; no checksums"
            )
            print(f"verified  {verified['chunks']} chunks ({how}): no damage found")
    return 0
