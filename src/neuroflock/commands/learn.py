"""``neuroflock train`` and ``neuroflock export``: learning a DNC on the command line.

Registered through ``neuroflock.commands.cli.COMMAND_MODULES``; JAX, flax, optax and onnx are
imported inside the command functions so that ``neuroflock --help`` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from typing import Any

from neuroflock.commands.common import check_budget
from neuroflock.commands.data import ENCODING_CHOICES
from neuroflock.core.budget import RUNTIME_BYTES, Estimate
from neuroflock.core.config import PerturbConfig, check_perturb, override
from neuroflock.core.errors import ConfigError
from neuroflock.core.locks import folder_lock
from neuroflock.core.paths import check_output_dir, check_output_file
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import ARCHS, PHI_INPUTS, load_model, read_meta, shipped_models
from neuroflock.scenarios import load_scenario_module
from neuroflock.workflows.dagger import dagger, round_plan
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.export import check_onnx, export_onnx
from neuroflock.workflows.train.config import TrainConfig, check_train_config
from neuroflock.workflows.train.fit import fit


def register(sub: Any, add_run_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add the ``train``, ``export`` and ``models`` subcommands to the subparsers ``sub``."""
    p = sub.add_parser(
        "train",
        help="train a distributed neural controller (DNN, LSTM or set) on CMPC data",
        description="Supervised learning of a DNC from a dataset made by `neuroflock "
        "generate`: split by run, normalisers fitted on the training runs, Adam, early "
        "stopping within an epoch and a wall-clock budget. Checkpoints every epoch into "
        "MODEL and resumes from it when run again with the same config.",
    )
    p.add_argument("data", metavar="DATA", help="dataset folder (neuroflock generate)")
    p.add_argument(
        "--scenario-module",
        metavar="FILE.py|MODULE",
        help="the file or module that registers the data's scenario, if it is your own",
    )
    p.add_argument(
        "--arch",
        choices=ARCHS,
        help="default dnn; set: neighbourhood tokens within --radius, at most --tokens, "
        "pooled permutation-invariantly (not the paper's; the data are re-encoded)",
    )
    p.add_argument("--tokens", type=int, help="set: the most neighbour tokens K (default 24)")
    p.add_argument(
        "--radius", type=float, help="set: sensing radius (default 20; the 5 nearest always)"
    )
    p.add_argument(
        "--phi-inputs",
        choices=PHI_INPUTS,
        help="set: what phi sees of a token: geo (default: position, velocity, distance, "
        "inverse-distance vector, radial speed; and a sum pool) or pv (position and velocity "
        "only, the first set models)",
    )
    p.add_argument("--out", required=True, metavar="MODEL", help="model folder to write")
    p.add_argument("--hidden", type=int, help="units per layer (0: the paper's)")
    p.add_argument("--layers", type=int, help="hidden layers (0: the paper's)")
    p.add_argument(
        "--activation",
        choices=("sigmoid", "relu", "tanh"),
        help="hidden/cell activation (default: the paper's, sigmoid; relu for the 3D DNN)",
    )
    p.add_argument("--window", type=int, help="LSTM window W (default 16)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default 1e-4)")
    p.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine"),
        help="constant (the paper's) or cosine decay over --epochs to 1%% of --lr",
    )
    p.add_argument("--batch", type=int, help="minibatch size (default 500)")
    p.add_argument("--epochs", type=int, help="epoch budget (default 10000)")
    p.add_argument(
        "--budget-minutes",
        type=float,
        help="wall-clock budget over every resumed invocation (default 15 for dnn, 30 for lstm)",
    )
    p.add_argument("--patience", type=int, help="early stopping (default 100)")
    p.add_argument(
        "--epoch-steps",
        type=int,
        help="optimiser steps per epoch, drawn from all the training data (default 0: one "
        "pass); keeps every DAgger retraining's cost constant",
    )
    p.add_argument(
        "--val-max",
        type=int,
        help="validation samples per epoch at most, a seeded subset (default 0: all)",
    )
    p.add_argument(
        "--hazard-weight",
        type=float,
        help="extra loss weight of samples nearer than --hazard-radius to an obstacle or "
        "the predator: they count 1 + W times (default 0: all count once)",
    )
    p.add_argument(
        "--hazard-radius",
        type=float,
        help="distance to a hazard under which --hazard-weight applies (default 4)",
    )
    p.add_argument(
        "--pair-weight",
        type=float,
        help="extra loss weight of samples whose nearest neighbour is nearer than "
        "--pair-radius: they count 1 + W times (default 0: off)",
    )
    p.add_argument(
        "--pair-radius",
        type=float,
        help="nearest-neighbour distance under which --pair-weight applies (default 3)",
    )
    p.add_argument("--val-fraction", type=float, help="runs held out (0.2)")
    p.add_argument("--seed", type=int, help="split, init and shuffle seed")
    p.add_argument(
        "--encoding",
        choices=ENCODING_CHOICES,
        help="re-encode the dataset's trajectories (default: the dataset's encoding)",
    )
    p.add_argument("--resume", action="store_true", help="fail unless MODEL has a checkpoint")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard a checkpoint or DAgger rounds of another config in MODEL",
    )
    p.add_argument(
        "--dagger",
        type=int,
        default=0,
        metavar="K",
        help="K DAgger rounds after training: roll out the DNC, label its states with "
        "CMPC, aggregate, retrain from the current weights (each retraining under "
        "--dagger-epochs and the same --budget-minutes/--patience). Finished rounds are "
        "kept in MODEL/dagger/ and reused when run again: a killed run goes on from its "
        "last round, a larger K extends a finished run (default 0)",
    )
    p.add_argument(
        "--dagger-runs", type=int, default=10, help="flocks rolled out per DAgger round (10)"
    )
    p.add_argument(
        "--dagger-agents",
        metavar="N|NxR,...",
        help="flock size of the DAgger rollouts, a multiple of the data's n: N for every "
        "round, or NxR,... for R rounds at N each, in order, summing to --dagger (e.g. "
        "30x24,300x6); a round at N > n flies --dagger-runs * n / N flocks (at least one), "
        "each split into runs of n agents. Default: the data's n",
    )
    p.add_argument(
        "--dagger-epochs",
        type=int,
        default=0,
        help="epoch budget of each DAgger retraining (default 0: --epochs)",
    )
    p.add_argument(
        "--dagger-perturb",
        metavar="FIELD=V,...",
        help="the DAgger rollouts fly perturbed, e.g. pos_noise=0.2,vel_noise=0.2,delay=1,"
        "dropout=0.1 (fields of [perturb], docs/robustness.md); the learner is trained on "
        "what it sensed, CMPC labels the true state",
    )
    p.add_argument(
        "--dagger-perturb-every",
        type=int,
        default=1,
        metavar="K",
        help="with --dagger-perturb: only rounds 1, 1+K, ... fly perturbed, the others clean "
        "(default 1: every round)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "export",
        help="export one control step of a trained model to ONNX",
        description="Write an ONNX graph of one control step: raw features (N, F) in, "
        "bounded accelerations (N, d) out (LSTM: h, c in and h_out, c_out out); the "
        "normalisers are inside the graph. Checked against the NumPy reference with "
        "onnxruntime when it is installed.",
    )
    p.add_argument("model", metavar="MODEL", help="model folder (neuroflock train)")
    p.add_argument("--onnx", required=True, metavar="FILE", help="ONNX file to write")
    p.add_argument("--amax", type=float, help="acceleration bound (default: the model's)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime check")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "models",
        help="list the trained models that ship with neuroflock",
        description="The shipped models, usable by name wherever a model folder is taken "
        "(--model basic-dnn, dnc:basic-dnn; a folder of that name wins): scenario, "
        "architecture, parameters, training seeds, training wall time and the held-out "
        "figures recorded when they were shipped. With a NAME: that model's provenance.",
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="one shipped model: its details")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_models)


def train_config(args: argparse.Namespace) -> Any:
    """The :class:`~neuroflock.workflows.train.config.TrainConfig` of the ``train`` flags."""

    # Flags default to None so that TrainConfig stays the one source of defaults.
    names = (
        "arch",
        "hidden",
        "layers",
        "activation",
        "window",
        "lr",
        "lr_schedule",
        "batch",
        "epochs",
        "budget_minutes",
        "patience",
        "val_fraction",
        "seed",
        "epoch_steps",
        "val_max",
        "hazard_weight",
        "hazard_radius",
        "pair_weight",
        "pair_radius",
        "tokens",
        "radius",
        "phi_inputs",
    )
    given = {k: getattr(args, k) for k in names if getattr(args, k, None) is not None}
    return check_train_config(TrainConfig(**given))


MODEL_BYTES = 16 * 2**20
"""Upper estimate of a model folder without DAgger rounds (weights, checkpoint, JSON)."""


def train_estimate(
    ds: Any, features: Any, dagger_rounds: int, dagger_rows: int, size: int = 0
) -> Estimate:
    """Memory and disk of ``train`` on the dataset ``ds``: its features and labels are
    read whole (with a float32 copy of each split); ``dagger_rounds`` DAgger rounds write
    ``dagger_rows`` runs of the data's n agents in all (``round_plan``: a round of larger
    flocks about as many agent trajectories as one of n) and keep them for the next fit.
    ``size``: the feature size F trained on when the data are re-encoded (0: the store's)."""
    shape = features.shape  # (R, K, n, F)
    runs, k, n, f = (int(x) for x in shape)
    f = size or f
    d = int(ds.labels.shape[-1])
    per_run = k * n * (f + d) * 4
    data = runs * per_run
    rounds = dagger_rows * per_run
    return Estimate(
        memory=RUNTIME_BYTES + 2 * (data + rounds),
        disk=MODEL_BYTES * (1 + dagger_rounds) + rounds,
        seconds=0.0,  # bounded by --budget-minutes
        step_seconds=0.0,
        what=f"train on {runs} runs x {k} control steps x {n} agents",
    )


def parse_perturb(text: str) -> PerturbConfig:
    """``FIELD=V,FIELD=V`` -> a checked :class:`PerturbConfig` (ConfigError, one line)."""
    pairs = {}
    for item in (t.strip() for t in text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--dagger-perturb takes FIELD=V,FIELD=V, got {text!r}")
        pairs[f"perturb.{key.strip()}"] = value.strip()
    return check_perturb(override(_PerturbOnly(), pairs).perturb)


@dataclasses.dataclass(frozen=True)
class _PerturbOnly:
    """A one-section config, so override's messages name the key as ``perturb.X``."""

    perturb: PerturbConfig = dataclasses.field(default_factory=PerturbConfig)


def parse_dagger_agents(text: str | None, rounds: int) -> tuple[int, ...] | int:
    """``--dagger-agents``: ``N`` (every round) or ``NxR,...`` (R rounds at N, in order,
    summing to ``rounds``) -> one size, or one per round (ConfigError, one line)."""
    if text is None:
        return 0
    sizes: list[int] = []
    for item in (t.strip() for t in text.split(",")):
        size, sep, count = item.partition("x")
        try:
            n, r = int(size), int(count) if sep else 1
        except ValueError:
            n = r = 0
        if n < 1 or r < 1:
            raise ConfigError(f"--dagger-agents takes N or NxR,NxR,..., got {text!r}")
        sizes += [n] * r
    if "x" not in text and len(sizes) == 1:
        return sizes[0]
    if len(sizes) != rounds:
        raise ConfigError(
            f"--dagger-agents {text!r} gives {len(sizes)} rounds, --dagger asks for {rounds}"
        )
    return tuple(sizes)


def cmd_train(args: argparse.Namespace) -> int:
    """``neuroflock train DATA --arch A --out MODEL``."""

    cfg = train_config(args)
    if cfg.arch != "set" and getattr(args, "phi_inputs", None):
        raise ConfigError("--phi-inputs is the set arch's: add --arch set")
    if args.resume and args.fresh:
        raise ConfigError("--resume and --fresh exclude each other")
    if args.dagger < 0 or args.dagger_runs < 1 or args.dagger_epochs < 0:
        raise ConfigError("--dagger and --dagger-epochs must be >= 0, --dagger-runs >= 1")
    perturb = parse_perturb(args.dagger_perturb) if args.dagger_perturb else None
    if args.dagger_agents is not None and not args.dagger:
        raise ConfigError("--dagger-agents sizes the DAgger rollouts: give --dagger K too")
    if perturb is not None and not args.dagger:
        raise ConfigError("--dagger-perturb perturbs the DAgger rollouts: give --dagger K too")
    if args.dagger_perturb_every < 1:
        raise ConfigError(
            f"--dagger-perturb-every must be at least 1, got {args.dagger_perturb_every}"
        )
    load_scenario_module(args.scenario_module or "")
    ds = open_dataset(args.data)
    if not ds.complete:
        raise ConfigError(
            f"dataset {args.data!r} is incomplete: finish it with the same generate command"
        )
    if cfg.arch == "set" and args.encoding not in (None, "tokens"):
        raise ConfigError(f"--arch set takes token features, not --encoding {args.encoding}")
    if cfg.arch != "set" and args.encoding == "tokens":
        raise ConfigError("--encoding tokens is the set arch's: add --arch set")
    if args.dagger or args.encoding or cfg.arch == "set":
        # DAgger flies the data's scenario, re-encoding needs it: check it before any work.
        _ = ds.scenario
    meta = dict(ds.meta, path=str(args.data))
    features: Any = ds.features
    size = 0
    if cfg.arch == "set":  # the tokens are wider than the stored slot features
        size = feature_size(ds.scenario, cfg.tokens, "tokens")
    # Flock sizes checked before any work (a size that is no multiple of n, a schedule
    # of the wrong length), and the rounds' share of memory from them.
    agents = parse_dagger_agents(args.dagger_agents, args.dagger)
    n = int(ds.labels.shape[2])
    rows = sum(round_plan(agents, args.dagger, args.dagger_runs, n)[2])
    est = check_budget(train_estimate(ds, features, args.dagger, rows, size))
    # Before re-encoding or fitting: a bad MODEL folder must not cost the training.
    check_output_dir(args.out, est.disk)
    # One writer per model folder: a second train on it gets a one-line error.
    with folder_lock(args.out, what="train"):
        if cfg.arch == "set":
            features = ds.encode("tokens", neighbors=cfg.tokens, radius=cfg.radius)
            meta.update(encoding="tokens", neighbors=cfg.tokens, radius=cfg.radius)
        elif args.encoding and args.encoding != ds.encoding:
            features = ds.encode(args.encoding)
            meta["encoding"] = args.encoding
        model = fit(
            features,
            ds.labels,
            meta,
            cfg,
            args.out,
            progress=not args.quiet,
            fresh=args.fresh,
            require_checkpoint=args.resume,
        )
        if args.dagger:
            model = dagger(
                model,
                ds,
                cfg,
                args.out,
                rounds=args.dagger,
                runs=args.dagger_runs,
                epochs=args.dagger_epochs,
                progress=not args.quiet,
                features=features,
                meta=meta,
                fresh=args.fresh,
                perturb=perturb,
                perturb_every=args.dagger_perturb_every,
                agents=agents,
            )
    if not args.quiet:
        m = model.meta["metrics"]
        print(
            f"wrote {args.out}: {model.spec.arch} {model.meta['training']['parameters']:,} "
            f"parameters, {m['epochs']} epochs (stopped: {m['stopped']}, best "
            f"{m['best_epoch']}), val loss {m['val_loss']:.4g} (normalised), val MSE "
            f"{m['val_mse']:.4g} (accel^2), {m['wall_seconds']:.0f} s"
        )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """``neuroflock export MODEL --onnx FILE``."""

    model = load_model(args.model)
    if args.amax is not None and not (math.isfinite(args.amax) and args.amax > 0):
        raise ConfigError(f"--amax must be a positive finite number, got {args.amax}")
    # The graph holds the weights as constants: their size, twice for headroom.
    weights = sum(int(getattr(t, "nbytes", 0)) for t in model.tensors.values())
    check_output_file(args.onnx, 2 * weights + 2**20, what="--onnx")
    path = export_onnx(model, args.onnx, args.amax)
    note = "not checked"
    if not args.no_check:
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            note = "not checked: onnxruntime is not installed"
        else:
            worst = check_onnx(model, path, args.amax)
            if worst > 1e-4:
                raise ConfigError(f"ONNX check failed: max difference {worst:.3g}")
            note = f"onnxruntime matches the NumPy reference to {worst:.2g}"
    if not args.quiet:
        print(f"wrote {path} ({model.spec.arch}, {note})", file=sys.stdout)
    return 0


def model_summary(name: str, doc: dict[str, Any]) -> dict[str, Any]:
    """One shipped model's row of ``neuroflock models``: from its (checked) model.json."""
    arch = doc["architecture"]
    prov = doc.get("provenance") or {}
    held = doc.get("held_out") or {}
    shape = f"{arch['layers']} x {arch['hidden']} {arch['activation']}"
    if arch["arch"] == "set":  # phi is one layer; rho has `layers`
        shape = f"K {arch['tokens']}, rho {shape}"
        if arch.get("phi_inputs", "pv") != "pv":
            shape += f", phi {arch['phi_inputs']}"
    return {
        "name": name,
        "scenario": doc["scenario"]["name"],
        "arch": f"{arch['arch'].upper()} {shape}",
        "parameters": int(arch.get("parameters", 0)),
        "training_seeds": prov.get("training_seeds", [doc.get("training", {}).get("seed")]),
        "training_minutes": (
            round(prov["training_wall_seconds"] / 60, 1)
            if isinstance(prov.get("training_wall_seconds"), int | float)
            else None
        ),
        "held_out": held,
    }


def _held_out_text(held: dict[str, Any]) -> str:
    """``D 23.63 (+7.8% vs CMPC 21.92), IC 0.00%, 100 runs seed 0`` or ``-``."""
    if not held:
        return "-"
    parts = []
    if isinstance(held.get("diameter"), int | float):
        d = f"D {held['diameter']:.2f}"
        if isinstance(held.get("cmpc_diameter"), int | float) and held["cmpc_diameter"] > 0:
            gap = 100 * (held["diameter"] / held["cmpc_diameter"] - 1)
            d += f" ({gap:+.1f}% vs CMPC {held['cmpc_diameter']:.2f})"
        parts.append(d)
    for key, label in (("ic_rate", "IC"), ("oc_rate", "OC"), ("pc_rate", "PC")):
        if isinstance(held.get(key), int | float):
            parts.append(f"{label} {100 * held[key]:.2f}%")
    if held.get("runs") is not None:
        parts.append(f"{held['runs']} runs seed {held.get('seed')}")
    return ", ".join(parts)


def cmd_models(args: argparse.Namespace) -> int:
    """``neuroflock models [NAME] [--json]``."""
    import json

    found = shipped_models()
    if args.name is not None:
        if args.name not in found:
            raise ConfigError(
                f"no shipped model {args.name!r} (shipped: {', '.join(found) or 'none'})"
            )
        found = {args.name: found[args.name]}
    rows = []
    for name, folder in found.items():
        doc = read_meta(folder)
        row = model_summary(name, doc)
        if args.name is not None:
            row["provenance"] = doc.get("provenance") or {}
            row["folder"] = str(folder)
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no shipped models")
        return 0
    if args.name is not None:
        row = rows[0]
        for key in ("name", "scenario", "arch", "parameters", "training_seeds", "folder"):
            print(f"{key}: {row[key]}")
        print(f"held out: {_held_out_text(row['held_out'])}")
        for key, value in row["provenance"].items():
            print(f"provenance.{key}: {value}")
        return 0
    head = ("name", "scenario", "architecture", "params", "seeds", "train min", "held out")
    table = [
        (
            r["name"],
            r["scenario"],
            r["arch"],
            f"{r['parameters']:,}",
            ",".join(str(s) for s in r["training_seeds"]),
            "-" if r["training_minutes"] is None else f"{r['training_minutes']:g}",
            _held_out_text(r["held_out"]),
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    for line in (head, *table):
        print("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip())
    return 0
