"""Agent-steps per second of the environments, beside VMAS's flocking scenario.

Usage: python benchmarks/envs.py [--flocks 1000] [--agents 30] [--steps 50] [--repeats 3]
       [--scenario basic] [--no-vmas]

Runs itself twice, pinned to one thread and on all cores (XLA_FLAGS and torch's thread
count set before either starts), and prints, for each:

- ``jax``: the batched functional API, ``jit(vmap(env.step))`` over ``--flocks`` flocks
  inside one ``lax.scan`` of ``--steps`` control steps, random accelerations drawn inside
  the loop; observations (the DNC's features), rewards and the info metrics are computed
  and kept (summed into the carry, so XLA cannot drop them);
- ``pettingzoo``: the ``ParallelEnv`` wrapper, one flock of ``--agents`` stepped from
  Python with dicts of NumPy actions (the ``envs`` extra);
- ``vmas``: VMAS's ``flocking`` scenario at the same flocks x agents, random continuous
  actions (``vmas`` and torch: a benchmark-only dependency; skipped when missing);

and the ratio jax / vmas. Compile time and the first step are excluded (a warm-up).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp

from neuroflock.envs import make_env

MARK = "NEUROFLOCK_ENVS_BENCH"


def jax_rate(scenario: str, flocks: int, agents: int, steps: int, repeats: int) -> float:
    """Median agent-steps/s of the batched functional API."""
    env = make_env(scenario, agents=agents, pool=min(flocks, 1000), time=1e4)
    vstep = jax.vmap(env.step)

    @partial(jax.jit, static_argnums=2)
    def run(key, states, k):
        def body(carry, key):
            states, acc = carry
            ka, ks = jax.random.split(key)
            act = jax.random.uniform(ka, (flocks, agents, env.dim), minval=-1.0, maxval=1.0)
            keys = jax.random.split(ks, flocks)
            obs, states, r, term, trunc, info = vstep(keys, states, env.amax * act)
            kept = jnp.sum(obs) + jnp.sum(r) + jnp.sum(info["diameter"]) + jnp.sum(term | trunc)
            return (states, acc + kept), None

        (states, acc), _ = jax.lax.scan(body, (states, 0.0), jax.random.split(key, k))
        return states, acc

    key = jax.random.PRNGKey(0)
    _, states = jax.jit(jax.vmap(env.reset))(jax.random.split(key, flocks))
    jax.block_until_ready(run(key, states, steps))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(key, states, steps))
        times.append(time.perf_counter() - t0)
    return flocks * agents * steps / statistics.median(times)


def pettingzoo_rate(scenario: str, agents: int, steps: int, repeats: int) -> float | None:
    """Median agent-steps/s of the ParallelEnv wrapper (one flock)."""
    try:
        from neuroflock.envs.parallel import FlockParallelEnv
    except ImportError:
        return None
    import numpy as np

    env = FlockParallelEnv(scenario, agents=agents, time=1e4)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    act = {a: env.action_space(a).sample() for a in env.agents}
    env.step(act)  # compile
    times = []
    for _ in range(repeats):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for _ in range(steps):
            act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            env.step(act)
        times.append(time.perf_counter() - t0)
    return agents * steps / statistics.median(times)


def vmas_rate(flocks: int, agents: int, steps: int, repeats: int) -> float | None:
    """Median agent-steps/s of VMAS's flocking scenario with random actions."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    env = vmas.make_env(
        "flocking", num_envs=flocks, device="cpu", continuous_actions=True, n_agents=agents
    )
    env.reset(seed=0)

    def one() -> None:
        env.step([env.get_random_action(a) for a in env.agents])

    with torch.no_grad():
        one()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(steps):
                one()
            times.append(time.perf_counter() - t0)
    return flocks * agents * steps / statistics.median(times)


def child(args: argparse.Namespace) -> None:
    """Measure in this (pinned or unpinned) process; print one JSON line."""
    if args.threads == 1:
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:
            pass
    out = {
        "threads": args.threads or os.cpu_count(),
        "jax": jax_rate(args.scenario, args.flocks, args.agents, args.steps, args.repeats),
        "pettingzoo": pettingzoo_rate(args.scenario, args.agents, 4 * args.steps, args.repeats),
        "vmas": None
        if args.no_vmas
        else vmas_rate(args.flocks, args.agents, max(5, args.steps // 5), args.repeats),
    }
    print(MARK + json.dumps(out), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flocks", type=int, default=1000)
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenario", default="basic")
    ap.add_argument("--no-vmas", action="store_true")
    ap.add_argument("--threads", type=int, default=-1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads >= 0:
        child(args)
        return
    print(
        f"{args.scenario}: {args.flocks} flocks x {args.agents} agents, {args.steps} control "
        f"steps, median of {args.repeats}; agent-steps/s"
    )
    for threads in (1, 0):
        env = dict(os.environ)
        if threads:
            flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
        cmd = [sys.executable, __file__, *sys.argv[1:], "--threads", str(threads)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        lines = [x for x in res.stdout.splitlines() if x.startswith(MARK)]
        if not lines:
            sys.exit(f"the {threads or 'all'}-thread run failed:\n{res.stderr[-2000:]}")
        r = json.loads(lines[-1][len(MARK) :])

        def fmt(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.3g}"

        ratio = f"{r['jax'] / r['vmas']:.1f}x" if r["vmas"] else "n/a"
        print(
            f"{'1 thread ' if threads else str(r['threads']) + ' threads'}: jax {fmt(r['jax'])}"
            f"  pettingzoo {fmt(r['pettingzoo'])}  vmas {fmt(r['vmas'])}  jax/vmas {ratio}"
        )


if __name__ == "__main__":
    main()
