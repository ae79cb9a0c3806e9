"""Train a message-passing controller from CMPC by state, with DAgger, and evaluate it.

Usage: python studies/message_train.py --out runs/message/basic-m2 [--config CONFIG]
       [--rounds-m 2] [--width 16] [--tokens 24] [--radius 20] [--runs 40]
       [--steps 4000] [--dagger 4] [--dagger-runs 10] [--dagger-steps 1500]
       [--batch 32] [--lr 1e-3] [--seed 0] [--eval-runs 20] [--eval-seed 0]
       [--baseline basic-set] [--model-only] [--export-only] [--near-weight 0] [--near 12]
       [--teacher scenario.dpred_min=6 ...]

A thin wrapper over the package's trainer (``neuroflock train --arch message``,
:mod:`neuroflock.workflows.train.message`: training by state, DAgger, phase
checkpoints), then a held-out table. The flags map onto a recipe: ``--runs`` data.runs,
``--rounds-m``/``--width``/``--tokens``/``--radius`` the arch's, ``--steps`` fit.steps,
``--batch`` whole flock states (fit.batch = batch x agents), ``--lr`` with
``lr_schedule = cosine`` over all steps, ``--seed`` fit.seed, ``--dagger``,
``--dagger-runs``, ``--dagger-steps`` the dagger section's, ``--near-weight``/``--near``
hazard.weight/radius (agents near the predator), ``--teacher`` data.set (the run config
of the labelling CMPC; the world flown takes it too, as the set models' data do).

The model folder is ``OUT/model/`` (its recipe in model.json: ``neuroflock train
--recipe OUT/model`` replays it), with the checkpoint ``OUT/model/checkpoint.npz``;
run again with the same flags, training resumes after the last finished phase. Then
held-out: ``--eval-runs`` runs of ``--eval-seed`` (0) flown by CMPC, the shipped
``--baseline`` (``basic-set``) and the trained model, on the same initial states.

``--export-only`` writes ``OUT/model/`` from a checkpoint of this study before it used
the package's trainer, ``OUT/checkpoint.npz`` (its format: :func:`save`), without
training or evaluating: the spec comes from the checkpoint's meta, the scenario and
plant from ``--config``, the radius from ``--radius``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock import simulate
from neuroflock.controllers.message import MessageDNC, make_message, to_model
from neuroflock.core.config import load_config, override
from neuroflock.learning import message
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import save_model
from neuroflock.learning.tokens import hazard_tokens
from neuroflock.scenarios import scenario_of
from neuroflock.workflows.train.message import CHECKPOINT, message_job, train_message
from neuroflock.workflows.train.recipe import PAPER_CONFIGS, Recipe, apply, check_recipe


def save(out: Path, phase: int, net, opt_state, norms, data, meta) -> None:
    """The study's former checkpoint ``OUT/checkpoint.npz`` (what ``--export-only``
    reads), written to a temporary file, then moved."""
    leaves = {f"net{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(net))}
    leaves |= {f"opt{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(opt_state))}
    leaves |= {f"norm_{k}": np.asarray(v) for k, v in norms.items()}
    leaves |= {f"state{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(data[0]))}
    tmp = out / "checkpoint.tmp.npz"
    np.savez(tmp, labels=data[1], phase=phase, meta=json.dumps(meta), **leaves)
    tmp.replace(out / "checkpoint.npz")


def checkpoint_spec(path: Path, scen: Any) -> message.MessageSpec:
    """The spec saved in the checkpoint ``path``'s meta; SystemExit (one line) when the
    scenario of ``--config`` gives other features than it takes."""
    if not path.is_file():
        raise SystemExit(f"{path}: no checkpoint to export")
    saved = json.loads(str(np.load(path, allow_pickle=False)["meta"]))["spec"]
    spec = message.MessageSpec(**saved)
    want = feature_size(scen, spec.tokens, "tokens"), hazard_tokens(scen), scen.dim
    if (spec.inputs, spec.hazard_tokens, spec.outputs) != want:
        raise SystemExit(
            f"{path}: the model takes {spec.inputs} features, {spec.hazard_tokens} world "
            f"tokens, {spec.outputs}D; scenario {scen.name!r} gives {want[0]}, {want[1]}, "
            f"{want[2]}D (pass its --config)"
        )
    return spec


def export(out: Path, cfg: Any, ctrl: MessageDNC, args: argparse.Namespace) -> Path:
    """Write ``OUT/model/`` from ``OUT/checkpoint.npz``: its network and normalisers as a
    model folder of arch ``message``, with the training runs (seed 1, runs 0 .. N - 1:
    N = the checkpoint's states / control steps, as :func:`fly` numbers them) so that
    evaluation refuses them, and the checkpoint's identity."""
    path = out / "checkpoint.npz"
    z = np.load(path, allow_pickle=False)
    template = message.init_params(ctrl.spec)
    leaves, tdef = jax.tree.flatten(template)
    net = jax.tree.unflatten(tdef, [jnp.asarray(z[f"net{i}"]) for i in range(len(leaves))])
    norms = {k[5:]: jnp.asarray(z[k]) for k in z.files if k.startswith("norm_")}
    states, phase = int(z["labels"].shape[0]), int(z["phase"])
    runs, rest = divmod(states, cfg.control_steps)
    if rest:
        raise SystemExit(f"{path}: {states} states are not whole runs of {cfg.control_steps}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    meta = {
        "data": {
            "seeds": {"seed": 1, "runs": list(range(runs)), "rule": "initial_state(cfg, run)"},
            "runs": runs,
            "control_steps": cfg.control_steps,
            "agents": cfg.scenario.agents,
            "dagger_rounds": phase,
        },
        "training": {
            "parameters": message.param_count(ctrl.spec),
            "phases_done": phase + 1,
        },
        "provenance": {
            "study": "studies/message_train.py",
            "checkpoint": str(path),
            "checkpoint_sha256": digest,
            "config": args.config,
            "args": json.loads(str(z["meta"])).get("args"),
        },
    }
    model = to_model(ctrl, {"net": net, **norms}, cfg.plant, meta)
    dest = save_model(out / "model", model)
    print(f"wrote {dest}: {model.meta['training']['parameters']:,} parameters, {runs} runs")
    return dest


def evaluate(
    cfg: Any,
    model_dir: Path,
    runs: int,
    seed: int,
    baseline: str = "basic-set",
    model_only: bool = False,
) -> list[str]:
    """Rows for CMPC, the shipped ``baseline`` and the model folder ``model_dir`` on
    ``runs`` held-out runs of ``seed`` (only the model's with ``model_only``), each flown
    as a user flies it (``--controller dnc --model DIR``)."""
    over = {"runs": runs, "seed": seed, "record.final_only": True}
    ev = override(cfg, over)
    rows = []
    rows_of = (("cmpc", ""), (f"dnc:{baseline}", baseline), ("message", str(model_dir)))
    for label, model in rows_of[2:] if model_only else rows_of:
        c = dataclasses.replace(ev, controller="cmpc" if not model else "dnc", model=model)
        t0 = time.perf_counter()
        m = simulate(c).metrics
        comp = np.asarray(m.per_run["components_final"])
        rows.append(
            f"| {label} | {m.final_diameter_mean:.2f} ({m.final_diameter_sd:.2f}) | "
            f"{m.final_vc_mean:.4f} | {100 * m.ic_rate:.2f}% | {100 * m.oc_rate:.2f}% | "
            f"{100 * m.pc_rate:.2f}% | {m.components_final_mean:.2f} | "
            f"{np.mean(comp == 1):.2f} | {time.perf_counter() - t0:.0f} |"
        )
        print(rows[-1], flush=True)
    return rows


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default="src/neuroflock/configs/paper/table1_basic.toml")
    ap.add_argument("--rounds-m", type=int, default=2, help="message rounds M per step")
    ap.add_argument("--width", type=int, default=16, help="message width W")
    ap.add_argument("--carry", action="store_true", help="carry a message state W wide")
    ap.add_argument(
        "--window", type=int, default=16, help="with --carry: control steps the loss unrolls"
    )
    ap.add_argument("--tokens", type=int, default=24)
    ap.add_argument("--radius", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--dagger", type=int, default=4)
    ap.add_argument("--dagger-runs", type=int, default=10)
    ap.add_argument("--dagger-steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32, help="whole flock states per step")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-runs", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=0)
    ap.add_argument("--baseline", default="basic-set", help="shipped model flown beside it")
    ap.add_argument(
        "--near-weight",
        type=float,
        default=0.0,
        help="extra loss weight of agents within --near of a predator (0: none)",
    )
    ap.add_argument("--near", type=float, default=12.0, help="[length] for --near-weight")
    ap.add_argument(
        "--teacher",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config field of the labelling CMPC only, e.g. scenario.dpred_min=6 "
        "(repeatable; the profiles' [teacher] margins)",
    )
    ap.add_argument(
        "--model-only", action="store_true", help="evaluate only the trained model (no CMPC row)"
    )
    ap.add_argument(
        "--export-only",
        action="store_true",
        help="write OUT/model/ from OUT/checkpoint.npz (no training, no evaluation)",
    )
    return ap.parse_args()


def config_name(path: str) -> str:
    """A paper config by its file name (as the shipped recipes name it), else the path."""
    p = Path(path).resolve()
    return p.name if p.parent == Path(str(PAPER_CONFIGS)).resolve() else str(p)


def recipe_of(args: argparse.Namespace) -> Recipe:
    """The package recipe of the study's flags (``--batch`` whole states: ``fit.batch``
    is in agents' samples; ``--teacher``: ``data.set``; cosine decay over all steps)."""
    bad = [t for t in args.teacher if "=" not in t]
    if bad:
        raise SystemExit(f"--teacher expects KEY=VALUE, got {bad[0]!r}")
    cfg = load_config(args.config)
    dotted = {
        "data.config": config_name(args.config),
        "data.scenario": cfg.scenario.name,
        "data.time": repr(cfg.time),
        "data.runs": str(args.runs),
        "data.seed": "1",
        "arch.arch": "message",
        "arch.rounds": str(args.rounds_m),
        "arch.width": str(args.width),
        **({"arch.carry": "true", "arch.window": str(args.window)} if args.carry else {}),
        "arch.tokens": str(args.tokens),
        "arch.radius": repr(args.radius),
        "fit.steps": str(args.steps),
        "fit.batch": str(args.batch * cfg.scenario.agents),
        "fit.lr": repr(args.lr),
        "fit.lr_schedule": "cosine",
        "fit.seed": str(args.seed),
        "hazard.weight": repr(args.near_weight),
        "hazard.radius": repr(args.near),
        "dagger.rounds": str(args.dagger),
        "dagger.runs": str(args.dagger_runs),
        "dagger.steps": str(args.dagger_steps),
    }
    recipe = apply(Recipe(), dotted)
    return dataclasses.replace(
        recipe, data=dataclasses.replace(recipe.data, set=tuple(args.teacher))
    )


def main() -> int:
    args = parse()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = override(load_config(args.config), {"seed": 1, "record.final_only": True})
    scen = scenario_of(cfg)
    if args.export_only:
        spec = checkpoint_spec(out / "checkpoint.npz", scen)
        export(out, cfg, make_message(spec, scen, args.radius, cfg.plant.amax), args)
        return 0
    folder = out / "model"
    if (out / "checkpoint.npz").is_file() and not (folder / CHECKPOINT).is_file():
        raise SystemExit(
            f"{out / 'checkpoint.npz'}: a checkpoint of the former study, which this one "
            "does not resume: --export-only writes its model, or pass another --out"
        )
    recipe = check_recipe(recipe_of(args))
    job = message_job(recipe)
    spec = job.ctrl.spec
    print(f"{spec}: {message.param_count(spec)} parameters, {spec.bytes_per_step} B/step")
    t_start = time.perf_counter()
    train_message(job, folder, log=lambda line: print(line, flush=True))
    print(f"training wall {time.perf_counter() - t_start:.0f} s (this invocation)", flush=True)
    print(f"wrote {folder}: replay with `neuroflock train --recipe {folder}`")
    print("| controller | D (SD) | VC | IC | OC | PC | components | one piece | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    evaluate(cfg, folder, args.eval_runs, args.eval_seed, args.baseline, args.model_only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
