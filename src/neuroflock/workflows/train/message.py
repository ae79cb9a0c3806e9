"""Training of the message-passing model (arch ``message``) by state, from a recipe.

The set model's data keep one feature vector per agent; a message model needs every
agent of a state at once (the messages pass between them). So the data are whole flock
states: CMPC flies ``data.runs`` flocks of ``data.seed`` (runs ``0 ..``, the world of
``data.config`` with ``data.set``) and every visited state is kept with CMPC's
accelerations. Each optimiser step samples ``fit.batch // n`` whole states, builds
their tokens and kNN inside the jitted loss and fits all agents' accelerations (mean
squared error in normalised units; an agent within ``hazard.radius`` of the predator
counts ``1 + hazard.weight`` times). Phases:

0. the normalisers are fitted (the set model's: one mean and std per token value, geo
   scaling) and the network trains ``fit.steps`` steps;
1 .. ``dagger.rounds``. the learner flies ``dagger.runs`` new flocks of the same seed
   (the runs after the last), CMPC labels every state it visits, the states join the
   data and the network trains ``dagger.steps`` more steps.

Each finished phase is saved atomically in ``MODEL/checkpoint.npz`` (weights, Adam
state, normalisers, data, the recipe); run again with the same recipe, training
resumes after the last finished phase. The model folder is written at the end, its
``model.json`` holding the recipe whole (``neuroflock train --recipe MODEL`` replays
it). ``neuroflock train --arch message`` calls :func:`train_message`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from neuroflock.controllers import make_controller
from neuroflock.controllers.message import MessageDNC, make_message, message_params, to_model
from neuroflock.core.budget import RUNTIME_BYTES, Estimate
from neuroflock.core.config import RunConfig, override
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.fields import to_dict
from neuroflock.core.io import atomic_path
from neuroflock.core.state import bound_norm
from neuroflock.learning import message
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import Normalizer, TrainedModel, save_model
from neuroflock.learning.tokens import fit_token_normalizer, hazard_tokens
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import make_dynamics, world_step
from neuroflock.workflows.train.recipe import Recipe, data_config, recipe_dict

CHECKPOINT = "checkpoint.npz"
"""The message trainer's checkpoint in the model folder."""
CHECKPOINT_FORMAT = "neuroflock-message-checkpoint-v1"
NORM_SAMPLES = 2000
"""States the normalisers are fitted on at most (a seeded subset)."""
LOG_EVERY = 500
"""Optimiser steps between progress lines."""

RUN_RULE = "initial_state(cfg, run)"
Log = Callable[[str], None] | None


@dataclass(frozen=True)
class Hyper:
    """The optimiser and loss settings (hashable: a static argument of the jitted step).

    ``total``: optimiser steps of the whole training (the cosine schedule's length);
    ``near_weight``, ``near`` [length]: an agent nearer than ``near`` to a predator
    counts ``1 + near_weight`` times in the mean."""

    lr: float
    schedule: str
    total: int
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    near_weight: float = 0.0
    near: float = 12.0

    def optimizer(self) -> optax.GradientTransformation:
        """Adam; cosine: decay to 0 over ``total`` steps."""
        lr = (
            optax.cosine_decay_schedule(self.lr, self.total)
            if self.schedule == "cosine"
            else self.lr
        )
        return optax.adam(lr, self.b1, self.b2, self.eps)


@dataclass(frozen=True)
class Job:
    """A checked message training: the recipe, the world flown, the controller."""

    recipe: Recipe
    cfg: RunConfig
    ctrl: MessageDNC
    hyper: Hyper

    @property
    def agents(self) -> int:
        return int(self.cfg.scenario.agents)

    @property
    def states_per_step(self) -> int:
        """Whole flock states per minibatch: ``fit.batch // n``, at least one."""
        return max(1, self.recipe.fit.batch // self.agents)

    @property
    def window(self) -> int:
        """Consecutive control steps the loss unrolls the carry through: the recipe's
        ``arch.window`` with a carry, 1 (single states, no carry) without."""
        return self.recipe.arch.window if self.ctrl.spec.carry else 1

    @property
    def windows_per_step(self) -> int:
        """Windows per minibatch: ``fit.batch // (n window)``, at least one."""
        return max(1, self.recipe.fit.batch // (self.agents * self.window))


def _check_hazard(r: Recipe, scen: Any) -> None:
    """Hazard weighting here reads the predator's position from the state."""
    if not r.hazard.weight:
        return
    blocks = [e.hazard for e in scen.elements if e.hazard]
    if "pred.p" not in blocks:
        raise ConfigError(f"hazard.weight needs a predator; scenario {scen.name!r} has none")
    if any(b != "pred.p" for b in blocks):
        raise ConfigError(
            f"hazard.weight of a message model weighs agents near the predator only; "
            f"scenario {scen.name!r} has other hazards (obstacles)"
        )


def message_job(r: Recipe, generate: dict[str, Any] | None = None) -> Job:
    """The job of a recipe of arch ``message`` (checked by ``check_recipe``); the world
    is the recipe's data config (:func:`~.recipe.data_config`, ``generate``: a model's
    recorded run config when the recipe names none). ConfigError, one line."""
    cfg = override(data_config(r, generate), {"record.final_only": True})
    scen = scenario_of(cfg)
    _check_hazard(r, scen)
    a = r.arch
    try:
        spec = message.MessageSpec(
            feature_size(scen, a.tokens, "tokens"),
            scen.dim,
            a.tokens,
            hidden=a.hidden or 64,
            layers=a.layers or 2,
            rounds=a.rounds,
            width=a.width,
            carry=a.carry,
            hazard_tokens=hazard_tokens(scen),
            phi_inputs=a.phi_inputs,
        )
    except ValueError as exc:
        raise ConfigError(f"arch: {exc}") from None
    if a.carry and a.window > cfg.control_steps:
        raise ConfigError(
            f"arch.window {a.window} is longer than a flight ({cfg.control_steps} control steps)"
        )
    f, h = r.fit, r.hazard
    total = f.steps + r.dagger.rounds * r.dagger.steps
    hyper = Hyper(f.lr, f.lr_schedule, total, f.b1, f.b2, f.eps, h.weight, h.radius)
    return Job(r, cfg, make_message(spec, scen, a.radius, cfg.plant.amax), hyper)


def _state_bytes(job: Job) -> int:
    """Bytes of one flock state and its labels."""
    one = initial_state(job.cfg, runs=1)
    return sum(int(np.asarray(x).nbytes) for x in jax.tree.leaves(one)) + job.agents * 4 * 3


def message_estimate(job: Job) -> Estimate:
    """Memory and disk: every state flown is kept (and written to the checkpoint)."""
    r = job.recipe
    runs = r.data.runs + r.dagger.rounds * r.dagger.runs
    data = runs * job.cfg.control_steps * _state_bytes(job)
    return Estimate(
        memory=RUNTIME_BYTES + 3 * data,
        disk=16 * 2**20 + 2 * data,
        seconds=0.0,
        step_seconds=0.0,
        what=f"message: {runs} runs x {job.cfg.control_steps} control steps x {job.agents} agents",
    )


@partial(jax.jit, static_argnames=("learner", "teacher", "dyn", "steps"))
def rollout(learner, teacher, dyn, steps, l_params, t_params, state):
    """Fly ``learner``; ``teacher`` labels every state. Returns the states (a FlockState
    of leaves ``(steps, B, ...)``), labels ``(steps, B, n, d)`` and the learner's
    bounded actions ``(steps, B, n, d)``."""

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


def fly(cfg: RunConfig, learner: Any, l_params: Any, runs: int, first: int, log: Log = None):
    """States and CMPC labels ``(S, n, d)`` of ``runs`` flocks (runs ``first ..`` of
    ``cfg.seed``), flown by ``learner`` (None: CMPC itself), labelled by CMPC of
    ``cfg``."""
    scen = scenario_of(cfg)
    teacher, t_params = make_controller(dataclasses.replace(cfg, controller="cmpc"), scen)
    if learner is None:
        learner, l_params = teacher, t_params
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, cfg.scenario.predator_factor)
    state = initial_state(cfg, runs=runs, first_run=first)
    states, labels, acts = rollout(
        learner, teacher, dyn, cfg.control_steps, l_params, t_params, state
    )
    labels = np.asarray(labels, np.float32)
    err = float(np.mean(np.sum((np.asarray(acts) - labels) ** 2, axis=-1)) / labels.shape[-1])
    if log:
        log(f"  flew {runs} flocks from run {first}: on-policy MSE {err:.5f}")
    return flatten_states(states), labels.reshape(-1, *labels.shape[2:])


def take(states: Any, pick: np.ndarray) -> Any:
    """The states ``pick`` of a flattened batch, as device arrays."""
    return jax.tree.map(lambda a: jnp.asarray(a[pick]), states)


def fit_norms(ctrl: MessageDNC, states: Any, labels: np.ndarray, floor: float) -> dict[str, Any]:
    """The set model's input normaliser (geo scaling) and the labels', on a seeded
    sample of at most :data:`NORM_SAMPLES` states: ``x_mean, x_std, y_mean, y_std``."""
    count = labels.shape[0]
    pick = np.random.default_rng(0).choice(count, min(NORM_SAMPLES, count), False)
    feats = np.asarray(jax.jit(ctrl.graph)(take(states, pick))[0])
    s = ctrl.spec
    x = fit_token_normalizer(
        feats, s.tokens, s.outputs, floor, s.phi_inputs == "geo", s.hazard_tokens
    )
    y = Normalizer.fit(labels, floor)
    norms = message_params({}, (x.mean, x.std), (y.mean, y.std))
    del norms["net"]
    return norms


def near_weights(hyper: Hyper, states: Any) -> Any:
    """Each agent's loss weight ``(B, n)``: ``1 + near_weight`` nearer than ``near`` to
    a predator, else 1; None when nothing is weighted (no weight, no predator)."""
    if hyper.near_weight <= 0 or states.pred_pos.shape[-2] == 0:
        return None
    gap = states.pos[:, :, None, :] - states.pred_pos[:, None, :, :]
    close = jnp.any(jnp.sum(gap * gap, axis=-1) < hyper.near**2, axis=-1)
    return 1.0 + hyper.near_weight * close


@partial(jax.jit, static_argnames=("ctrl", "hyper"))
def train_step(ctrl: MessageDNC, hyper: Hyper, net, opt_state, norms, states, labels):
    """One Adam step on whole flock states ``states`` (B of them) and their labels
    ``(B, n, d)``: ``(net, opt_state, loss)``."""

    def loss_fn(net):
        feats, idx = ctrl.graph(states)
        x = (feats - norms["x_mean"]) / norms["x_std"]
        # The carry is not unrolled: zero in the loss (a state's first control step).
        zero = jnp.zeros((*x.shape[:2], ctrl.spec.width), x.dtype) if ctrl.spec.carry else None
        y, _ = message.apply(ctrl.spec, net, x, idx, zero)
        target = (labels - norms["y_mean"]) / norms["y_std"]
        err = jnp.mean((y - target) ** 2, axis=-1)  # (B, n)
        w = near_weights(hyper, states)
        return jnp.mean(err) if w is None else jnp.sum(w * err) / jnp.sum(w)

    loss, grad = jax.value_and_grad(loss_fn)(net)
    upd, opt_state = hyper.optimizer().update(grad, opt_state, net)
    return optax.apply_updates(net, upd), opt_state, loss


@partial(jax.jit, static_argnames=("ctrl", "hyper"))
def train_window_step(ctrl: MessageDNC, hyper: Hyper, net, opt_state, norms, states, labels):
    """One Adam step on windows of consecutive flock states: ``states`` leaves
    ``(W, B, ...)`` (W control steps of B flights), labels ``(W, B, n, d)``. The
    carry starts at zero at each window's first state and is carried through the
    window, so the loss's gradient reaches back through it (truncated
    backpropagation through time). Returns ``(net, opt_state, loss)``."""

    def point(net, carry, st, lab):
        feats, idx = ctrl.graph(st)
        y, new = message.apply(
            ctrl.spec, net, (feats - norms["x_mean"]) / norms["x_std"], idx, carry
        )
        err = jnp.mean((y - (lab - norms["y_mean"]) / norms["y_std"]) ** 2, axis=-1)  # (B, n)
        w = near_weights(hyper, st)
        w = jnp.ones_like(err) if w is None else w
        return new, (jnp.sum(w * err), jnp.sum(w))

    def loss_fn(net):
        zero = jnp.zeros((*labels.shape[1:3], ctrl.spec.width), labels.dtype)
        body = lambda c, xs: point(net, c, *xs)  # noqa: E731
        _, (num, den) = jax.lax.scan(body, zero, (states, labels))
        return jnp.sum(num) / jnp.sum(den)

    loss, grad = jax.value_and_grad(loss_fn)(net)
    upd, opt_state = hyper.optimizer().update(grad, opt_state, net)
    return optax.apply_updates(net, upd), opt_state, loss


def window_starts(job: Job, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Where windows of ``job.window`` consecutive control steps start in the data
    (``count`` states, flattened as :func:`flatten_states` lays out each phase's
    flights: step-major, so a flight's next state is ``B`` rows on, B the flights of
    its phase): the first row of every window and its stride ``B``, both ``(S,)``."""
    r, steps, w = job.recipe, job.cfg.control_steps, job.window
    rounds = (count // steps - r.data.runs) // max(1, r.dagger.runs)
    sizes = [r.data.runs] + [r.dagger.runs] * rounds
    if sum(sizes) * steps != count:
        raise FileFormatError(f"{count} states are not whole flights of {steps} control steps")
    starts, strides, first = [], [], 0
    for b in sizes:
        rows = first + np.arange((steps - w + 1) * b)
        starts.append(rows)
        strides.append(np.full(rows.shape, b))
        first += b * steps
    return np.concatenate(starts), np.concatenate(strides)


def train_steps(job: Job, net, opt_state, norms, data, steps: int, seed: int, log: Log):
    """``steps`` optimiser steps on minibatches of whole states (windows of them, for
    a carry trained through time) drawn with ``seed``; returns ``(net, opt_state,
    mean loss of the last steps)``."""
    states, labels = data
    rng = np.random.default_rng(seed)
    losses: list[float] = []
    if job.window > 1:
        starts, strides = window_starts(job, labels.shape[0])
        ahead = np.arange(job.window)[:, None]
    for i in range(steps):
        if job.window > 1:
            at = rng.integers(0, starts.shape[0], job.windows_per_step)
            pick = starts[at][None, :] + ahead * strides[at][None, :]  # (W, B)
            step = train_window_step
        else:
            pick = rng.integers(0, labels.shape[0], job.states_per_step)
            step = train_step
        net, opt_state, loss = step(
            job.ctrl,
            job.hyper,
            net,
            opt_state,
            norms,
            take(states, pick),
            jnp.asarray(labels[pick]),
        )
        losses.append(float(loss))
        if log and ((i + 1) % LOG_EVERY == 0 or i + 1 == steps):
            log(f"  step {i + 1}/{steps}: loss {np.mean(losses[-LOG_EVERY:]):.4f}")
    return net, opt_state, float(np.mean(losses[-LOG_EVERY:]))


@dataclass
class Progress:
    """What a checkpoint holds: the last finished phase (-1: none), the network, Adam's
    state, the normalisers, the data and each phase's final loss and wall seconds."""

    phase: int
    net: Any
    opt_state: Any
    norms: dict[str, Any] | None
    data: tuple[Any, np.ndarray] | None
    losses: list[float]
    seconds: float = 0.0


def _identity(job: Job) -> str:
    return json.dumps(recipe_dict(job.recipe), sort_keys=True)


def save_progress(path: Path, job: Job, p: Progress) -> None:
    """Everything to resume after ``p.phase``, written to a temporary file and renamed."""
    tree = {"net": p.net, "opt": p.opt_state, "norm": p.norms, "state": p.data[0]}
    arrays = {
        f"{tag}{i}": np.asarray(a)
        for tag, sub in tree.items()
        for i, a in enumerate(jax.tree.leaves(sub))
    }
    meta = {
        "format": CHECKPOINT_FORMAT,
        "recipe": _identity(job),
        "spec": dataclasses.asdict(job.ctrl.spec),
        "losses": p.losses,
        "seconds": p.seconds,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, labels=p.data[1], phase=p.phase, meta=json.dumps(meta), **arrays)


def load_progress(path: Path, job: Job, fresh: Progress) -> Progress | None:
    """The checkpoint's progress; None when it is of another recipe. FileFormatError
    when it cannot be read."""
    try:
        z = np.load(path, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}")
        if meta["recipe"] != _identity(job):
            return None
        like = {
            "net": fresh.net,
            "opt": fresh.opt_state,
            "norm": fit_like_norms(job),
            "state": initial_state(job.cfg, runs=1),
        }
        got = {}
        for tag, sub in like.items():
            leaves, tdef = jax.tree.flatten(sub)
            loaded = [z[f"{tag}{i}"] for i in range(len(leaves))]
            if tag != "state":
                loaded = [jnp.asarray(a) for a in loaded]
            got[tag] = jax.tree.unflatten(tdef, loaded)
        data = (got["state"], np.asarray(z["labels"]))
        phase = int(z["phase"])
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"cannot resume from {str(path)!r}: {exc}") from None
    losses = list(meta["losses"])
    return Progress(phase, got["net"], got["opt"], got["norm"], data, losses, meta["seconds"])


def fit_like_norms(job: Job) -> dict[str, Any]:
    """The normalisers' tree (keys and order) :func:`fit_norms` returns."""
    norms = message_params({}, (0.0, 1.0), (0.0, 1.0))
    del norms["net"]
    return norms


def _phase(job: Job, p: int, prog: Progress, log: Log) -> Progress:
    """Phase ``p``: fly (CMPC in phase 0, the learner after), label, aggregate, train."""
    r, t0 = job.recipe, time.perf_counter()
    if p == 0:
        data = fly(job.cfg, None, None, r.data.runs, 0, log)
        norms = fit_norms(job.ctrl, *data, r.fit.std_floor)
    else:
        norms = prog.norms
        first = r.data.runs + (p - 1) * r.dagger.runs
        params = {"net": prog.net, **norms}
        new = fly(job.cfg, job.ctrl, params, r.dagger.runs, first, log)
        old = prog.data
        data = (
            jax.tree.map(lambda a, b: np.concatenate([a, b]), old[0], new[0]),
            np.concatenate([old[1], new[1]]),
        )
    steps = r.fit.steps if p == 0 else r.dagger.steps
    if log:
        log(f"phase {p}: {data[1].shape[0]} states, {steps} steps")
    net, opt_state, loss = train_steps(
        job, prog.net, prog.opt_state, norms, data, steps, r.fit.seed * 1000 + p, log
    )
    seconds = prog.seconds + time.perf_counter() - t0
    return Progress(p, net, opt_state, norms, data, [*prog.losses, loss], seconds)


def export(job: Job, out: Path, prog: Progress) -> TrainedModel:
    """Write the model folder ``out`` from the finished progress; returns the model."""
    r, cfg = job.recipe, job.cfg
    runs = prog.data[1].shape[0] // cfg.control_steps
    ckpt = out / CHECKPOINT
    meta = {
        "data": {
            "seeds": {
                "seed": cfg.seed,
                "runs": list(range(runs)),
                "rule": "initial_state(cfg, run)",
            },
            "runs": runs,
            "control_steps": cfg.control_steps,
            "agents": job.agents,
            "dagger_rounds": prog.phase,
            "generate": to_dict(cfg),
        },
        "recipe": recipe_dict(r),
        "training": {
            "parameters": message.param_count(job.ctrl.spec),
            "phases_done": prog.phase + 1,
            "states_per_step": job.states_per_step,
        },
        "metrics": {"phase_losses": prog.losses, "wall_seconds": prog.seconds},
        "provenance": {
            "trainer": "neuroflock.workflows.train.message",
            "checkpoint_sha256": hashlib.sha256(ckpt.read_bytes()).hexdigest(),
        },
    }
    model = to_model(job.ctrl, {"net": prog.net, **prog.norms}, cfg.plant, meta)
    save_model(out, model)
    return model


def train_message(
    job: Job,
    out: str | Path,
    *,
    log: Log = None,
    fresh: bool = False,
    resume: bool = False,
    stop_after: int | None = None,
) -> TrainedModel | None:
    """Train ``job`` into the model folder ``out``, resuming after the last phase its
    checkpoint finished (``fresh``: discard a checkpoint; ``resume``: require one; a
    checkpoint of another recipe is an error unless ``fresh``). ``stop_after``: stop
    after that phase, without writing the model (None returned). Returns the model."""
    out = Path(out)
    path = out / CHECKPOINT
    net = message.init_params(job.ctrl.spec, job.recipe.fit.seed)
    prog = Progress(-1, net, job.hyper.optimizer().init(net), None, None, [])
    if resume and not path.is_file():
        raise ConfigError(f"--resume: {str(out)!r} has no message checkpoint ({CHECKPOINT})")
    if path.is_file() and not fresh:
        got = load_progress(path, job, prog)
        if got is None:
            raise ConfigError(
                f"{str(path)!r} is a checkpoint of another recipe: --fresh discards it"
            )
        prog = got
        if log:
            log(f"resumed after phase {prog.phase}")
    for p in range(prog.phase + 1, job.recipe.dagger.rounds + 1):
        prog = _phase(job, p, prog, log)
        save_progress(path, job, prog)
        if stop_after is not None and p >= stop_after:
            return None
    return export(job, out, prog)
