"""PPO on basic flocking from the reward alone: one parameter-shared policy for every agent.

A single-file example in the spirit of PureJaxRL: the whole update (a rollout of
``--steps`` control steps over ``--flocks`` flocks, GAE, ``--epochs`` x ``--minibatches``
clipped-PPO passes) is one jitted function built from ``jax.lax.scan`` and ``jax.vmap``
over the functional environment :func:`neuroflock.envs.make_env`; the policy is a flax
``nnx`` module trained with optax. Every agent runs the same Gaussian policy on its own
observation (the DNC's relative features: itself and its 5 nearest neighbours) and is
trained on its own reward (the negated DMPC stage cost of the paper's basic scenario, with
the collision penalty: docs/guide/environments.md). No MPC, no demonstrations.

Training draws its initial states from seed ``1000 + --seed``; the evaluation runs the
trained policy as a controller through :func:`neuroflock.simulate` on the project's
held-out runs (seed 0, runs ``0 .. --eval-runs - 1``, 30 agents, 100 time units), so its
D, VC and IC are the figures ``neuroflock evaluate basic --runs N --seed 0`` prints for
CMPC and the shipped controllers.

Usage::

    python examples/ppo_flock.py --minutes 10 --out runs/ppo
    python examples/ppo_flock.py --updates 2 --flocks 2 --agents 6 --steps 8 --out /tmp/ppo

Writes ``OUT/policy.npz`` (the parameters and the observation normaliser),
``OUT/policy.json`` (what rebuilds it: :func:`load_policy`) and ``OUT/metrics.json``
(per-update training curves, the training wall time, the held-out D, VC, IC).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from neuroflock import RunConfig, simulate
from neuroflock.controllers import register_controller
from neuroflock.core.config import ScenarioConfig
from neuroflock.envs import make_env
from neuroflock.learning.features import encode

TRAIN_SEED_OFFSET = 1000
"""Training seeds start here, far from the evaluation seed 0 (disjoint initial states)."""


class ActorCritic(nnx.Module):
    """Shared Gaussian policy and value function of one agent's observation.

    ``__call__(obs (..., F))`` returns the action mean ``(..., d)`` (in units of amax),
    the log standard deviations ``(d,)`` and the value ``(...)``.
    """

    def __init__(self, obs_size: int, act_size: int, hidden: int, rngs: nnx.Rngs) -> None:
        ortho = nnx.initializers.orthogonal

        def lin(i: int, o: int, scale: float = np.sqrt(2.0)) -> nnx.Linear:
            return nnx.Linear(i, o, kernel_init=ortho(scale), rngs=rngs)

        self.pi = nnx.List([lin(obs_size, hidden), lin(hidden, hidden)])
        self.mu = lin(hidden, act_size, 0.01)
        self.vf = nnx.List([lin(obs_size, hidden), lin(hidden, hidden)])
        self.v = lin(hidden, 1, 1.0)
        self.log_std = nnx.Param(jnp.full((act_size,), -0.5, jnp.float32))  # not weak: no recompile

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        h = obs
        for layer in self.pi:
            h = jnp.tanh(layer(h))
        g = obs
        for layer in self.vf:
            g = jnp.tanh(layer(g))
        return self.mu(h), self.log_std[...], self.v(g)[..., 0]


def log_prob(a: jax.Array, mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """Diagonal Gaussian log density of ``a`` (summed over the last axis)."""
    z = (a - mu) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


@dataclass(frozen=True)
class Settings:
    """The example's hyperparameters (the command line's flags)."""

    agents: int = 30
    flocks: int = 16
    steps: int = 64
    epochs: int = 4
    minibatches: int = 8
    lr: float = 3e-4
    hidden: int = 64
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    reward_scale: float = 0.01
    pool: int = 256
    seed: int = 0


def train_env(s: Settings) -> Any:
    """The training environment: basic flocking, initial states of the training seed."""
    return make_env("basic", agents=s.agents, seed=TRAIN_SEED_OFFSET + s.seed, pool=s.pool)


def make_update(s: Settings, env: Any, graphdef: Any, tx: optax.GradientTransformation):
    """One jitted PPO update ``update(runner) -> (runner, metrics)``.

    ``runner``: ``(params, opt_state, norm, env_states, obs (E, n, F), key)``; ``norm``:
    the observation normaliser ``(mean (F,), std (F,))``, fixed at the start.
    """
    vstep, vreset = jax.vmap(env.step), jax.vmap(env.reset)

    def apply(params: Any, norm: tuple, obs: jax.Array) -> tuple:
        return nnx.merge(graphdef, params)((obs - norm[0]) / norm[1])

    def env_step(carry: tuple, key: jax.Array) -> tuple:
        params, norm, states, obs = carry
        ka, kr = jax.random.split(key)
        mu, log_std, value = apply(params, norm, obs)
        act = mu + jnp.exp(log_std) * jax.random.normal(ka, mu.shape)
        keys = jax.random.split(kr, s.flocks)
        nobs, nstates, reward, term, trunc, info = vstep(keys, states, env.amax * act)
        # The value of where the step led, before any reset: a truncated run is
        # bootstrapped from it, a terminated one (non-finite state) is not.
        _, _, next_value = apply(params, norm, nobs)
        done = term | trunc
        robs, rstates = vreset(keys)
        pick = lambda r, x: jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)), r, x)  # noqa: E731
        states = jax.tree.map(pick, rstates, nstates)
        obs2 = pick(robs, nobs)
        tr = {
            "obs": obs,
            "act": act,
            "logp": log_prob(act, mu, log_std),
            "value": value,
            "next_value": next_value,
            "reward": reward * s.reward_scale,
            "term": jnp.broadcast_to(term[:, None], reward.shape),
            "done": jnp.broadcast_to(done[:, None], reward.shape),
            "raw_reward": reward,
            "diameter": info["diameter"],
            "collisions": info["collisions"],
        }
        return (params, norm, states, obs2), tr

    def gae(tr: dict) -> tuple[jax.Array, jax.Array]:
        nonterm = 1.0 - tr["term"].astype(jnp.float32)
        delta = tr["reward"] + s.gamma * tr["next_value"] * nonterm - tr["value"]

        def back(adv: jax.Array, x: tuple) -> tuple:
            d, done = x
            adv = d + s.gamma * s.lam * (1.0 - done.astype(jnp.float32)) * adv
            return adv, adv

        _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, tr["done"]), reverse=True)
        return adv, adv + tr["value"]

    def loss_fn(params: Any, norm: tuple, mb: dict) -> tuple:
        mu, log_std, value = apply(params, norm, mb["obs"])
        logp = log_prob(mb["act"], mu, log_std)
        ratio = jnp.exp(logp - mb["logp"])
        adv = (mb["adv"] - mb["adv"].mean()) / (mb["adv"].std() + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - s.clip, 1 + s.clip) * adv))
        v_clip = mb["value"] + jnp.clip(value - mb["value"], -s.clip, s.clip)
        vf = 0.5 * jnp.mean(jnp.maximum((value - mb["ret"]) ** 2, (v_clip - mb["ret"]) ** 2))
        entropy = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        total = pg + s.vf_coef * vf - s.ent_coef * entropy
        return total, (pg, vf, jnp.mean(jnp.abs(ratio - 1.0)))

    @jax.jit
    def update(runner: tuple) -> tuple:
        params, opt_state, norm, states, obs, key = runner
        key, kroll, kperm = jax.random.split(key, 3)
        (_, _, states, obs), tr = jax.lax.scan(
            env_step, (params, norm, states, obs), jax.random.split(kroll, s.steps)
        )
        adv, ret = gae(tr)
        # Every agent-step is one sample of the shared policy: (T, E, n) -> (T*E*n,).
        batch = {k: tr[k] for k in ("obs", "act", "logp", "value")}
        batch = {**batch, "adv": adv, "ret": ret}
        batch = jax.tree.map(lambda x: x.reshape((-1, *x.shape[3:])), batch)
        size = batch["adv"].shape[0]
        per = size // s.minibatches

        def epoch(carry: tuple, k: jax.Array) -> tuple:
            perm = jax.random.permutation(k, size)[: per * s.minibatches]
            mbs = jax.tree.map(lambda x: x[perm].reshape((s.minibatches, per, *x.shape[1:])), batch)

            def minibatch(c: tuple, mb: dict) -> tuple:
                p, o = c
                (_, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(p, norm, mb)
                upd, o = tx.update(g, o, p)
                return (optax.apply_updates(p, upd), o), aux

            return jax.lax.scan(minibatch, carry, mbs)

        (params, opt_state), aux = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(kperm, s.epochs)
        )
        metrics = {
            "reward": jnp.mean(tr["raw_reward"]),
            "diameter": jnp.mean(tr["diameter"]),
            "collisions": jnp.mean(tr["collisions"]),
            "policy_loss": jnp.mean(aux[0]),
            "value_loss": jnp.mean(aux[1]),
            "ratio_dev": jnp.mean(aux[2]),
            "std": jnp.mean(jnp.exp(params["log_std"][...])),
        }
        return (params, opt_state, norm, states, obs, key), metrics

    return update


def observation_normaliser(env: Any, s: Settings, key: jax.Array) -> tuple:
    """Per-feature mean and std ``(F,)`` of the observations under random actions
    (fixed for the whole run, so the policy file says exactly what the policy sees)."""
    vstep = jax.vmap(env.step)

    @jax.jit
    def roll(key: jax.Array) -> jax.Array:
        obs, states = jax.vmap(env.reset)(jax.random.split(key, s.flocks))

        def body(c: tuple, k: jax.Array) -> tuple:
            states, obs = c
            a = jax.random.uniform(k, (*obs.shape[:2], env.dim), minval=-1, maxval=1)
            obs2, states, *_ = vstep(jax.random.split(k, s.flocks), states, env.amax * a)
            return (states, obs2), obs

        _, seen = jax.lax.scan(body, (states, obs), jax.random.split(key, 32))
        return seen.reshape(-1, seen.shape[-1])

    seen = roll(key)
    return jnp.mean(seen, axis=0), jnp.maximum(jnp.std(seen, axis=0), 1e-3)


def train(s: Settings, minutes: float | None, updates: int | None, log: bool = True) -> tuple:
    """Train until ``updates`` updates or ``minutes`` of wall time (compile included).

    Returns ``(model, norm, history, seconds, compile_seconds)``.
    """
    env = train_env(s)
    key = jax.random.PRNGKey(s.seed)
    key, kmodel, knorm, kreset = jax.random.split(key, 4)
    model = ActorCritic(env.obs_size, env.dim, s.hidden, nnx.Rngs(kmodel))
    graphdef, params = nnx.split(model)
    tx = optax.chain(optax.clip_by_global_norm(s.max_grad_norm), optax.adam(s.lr, eps=1e-5))
    norm = observation_normaliser(env, s, knorm)
    obs, states = jax.vmap(env.reset)(jax.random.split(kreset, s.flocks))
    runner = (params, tx.init(params), norm, states, obs, key)
    update = make_update(s, env, graphdef, tx)
    t0 = time.perf_counter()
    runner, m = update(runner)  # the first call compiles
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    history = [{k: float(v) for k, v in m.items()}]
    while (updates is None or len(history) < updates) and (
        minutes is None or time.perf_counter() - t0 < 60.0 * minutes
    ):
        runner, m = update(runner)
        history.append({k: float(v) for k, v in m.items()})
        if log and (len(history) % 20 == 0):
            h = history[-1]
            print(
                f"update {len(history):5d}  {time.perf_counter() - t0:7.1f} s  reward "
                f"{h['reward']:9.2f}  diameter {h['diameter']:6.2f}  collisions "
                f"{h['collisions']:5.2f}  std {h['std']:.3f}",
                flush=True,
            )
    seconds = time.perf_counter() - t0
    return nnx.merge(graphdef, runner[0]), runner[2], history, seconds, compile_s


@dataclass(frozen=True)
class PolicyController:
    """The trained policy as a neuroflock controller (its mean action, no sampling).

    ``params``: ``(graph state, (mean, std))``; observations as the environment makes
    them (:func:`neuroflock.learning.features.encode`, relative, N nearest).
    """

    graphdef: Any
    scenario: Any
    neighbors: int
    amax: float
    name: str = "ppo"

    def init(self, params: Any, state: Any) -> tuple:
        return ()

    def step(self, params: Any, state: Any, carry: tuple) -> tuple:
        weights, (mean, std) = params
        obs = encode(state, self.scenario, "relative", self.neighbors)
        mu, _, _ = nnx.merge(self.graphdef, weights)((obs - mean) / std)
        return self.amax * mu, carry


_POLICY: dict[str, Any] = {}


@register_controller("ppo")
def _make_ppo(cfg: RunConfig, scenario: Any) -> tuple:
    """The policy most recently put in ``_POLICY`` (by :func:`evaluate`)."""
    graphdef, params = nnx.split(_POLICY["model"])
    neighbors = min(5, cfg.scenario.agents - 1)
    ctrl = PolicyController(graphdef, scenario, neighbors, float(cfg.plant.amax))
    return ctrl, (params, _POLICY["norm"])


def evaluate(model: ActorCritic, norm: tuple, runs: int, time_: float, agents: int) -> dict:
    """D, VC, IC of the policy on the held-out runs (seed 0, runs 0 .. runs-1)."""
    _POLICY.update(model=model, norm=norm)
    cfg = RunConfig(
        controller="ppo", runs=runs, seed=0, time=time_, scenario=ScenarioConfig(agents=agents)
    )
    summary = simulate(cfg).summary()
    keep = ("final_diameter_mean", "final_diameter_sd", "final_vc_mean", "final_vc_sd")
    keep += ("ic_count", "ic_rate", "components_final_mean", "min_distance")
    return {"runs": runs, "seed": 0, "agents": agents, "time": time_} | {
        k: summary[k] for k in keep
    }


def save_policy(out: Path, model: ActorCritic, norm: tuple, s: Settings) -> None:
    """``policy.npz`` (parameters by path, ``norm.mean``, ``norm.std``) + ``policy.json``."""
    flat = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(nnx.state(model)))[0]
    arrays = {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v) for path, v in flat}
    arrays |= {"norm.mean": np.asarray(norm[0]), "norm.std": np.asarray(norm[1])}
    np.savez(out / "policy.npz", **arrays)
    obs_size = int(norm[0].shape[0])
    info = {"obs_size": obs_size, "act_size": 2, "settings": dataclasses.asdict(s)}
    (out / "policy.json").write_text(json.dumps(info, indent=2) + "\n")


def load_policy(folder: str | Path) -> tuple[ActorCritic, tuple]:
    """``(model, norm)`` from a folder written by :func:`save_policy`."""
    folder = Path(folder)
    info = json.loads((folder / "policy.json").read_text())
    s = Settings(**info["settings"])
    model = ActorCritic(info["obs_size"], info["act_size"], s.hidden, nnx.Rngs(0))
    data = np.load(folder / "policy.npz")
    state = nnx.state(model)
    pure = nnx.to_pure_dict(state)
    flat, tree = jax.tree_util.tree_flatten_with_path(pure)
    leaves = [
        jnp.asarray(data["/".join(str(getattr(k, "key", k)) for k in path)]) for path, _ in flat
    ]
    nnx.replace_by_pure_dict(state, jax.tree_util.tree_unflatten(tree, leaves))
    nnx.update(model, state)
    return model, (jnp.asarray(data["norm.mean"]), jnp.asarray(data["norm.std"]))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for policy.npz/json, metrics.json")
    ap.add_argument("--seed", type=int, default=0, help="training seed (initial states: 1000+)")
    ap.add_argument("--minutes", type=float, default=None, help="wall-time budget (default 10)")
    ap.add_argument("--updates", type=int, default=None, help="stop after this many updates")
    ap.add_argument("--eval-runs", type=int, default=10, help="held-out runs (seed 0); 0: none")
    ap.add_argument("--eval-time", type=float, default=100.0, help="held-out run length")
    for f in dataclasses.fields(Settings):
        if f.name != "seed":
            flag = "--" + f.name.replace("_", "-")
            ap.add_argument(flag, type=type(f.default), default=f.default)
    args = ap.parse_args(argv)
    if args.minutes is None and args.updates is None:
        args.minutes = 10.0
    s = Settings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Settings)})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model, norm, history, seconds, compile_s = train(s, args.minutes, args.updates)
    save_policy(out, model, norm, s)
    samples = s.steps * s.flocks * s.agents
    result: dict[str, Any] = {
        "settings": dataclasses.asdict(s),
        "updates": len(history),
        "agent_steps": len(history) * samples,
        "train_seconds": seconds,
        "compile_seconds": compile_s,
        "history": history,
    }
    print(
        f"trained {len(history)} updates ({result['agent_steps']:.3g} agent-steps) in "
        f"{seconds:.0f} s (compile {compile_s:.0f} s)"
    )
    if args.eval_runs:
        ev = evaluate(model, norm, args.eval_runs, args.eval_time, 30)
        result["held_out"] = ev
        print(
            f"held out ({ev['runs']} runs, seed 0): D {ev['final_diameter_mean']:.2f}  "
            f"VC {ev['final_vc_mean']:.4f}  IC {100 * ev['ic_rate']:.2f}%"
        )
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
