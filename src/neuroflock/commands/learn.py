"""``neuroflock train`` and ``neuroflock export``: learning a DNC on the command line.

The train flags are generated from the training recipe's fields
(:class:`~neuroflock.workflows.train.recipe.Recipe`: help, unit, range and default), so
the recipe stays the one source of defaults. Registered through
``neuroflock.commands.cli.COMMAND_MODULES``; onnx is imported inside the export command
so that ``neuroflock --help`` stays fast.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from neuroflock.commands.common import check_budget
from neuroflock.commands.flags import add_field_flags, given_fields
from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import parse_sets
from neuroflock.core.locks import folder_lock
from neuroflock.core.paths import check_output_dir, check_output_file
from neuroflock.learning.modelio import MESSAGE_ARCH, TrainedModel, load_model
from neuroflock.scenarios import load_scenario_module
from neuroflock.workflows.export import check_onnx, export_onnx
from neuroflock.workflows.message_export import check_message_onnx, export_message_onnx
from neuroflock.workflows.train.message import message_estimate, message_job, train_message
from neuroflock.workflows.train.recipe import SECTIONS, Recipe, apply
from neuroflock.workflows.train.replay import data_path, ensure_data, model_recipe, prepare, run


def register(sub: Any, add_run_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add the ``train`` and ``export`` subcommands to the subparsers ``sub``."""
    p = sub.add_parser(
        "train",
        help="train a distributed neural controller (DNN, LSTM, set or message) on CMPC data",
        description="Supervised learning of a DNC from a dataset made by `neuroflock "
        "generate`, then optional DAgger rounds: split by run, normalisers fitted on the "
        "training runs, Adam, early stopping and a wall-clock budget. Checkpoints every "
        "epoch into MODEL and resumes from it when run again with the same recipe. "
        "--recipe replays a shipped model's (or a file's) recipe, generating its data "
        "where they are absent; every flag below is a recipe field (--set SECTION.FIELD=V "
        "sets any, data included). --arch message trains by state on flocks that CMPC and "
        "then the learner fly (no DATA), by steps, and resumes after each finished phase.",
    )
    p.add_argument("data", nargs="?", metavar="DATA", help="dataset folder (generate)")
    p.add_argument(
        "--recipe",
        metavar="MODEL|FILE.toml",
        help="start from this recipe: a shipped model's, a model folder's or a TOML file",
    )
    p.add_argument("--out", metavar="MODEL", help="model folder to write")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.FIELD=VALUE",
        help="override a recipe field (repeatable), e.g. fit.lr=1e-3 or data.runs=20",
    )
    p.add_argument(
        "--scenario-module",
        metavar="FILE.py|MODULE",
        help="the file or module that registers the data's scenario, if it is your own",
    )
    p.add_argument("--resume", action="store_true", help="fail unless MODEL has a checkpoint")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard a checkpoint or DAgger rounds of another config in MODEL",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    add_field_flags(p, Recipe(), {"data": "data-", **SECTIONS})
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "export",
        help="export one control step of a trained model to ONNX",
        description="Write an ONNX graph of one control step: raw features (N, F) in, "
        "bounded accelerations (N, d) out (LSTM: h, c in and h_out, c_out out); the "
        "normalisers are inside the graph. A message-passing model's agents exchange "
        "messages inside a step: --onnx is then a folder of its per-agent graphs "
        "encode.onnx, send.onnx, receive.onnx and decode.onnx. Checked against the NumPy "
        "reference with onnxruntime when it is installed.",
    )
    p.add_argument("model", metavar="MODEL", help="model folder (neuroflock train)")
    p.add_argument(
        "--onnx",
        required=True,
        metavar="FILE|FOLDER",
        help="ONNX file to write (a message-passing model: the folder of its graphs)",
    )
    p.add_argument("--amax", type=float, help="acceleration bound (default: the model's)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime check")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_export)


SET_ONLY = ("arch.tokens", "arch.radius", "arch.phi_inputs")
"""Recipe fields only a set model reads: given for another arch, a mistake."""


def train_recipe(args: argparse.Namespace) -> tuple[Recipe, dict[str, Any] | None]:
    """The recipe of the ``train`` command line: ``--recipe`` (or the defaults), then
    the flags, then ``--set``; and the run config a replayed model's data came from."""
    base, generate_cfg = model_recipe(args.recipe) if args.recipe else (Recipe(), None)
    dotted = {**given_fields(args, base), **parse_sets(args.set)}
    arch = dotted.get("arch.arch", base.arch.arch)
    own = sorted(k for k in dotted if k in SET_ONLY)
    if arch not in ("set", MESSAGE_ARCH) and own:
        raise ConfigError(f"{', '.join(own)}: the set arch's fields; add --arch set")
    if args.data:
        dotted["data.path"] = args.data
    return apply(base, dotted), generate_cfg


def cmd_train(args: argparse.Namespace) -> int:
    """``neuroflock train DATA --out MODEL [flags]`` or ``train --recipe MODEL|FILE``."""

    if args.resume and args.fresh:
        raise ConfigError("--resume and --fresh exclude each other")
    recipe, generate_cfg = train_recipe(args)
    message = recipe.arch.arch == MESSAGE_ARCH
    if not args.data and not args.recipe and not message:
        raise ConfigError("train needs DATA (a dataset folder) or --recipe MODEL|FILE")
    out = args.out or (f"runs/models/{Path(args.recipe).stem}" if args.recipe else None)
    if out is None:
        raise ConfigError("train needs --out MODEL (the model folder to write)")
    load_scenario_module(args.scenario_module or "")
    if message:
        return _train_message(args, recipe, generate_cfg, out)
    data = data_path(recipe)
    if args.recipe and not args.data:
        note = ensure_data(recipe, data, generate_cfg, args.quiet)
        if note:
            print(note, file=sys.stderr)
    plan = prepare(recipe, data)
    check_budget(plan.estimate)
    # Before re-encoding or fitting: a bad MODEL folder must not cost the training.
    check_output_dir(out, plan.estimate.disk)
    # One writer per model folder: a second train on it gets a one-line error.
    with folder_lock(out, what="train"):
        model = run(plan, out, progress=not args.quiet, fresh=args.fresh, resume=args.resume)
    if not args.quiet:
        m = model.meta["metrics"]
        print(
            f"wrote {out}: {model.spec.arch} {model.meta['training']['parameters']:,} "
            f"parameters, {m['epochs']} epochs (stopped: {m['stopped']}, best "
            f"{m['best_epoch']}), val loss {m['val_loss']:.4g} (normalised), val MSE "
            f"{m['val_mse']:.4g} (accel^2), {m['wall_seconds']:.0f} s"
        )
    return 0


def _train_message(
    args: argparse.Namespace, recipe: Recipe, generate_cfg: dict[str, Any] | None, out: str
) -> int:
    """``train`` of arch message: by state, on flocks it flies (no DATA)."""
    job = message_job(recipe, generate_cfg)
    estimate = message_estimate(job)
    check_budget(estimate)
    check_output_dir(out, estimate.disk)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    if not args.quiet:
        s = job.ctrl.spec
        log(f"{s}: {job.ctrl.spec.bytes_per_step} B/step; {estimate.what}")
    with folder_lock(out, what="train"):
        model = train_message(
            job, out, log=None if args.quiet else log, fresh=args.fresh, resume=args.resume
        )
    if not args.quiet and model is not None:
        m, t = model.meta["metrics"], model.meta["training"]
        print(
            f"wrote {out}: message {t['parameters']:,} parameters, phases done "
            f"{t['phases_done']}, last loss {m['phase_losses'][-1]:.4g} (normalised), "
            f"{m['wall_seconds']:.0f} s"
        )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """``neuroflock export MODEL --onnx FILE`` (a message model: ``--onnx FOLDER``)."""

    model = load_model(args.model)
    if args.amax is not None and not (math.isfinite(args.amax) and args.amax > 0):
        raise ConfigError(f"--amax must be a positive finite number, got {args.amax}")
    # The graph holds the weights as constants: their size, twice for headroom.
    weights = sum(int(getattr(t, "nbytes", 0)) for t in model.tensors.values())
    message = model.spec.arch == MESSAGE_ARCH
    if message:  # four graphs, each with the weights it uses
        check_output_dir(args.onnx, 2 * weights + 2**22, what="--onnx")
        path = export_message_onnx(model, args.onnx, args.amax)[0].parent
    else:
        check_output_file(args.onnx, 2 * weights + 2**20, what="--onnx")
        path = export_onnx(model, args.onnx, args.amax)
    note = "not checked"
    if not args.no_check:
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            note = "not checked: onnxruntime is not installed"
        else:
            check = check_message_onnx if message else check_onnx
            worst = check(model, path, args.amax)
            if worst > 1e-4:
                raise ConfigError(f"ONNX check failed: max difference {worst:.3g}")
            note = f"onnxruntime matches the NumPy reference to {worst:.2g}"
    if not args.quiet:
        print(f"wrote {_written(model, path)} ({model.spec.arch}, {note})", file=sys.stdout)
    return 0


def _written(model: TrainedModel, path: Path) -> str:
    """What the export wrote, in words (a message model's cost on the wire too)."""
    if model.spec.arch != MESSAGE_ARCH:
        return str(path)
    s = model.spec
    return (
        f"{path}/{{encode,send,receive,decode}}.onnx: {s.rounds} rounds of {s.width} "
        f"float32, {s.bytes_per_step} bytes an agent sends per control step"
    )
