"""Median milliseconds per control step for CMPC and DMPC (n = 30, T = 6).

Usage: python benchmarks/mpc.py [--agents 30] [--batch 100] [--repeats 20] [--scenario basic]

Thread settings: XLA's CPU client uses the machine's cores (2 here) for one jitted
call; set XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
to pin it to one thread. Compile time is excluded (one warm-up call per shape).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
import numpy as np

from neuroflock.config import RunConfig, ScenarioConfig
from neuroflock.controllers import make_controller
from neuroflock.scenarios import get_scenario, initial_state


def time_controller(cfg: RunConfig, batch: int, repeats: int) -> tuple[float, float, float]:
    """Median ms per control step of ``cfg.controller`` on ``batch`` flocks, iters, cost."""
    scen = get_scenario(cfg.scenario.name)
    ctrl, params = make_controller(cfg, scen)
    state = initial_state(dataclasses.replace(cfg, runs=batch))
    step = jax.jit(ctrl.step)
    carry = jax.jit(ctrl.init)(params, state)
    acc, carry = step(params, state, carry)  # compile
    jax.block_until_ready(acc)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc, carry = step(params, state, carry)
        jax.block_until_ready(acc)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), float(carry.iterations), float(np.mean(carry.cost))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--scenario", default="basic")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}, n = {args.agents}")
    print(
        f"{'controller':10s} {'flocks':>6s} {'ms/step':>9s} {'ms/flock':>9s} {'iters':>6s} {'cost':>12s}"
    )
    for name in ("cmpc", "dmpc"):
        cfg = RunConfig(
            scenario=ScenarioConfig(name=args.scenario, agents=args.agents), controller=name
        )
        for b in (1, args.batch):
            ms, it, cost = time_controller(cfg, b, args.repeats)
            print(f"{name:10s} {b:6d} {ms:9.3f} {ms / b:9.3f} {it:6.0f} {cost:12.4g}")


if __name__ == "__main__":
    main()
