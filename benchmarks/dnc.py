"""Microseconds per DNC control step (the controller step alone: features + network).

Usage: python benchmarks/dnc.py [--repeats 200] [--arch dnn lstm]

Cases: 30 agents in one flock; 30 agents per flock in a batch of 100 flocks (reported
per flock and per batch); 10,000 agents in one flock (neighbours by blocked brute force,
``neuroflock.neighbors``). The paper's architectures with freshly initialised weights
(speed does not depend on the values). Each figure is the median (and the minimum,
which shows the speed when no other process preempts ours on a shared machine) wall
time of one call of the jitted ``controller.step`` (dispatch included, compile excluded by a warm-up
call, result waited for with ``block_until_ready``). XLA uses every core of the machine
unless ``XLA_FLAGS`` pins it; set ``--threads 1`` to pin one thread (this must happen
before JAX starts, so the flag re-executes the script with XLA_FLAGS set).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def _timings(fn, args, repeats: int) -> tuple[float, float]:
    """(median, minimum) seconds of ``fn(*args)`` over ``repeats`` calls after a warm-up."""
    import jax

    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--arch", nargs="+", default=["dnn", "lstm"], choices=["dnn", "lstm"])
    ap.add_argument("--threads", type=int, default=0, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    if args.threads and "NEUROFLOCK_BENCH_PINNED" not in os.environ:
        env = dict(os.environ, NEUROFLOCK_BENCH_PINNED="1")
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
            f"intra_op_parallelism_threads={args.threads}"
        ).strip()
        os.execve(sys.executable, [sys.executable, *sys.argv], env)

    import jax
    import numpy as np

    from neuroflock.config import RunConfig, ScenarioConfig
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.learning import models
    from neuroflock.learning.features import feature_size
    from neuroflock.learning.modelio import Normalizer, TrainedModel
    from neuroflock.scenarios import get_scenario, initial_state

    scen = get_scenario("basic")
    f = feature_size(scen)
    threads = f"XLA threads pinned to {args.threads}" if args.threads else "XLA on all cores"
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, {threads}")
    for arch in args.arch:
        spec = models.paper_spec(arch, f, 2)
        ones = Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32), 1e-3)
        out = Normalizer(np.zeros(2, np.float32), np.ones(2, np.float32), 1e-3)
        meta = {
            "features": {"encoding": "relative", "neighbors": 5, "size": f},
            "scenario": {"name": "basic", "dim": 2},
            "plant": {"amax": 1.5},
        }
        tensors = models.to_tensors(models.init_params(spec))
        ctrl, params = make_dnc(TrainedModel(spec, tensors, ones, out, meta), scen, 1.5)
        step = jax.jit(ctrl.step)
        for agents, flocks in ((30, 1), (30, 100), (10_000, 1)):
            cfg = RunConfig(scenario=ScenarioConfig(agents=agents), runs=flocks)
            state = initial_state(cfg)
            carry = ctrl.init(params, state)
            reps = args.repeats if agents * flocks <= 3000 else max(5, args.repeats // 20)
            sec, best = _timings(step, (params, state, carry), reps)
            per_flock = f", {1e6 * sec / flocks:7.1f} us per flock" if flocks > 1 else ""
            print(
                f"dnc-{arch:4s} {agents:6d} agents x {flocks:3d} flocks: median "
                f"{1e6 * sec:10.1f} us per control step{per_flock} (min {1e6 * best:.1f} us, "
                f"{reps} calls)"
            )


if __name__ == "__main__":
    main()
