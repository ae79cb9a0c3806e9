"""Microseconds per DNC control step (the controller step alone: features + network).

Usage: python benchmarks/dnc.py [--repeats 200] [--arch dnn lstm] [--dispatch both]
       [--threads 1]

Cases: 30 agents in one flock; 30 agents per flock in a batch of 100 flocks (reported
per flock and per batch); 10,000 agents in one flock (neighbours by the strip search of
``neuroflock.spatial.neighbors``; ``benchmarks/sizes.py`` goes to 100,000). The paper's
architectures with freshly initialised weights (speed does not depend on the values).
Each figure is the median (and the minimum, which shows the speed when no other
process preempts ours on a shared machine) wall time of one call (compile excluded by
a warm-up call, result waited for with ``block_until_ready``) of two forms of the step:

- ``jit``: ``jax.jit(controller.step)(params, state, carry)``, the weights passed as a
  pytree at every call (as the simulator's scan uses it);
- ``compiled``: :func:`neuroflock.controllers.dnc.compile_step`, the weights built into
  a program compiled ahead of time for the flock's shape (a deployment loop's form).

And under two dispatch modes of JAX on CPU (``--dispatch both`` runs the script once per
mode, as the mode is fixed when JAX starts): ``async`` (JAX's default: the call returns
at once, a worker thread runs the program, ``block_until_ready`` waits for it) and
``sync`` (``jax_cpu_enable_async_dispatch`` off: the program runs in the calling thread).
For one small step per call, the thread hand-off of async dispatch costs more than the
step itself on this machine. XLA uses every core unless ``--threads N`` pins it (set
before JAX starts, so the flag re-executes the script with XLA_FLAGS set).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

from _pin import pin_threads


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


def run(arches: list[str], repeats: int, dispatch: str, threads: int) -> None:
    """Time every case under one dispatch mode and print a line per case and form."""
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", dispatch == "async")
    import numpy as np

    from neuroflock.controllers.dnc import compile_step, make_dnc
    from neuroflock.core.config import RunConfig, ScenarioConfig
    from neuroflock.learning import models
    from neuroflock.learning.features import feature_size
    from neuroflock.learning.modelio import Normalizer, TrainedModel
    from neuroflock.scenarios import get_scenario, initial_state

    scen = get_scenario("basic")
    f = feature_size(scen)
    pinned = f"XLA threads pinned to {threads}" if threads else "XLA on all cores"
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
        f"{pinned}, {dispatch} dispatch"
    )
    for arch in arches:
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
            reps = repeats if agents * flocks <= 3000 else max(5, repeats // 20)
            forms = (
                ("jit", step, (params, state, carry)),
                ("compiled", compile_step(ctrl, params, state), (state, carry)),
            )
            for form, fn, call_args in forms:
                sec, best = _timings(fn, call_args, reps)
                per_flock = f", {1e6 * sec / flocks:7.1f} us per flock" if flocks > 1 else ""
                print(
                    f"{dispatch:5s} {form:8s} dnc-{arch:4s} {agents:6d} agents x {flocks:3d} "
                    f"flocks: median {1e6 * sec:10.1f} us per control step{per_flock} "
                    f"(min {1e6 * best:.1f} us, {reps} calls)",
                    flush=True,
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--arch", nargs="+", default=["dnn", "lstm"], choices=["dnn", "lstm"])
    ap.add_argument("--dispatch", choices=["both", "async", "sync"], default="both")
    ap.add_argument("--threads", type=int, default=0, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    pin_threads(args.threads)
    if args.dispatch == "both":
        # One process per mode: JAX fixes the mode when its CPU client starts.
        for mode in ("async", "sync"):
            cmd = [sys.executable, __file__, "--dispatch", mode, "--repeats", str(args.repeats)]
            cmd += ["--arch", *args.arch, "--threads", str(args.threads)]
            subprocess.run(cmd, check=True)
        return
    run(args.arch, args.repeats, args.dispatch, args.threads)


if __name__ == "__main__":
    main()
