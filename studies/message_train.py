"""Train a message-passing controller from CMPC by state, with DAgger, and evaluate it.

Usage: python studies/message_train.py --out runs/message/basic-m2 [--config CONFIG]
       [--rounds-m 2] [--width 16] [--tokens 24] [--radius 20] [--runs 40]
       [--steps 4000] [--dagger 4] [--dagger-runs 10] [--dagger-steps 1500]
       [--batch 32] [--lr 1e-3] [--seed 0] [--eval-runs 20] [--eval-seed 0]
       [--baseline basic-set] [--model-only] [--export-only] [--near-weight 0] [--near 12]
       [--teacher scenario.dpred_min=6 ...]

Training by state (docs/message_passing.md): the data keep every agent of every visited
state (positions, velocities, the world), and every optimizer step samples ``--batch``
whole flock states, builds their tokens and kNN inside the jitted loss and fits all
agents' accelerations to CMPC's labels (mean squared error in normalised units), so
the messages see the neighbours they will see when flown. Phases:

1. CMPC flies ``--runs`` flocks of the training seed 1 (runs 0 ..); each state and
   its CMPC acceleration is kept; the normalisers are fitted (the set model's: one mean
   and std per token value, geo scaling) and the network trains ``--steps`` steps;
2. ``--dagger`` rounds: the learner flies ``--dagger-runs`` new flocks of seed 1, CMPC
   labels every state it visits (warm-started along the learner's trajectory), the
   states join the data and the network trains ``--dagger-steps`` more steps;
3. held-out: ``--eval-runs`` runs of ``--eval-seed`` (0) flown by CMPC, the shipped
   ``--baseline`` (``basic-set``) and the trained model, on the same initial states.

Each finished phase is saved in ``OUT/checkpoint.npz`` (weights, Adam state,
normalisers, data, phase); run again with the same arguments, it resumes after the last
finished phase. At the end of training the model is written as a model folder,
``OUT/model/`` (arch ``message``: flown by ``neuroflock simulate ... --controller dnc
--model OUT/model``). ``--export-only`` writes that folder from an existing
``OUT/checkpoint.npz`` without training or evaluating: the spec comes from the
checkpoint's meta, the scenario and plant from ``--config``, the radius from
``--radius``. Not yet the package's ``train`` command.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from neuroflock import simulate
from neuroflock.controllers import base as controllers
from neuroflock.controllers import make_controller
from neuroflock.controllers.message import MessageDNC, make_message, message_params, to_model
from neuroflock.core.config import load_config, override
from neuroflock.core.state import bound_norm
from neuroflock.learning import message
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import Normalizer, save_model
from neuroflock.learning.tokens import fit_token_normalizer, hazard_tokens
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import make_dynamics, world_step


@partial(jax.jit, static_argnames=("learner", "teacher", "dyn", "steps"))
def rollout(learner, teacher, dyn, steps, l_params, t_params, state):
    """Fly ``learner``; ``teacher`` labels every state. Returns the states (a FlockState
    of leaves ``(steps, B, ...)``), labels ``(steps, B, n, d)`` and the learner's
    bounded actions."""

    def body(c, _):
        s, lc, tc = c
        acc, lc = learner.step(l_params, s, lc)
        label, tc = teacher.step(t_params, s, tc)
        label = bound_norm(label, dyn.plant.amax)
        nxt, _ = world_step(dyn, s, acc)
        return (nxt, lc, tc), (s, label, bound_norm(acc, dyn.plant.amax))

    carry = (state, learner.init(l_params, state), teacher.init(t_params, state))
    _, out = jax.lax.scan(body, carry, None, length=steps)
    return out


def flatten_states(states: Any) -> Any:
    """``(steps, B, ...)`` leaves -> ``(steps * B, ...)``: one batch of flock states."""
    return jax.tree.map(
        lambda a: np.asarray(a).reshape(a.shape[0] * a.shape[1], *a.shape[2:]), states
    )


def fly(
    cfg: Any, learner: Any, l_params: Any, runs: int, first: int, teacher_over: dict | None = None
) -> tuple[Any, np.ndarray]:
    """States and CMPC labels of ``runs`` flocks (runs ``first ..`` of ``cfg.seed``).

    ``teacher_over``: dotted config fields of the labelling CMPC only (its cost, e.g. a
    ``scenario.dpred_min`` margin, as the profiles' ``[teacher]``); the world flown is
    ``cfg``'s."""
    scen = scenario_of(cfg)
    t_cfg = override(dataclasses.replace(cfg, controller="cmpc"), teacher_over or {})
    teacher, t_params = make_controller(t_cfg, scenario_of(t_cfg))
    if learner is None:
        learner, l_params = teacher, t_params
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, cfg.scenario.predator_factor)
    state = initial_state(cfg, runs=runs, first_run=first)
    states, labels, acts = rollout(
        learner, teacher, dyn, cfg.control_steps, l_params, t_params, state
    )
    labels = np.asarray(labels, np.float32)
    err = float(np.mean(np.sum((np.asarray(acts) - labels) ** 2, axis=-1)) / labels.shape[-1])
    print(f"  flew {runs} flocks from run {first}: on-policy MSE {err:.5f}", flush=True)
    return flatten_states(states), labels.reshape(-1, *labels.shape[2:])


def fit_norms(ctrl: MessageDNC, states: Any, labels: np.ndarray) -> tuple[Normalizer, Normalizer]:
    """The set model's input normaliser (geo) and the labels' on a sample of states."""
    pick = np.random.default_rng(0).choice(labels.shape[0], min(2000, labels.shape[0]), False)
    sub = take(states, pick)
    feats = np.asarray(jax.jit(ctrl.graph)(sub)[0])
    s = ctrl.spec
    x = fit_token_normalizer(
        feats, s.tokens, s.outputs, 1e-3, s.phi_inputs == "geo", s.hazard_tokens
    )
    return x, Normalizer.fit(labels, 1e-3)


def make_train_step(ctrl: MessageDNC, opt: Any, near_weight: float = 0.0, near: float = 12.0):
    """A jitted ``(params, opt_state, states, labels) -> (params, opt_state, loss)``.

    ``near_weight`` > 0: an agent within ``near`` [length] of a predator counts
    ``1 + near_weight`` times in the mean (the escape states are a few per cent of the
    agents on CMPC's flights)."""

    def loss_fn(net, norms, states, labels):
        feats, idx = ctrl.graph(states)
        x = (feats - norms["x_mean"]) / norms["x_std"]
        y, _ = message.apply(ctrl.spec, net, x, idx, None)
        target = (labels - norms["y_mean"]) / norms["y_std"]
        err = jnp.mean((y - target) ** 2, axis=-1)  # (B, n)
        if near_weight <= 0 or states.pred_pos.shape[-2] == 0:
            return jnp.mean(err)
        gap = states.pos[:, :, None, :] - states.pred_pos[:, None, :, :]
        close = jnp.any(jnp.sum(gap * gap, axis=-1) < near * near, axis=-1)
        w = 1.0 + near_weight * close
        return jnp.sum(w * err) / jnp.sum(w)

    @jax.jit
    def step(net, opt_state, norms, states, labels):
        loss, grad = jax.value_and_grad(loss_fn)(net, norms, states, labels)
        upd, opt_state = opt.update(grad, opt_state, net)
        return optax.apply_updates(net, upd), opt_state, loss

    return step


def take(states: Any, pick: np.ndarray) -> Any:
    """The states ``pick`` of a flattened batch, as device arrays."""
    return jax.tree.map(lambda a: jnp.asarray(a[pick]), states)


def train(ctrl, step, net, opt_state, norms, data, steps, batch, seed):
    """``steps`` optimizer steps on minibatches of ``batch`` whole states."""
    states, labels = data
    total = labels.shape[0]
    rng = np.random.default_rng(seed)
    losses = []
    for i in range(steps):
        pick = rng.integers(0, total, batch)
        sb = take(states, pick)
        net, opt_state, loss = step(net, opt_state, norms, sb, jnp.asarray(labels[pick]))
        losses.append(float(loss))
        if (i + 1) % 500 == 0:
            print(f"  step {i + 1}/{steps}: loss {np.mean(losses[-500:]):.4f}", flush=True)
    return net, opt_state


def save(out: Path, phase: int, net, opt_state, norms, data, meta) -> None:
    """Everything to resume after ``phase`` (written to a temporary file, then moved)."""
    leaves = {f"net{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(net))}
    leaves |= {f"opt{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(opt_state))}
    leaves |= {f"norm_{k}": np.asarray(v) for k, v in norms.items()}
    leaves |= {f"state{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(data[0]))}
    tmp = out / "checkpoint.tmp.npz"
    np.savez(tmp, labels=data[1], phase=phase, meta=json.dumps(meta), **leaves)
    tmp.replace(out / "checkpoint.npz")


def load(out: Path, net, opt_state, data_like):
    """The saved phase, weights, Adam state, normalisers and data (None: no checkpoint)."""
    path = out / "checkpoint.npz"
    if not path.exists():
        return None
    z = np.load(path, allow_pickle=False)

    def fill(tree, tag):
        leaves, tdef = jax.tree.flatten(tree)
        return jax.tree.unflatten(tdef, [jnp.asarray(z[f"{tag}{i}"]) for i in range(len(leaves))])

    norms = {k[5:]: jnp.asarray(z[k]) for k in z.files if k.startswith("norm_")}
    states = jax.tree.unflatten(
        jax.tree.structure(data_like),
        [z[f"state{i}"] for i in range(len(jax.tree.leaves(data_like)))],
    )
    return int(z["phase"]), fill(net, "net"), fill(opt_state, "opt"), norms, (states, z["labels"])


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
            "bytes_per_step": ctrl.spec.bytes_per_step,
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
    ctrl: MessageDNC,
    params: Any,
    runs: int,
    seed: int,
    baseline: str = "basic-set",
    model_only: bool = False,
) -> list[str]:
    """Rows for CMPC, the shipped ``baseline`` and the model on ``runs`` held-out runs
    of ``seed`` (only the model's with ``model_only``)."""
    over = {"runs": runs, "seed": seed, "record.final_only": True}
    ev = override(cfg, over)
    rows = []
    factory = controllers._REGISTRY["dnc"]
    rows_of = (("cmpc", ""), (f"dnc:{baseline}", baseline), ("message", "msg"))
    for label, model in rows_of[2:] if model_only else rows_of:
        c = dataclasses.replace(ev, controller="cmpc" if not model else "dnc", model=model)
        if label == "message":
            controllers._REGISTRY["dnc"] = lambda *_: (ctrl, params)
        try:
            t0 = time.perf_counter()
            m = simulate(c).metrics
        finally:
            controllers._REGISTRY["dnc"] = factory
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


def main() -> int:
    args = parse()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    bad = [t for t in args.teacher if "=" not in t]
    if bad:
        raise SystemExit(f"--teacher expects KEY=VALUE, got {bad[0]!r}")
    teacher_over = dict(t.split("=", 1) for t in args.teacher)
    cfg = override(load_config(args.config), {"seed": 1, "record.final_only": True})
    scen = scenario_of(cfg)
    f = feature_size(scen, args.tokens, "tokens")
    spec = message.MessageSpec(
        f,
        scen.dim,
        args.tokens,
        rounds=args.rounds_m,
        width=args.width,
        hazard_tokens=hazard_tokens(scen),
    )
    if args.export_only:
        spec = checkpoint_spec(out / "checkpoint.npz", scen)
    ctrl = make_message(spec, scen, args.radius, cfg.plant.amax)
    print(f"{spec}: {message.param_count(spec)} parameters, {spec.bytes_per_step} B/step")
    if args.export_only:
        export(out, cfg, ctrl, args)
        return 0
    total = args.steps + args.dagger * args.dagger_steps
    opt = optax.adam(optax.cosine_decay_schedule(args.lr, total))
    net = message.init_params(spec, args.seed)
    opt_state = opt.init(net)
    step = make_train_step(ctrl, opt, args.near_weight, args.near)
    first, phase = 0, -1
    data, norms = None, None
    state_like = initial_state(cfg, runs=1)
    got = load(out, net, opt_state, state_like)
    if got is not None:
        phase, net, opt_state, norms, data = got
        print(f"resumed after phase {phase}")
    for p in range(args.dagger + 1):
        if p <= phase:
            continue
        first = args.runs + (p - 1) * args.dagger_runs if p else 0
        if p == 0:
            data = fly(cfg, None, None, args.runs, 0, teacher_over)
            x_norm, y_norm = fit_norms(ctrl, *data)
            norms = message_params({}, (x_norm.mean, x_norm.std), (y_norm.mean, y_norm.std))
            del norms["net"]
        else:
            params = {"net": net, **norms}
            new = fly(cfg, ctrl, params, args.dagger_runs, first, teacher_over)
            data = (
                jax.tree.map(lambda a, b: np.concatenate([a, b]), data[0], new[0]),
                np.concatenate([data[1], new[1]]),
            )
        steps = args.steps if p == 0 else args.dagger_steps
        print(f"phase {p}: {data[1].shape[0]} states, {steps} steps", flush=True)
        net, opt_state = train(
            ctrl, step, net, opt_state, norms, data, steps, args.batch, args.seed * 1000 + p
        )
        meta = {"spec": dataclasses.asdict(spec), "args": vars(args)}
        save(out, p, net, opt_state, norms, data, meta)
    wall = time.perf_counter() - t_start
    print(f"training wall {wall:.0f} s (this invocation)", flush=True)
    export(out, cfg, ctrl, args)
    print("| controller | D (SD) | VC | IC | OC | PC | components | one piece | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    evaluate(
        cfg,
        ctrl,
        {"net": net, **norms},
        args.eval_runs,
        args.eval_seed,
        args.baseline,
        args.model_only,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
