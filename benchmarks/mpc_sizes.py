"""Milliseconds per CMPC (and DMPC) control step against flock size, dense vs neighbour lists.

Usage::

    python benchmarks/mpc_sizes.py [--sizes 100,300,1000] [--dense-max 1000]
                                   [--repeats 20] [--dense-repeats 5] [--scenario basic]
                                   [--threads one,default] [--controllers cmpc,dmpc]
                                   [--set cmpc.iterations=25 ...]

For every thread setting, size and CMPC pair layout (``dense`` up to ``--dense-max``
agents, ``list`` at every size) it times one jitted control step on one flock (the
solve, warm started from the previous step's plan; T = 6 and 25 iterations by default),
compile excluded (one warm-up call), and prints the median and minimum ms, the median
microseconds per agent, the most neighbour-list candidates of any agent (``pairs``;
the step runs dense when it exceeds the slots) and the first solve's objective (the
same problem for every layout: dense and list agree to float round-off). DMPC (already
O(n N) per iteration) is timed once per size for comparison.

Thread settings, each in its own process because XLA reads ``XLA_FLAGS`` once:
``one`` sets ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1"`` before JAX starts, ``default`` leaves XLA's defaults.
The state is the scenario's seeded initial state (a uniform box at 30 agents' density):
the per-iteration work does not depend on it (static list slots), only the number of
candidates does (about 16 there, 25 at most in 100-time-unit closed loops of 300 and
1000 agents).
"""

from __future__ import annotations

import os
import subprocess
import sys

ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
if "--child" in sys.argv and sys.argv[sys.argv.index("--child") + 1] == "one":
    os.environ["XLA_FLAGS"] = ONE_THREAD

import argparse  # noqa: E402  (after XLA_FLAGS: JAX reads them when it starts)
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from neuroflock.controllers import make_controller  # noqa: E402
from neuroflock.core.config import RunConfig, override  # noqa: E402
from neuroflock.scenarios import scenario_of  # noqa: E402
from neuroflock.workflows.evaluate import initial_state  # noqa: E402


def time_step(cfg: RunConfig, pairs: str | None, repeats: int) -> dict[str, Any]:
    """Median / min ms of ``repeats`` jitted control steps on one flock, compile excluded.

    ``pairs``: CMPC's pair layout (``dense`` or ``list``; None for DMPC).
    """
    ctrl, params = make_controller(cfg, scenario_of(cfg))
    if pairs is not None:
        ctrl = dataclasses.replace(ctrl, pairs=pairs)
    state = initial_state(dataclasses.replace(cfg, runs=1))
    step = jax.jit(ctrl.step)
    carry = jax.jit(ctrl.init)(params, state)
    t0 = time.perf_counter()
    acc, carry = step(params, state, carry)
    jax.block_until_ready(acc)
    compile_s = time.perf_counter() - t0
    # The first solve's objective: the same problem for every layout (later steps start
    # from their own previous plans).
    first_cost = float(np.mean(np.asarray(carry.cost)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc, carry = step(params, state, carry)
        jax.block_until_ready(acc)
        times.append(time.perf_counter() - t0)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "compile_s": compile_s,
        "pairs": int(carry.pair_count),
        "slots": getattr(ctrl, "pair_slots", 0),
        "cost": first_cost,
    }


def child(args: argparse.Namespace) -> None:
    """One thread setting: every size and layout, one line each."""
    flags = os.environ.get("XLA_FLAGS", "")
    print(f"# threads {args.child}: jax {jax.__version__}, XLA_FLAGS={flags!r}", flush=True)
    overrides = dict(kv.split("=", 1) for kv in args.set)
    per_agent: dict[tuple[str, int], tuple[float, float]] = {}  # median, min us per agent
    for n in (int(s) for s in args.sizes.split(",")):
        for name in args.controllers.split(","):
            cfg = override(
                RunConfig(),
                {"scenario.name": args.scenario, "scenario.agents": n, "controller": name},
            )
            cfg = override(cfg, overrides)
            m = getattr(cfg, name)
            layouts: list[str | None] = [None]
            if name == "cmpc":
                layouts = (["dense"] if n <= args.dense_max else []) + ["list"]
            for pairs in layouts:
                reps = args.dense_repeats if pairs == "dense" else args.repeats
                r = time_step(cfg, pairs, reps)
                us = 1e3 * r["median_ms"] / n
                label = f"{name}/{pairs}" if pairs else name
                per_agent[(label, n)] = (us, 1e3 * r["min_ms"] / n)
                shown = f"{r['pairs']}/{r['slots']}" if pairs == "list" else "-"
                print(
                    f"{args.child:7s} {label:10s} {n:5d} {m.horizon:2d} {m.iterations:5d} "
                    f"{r['median_ms']:9.2f} {r['min_ms']:9.2f} {us:9.2f} {shown:>7s} "
                    f"{r['compile_s']:7.1f} {r['cost']:12.6g}",
                    flush=True,
                )
    sizes = sorted({n for (_, n) in per_agent})
    for label in sorted({lab for (lab, _) in per_agent}):
        have = [n for n in sizes if (label, n) in per_agent]
        if len(have) > 1:
            lo, hi = per_agent[(label, have[0])], per_agent[(label, have[-1])]
            print(
                f"# {args.child} {label}: us per agent {have[-1]} / {have[0]} agents = "
                f"{hi[0] / lo[0]:.2f} (medians), {hi[1] / lo[1]:.2f} (minima)",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,300,1000")
    ap.add_argument("--dense-max", type=int, default=1000, help="largest n timed dense")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--dense-repeats", type=int, default=5)
    ap.add_argument("--scenario", default="basic")
    ap.add_argument("--controllers", default="cmpc,dmpc")
    ap.add_argument("--threads", default="one,default", help="one, default or both (a,b)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    print(f"scenario {args.scenario}, overrides {args.set or 'none'}; one step on one flock")
    print(
        f"{'threads':7s} {'controller':10s} {'n':>5s} {'T':>2s} {'iters':>5s} "
        f"{'ms/step':>9s} {'min ms':>9s} {'us/agent':>9s} {'pairs':>7s} {'compile':>7s} "
        f"{'cost':>12s}",
        flush=True,
    )
    for mode in args.threads.split(","):
        if mode not in ("one", "default"):
            raise SystemExit(f"unknown thread setting {mode!r} (one, default)")
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)  # the child sets its own (or keeps the defaults)
        cmd = [sys.executable, __file__, *sys.argv[1:], "--child", mode]
        subprocess.run(cmd, env=env, check=True)


if __name__ == "__main__":
    main()
