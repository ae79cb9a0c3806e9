"""What the safety filter costs per control step, beside the controller it wraps.

Usage: python benchmarks/safety.py [--repeats 50] [--sizes 30 1000 10000]
       [--scenario collision] [--model collision-dnn] [--threads 1] [--neighbors 12]

For each flock size (one flock), the median (and minimum) wall time of one jitted
control step (``jax.jit(controller.step)``, compile excluded by a warm-up call, result
waited for) of the shipped DNC alone and of the same DNC wrapped in the CBF filter
(``safety.filter = "cbf"``), in two states: ``formed``, the flock after 100 control
steps of the DNC from its initial state (the typical step: every nominal passes the
exact check, which is then all the filter runs), and ``initial``, the sampled initial
state (some agents fail the check and are solved); and ``run``, a whole closed loop of
``--steps`` control steps from the initial state (``run_closed_loop``, compile excluded
by a first call; median of 3), where the filter's share is the difference of the two
loops per control step against the unfiltered loop's own step (the DNC and the plant).
Then the filter's share and,
for the filtered DNC, steps per second. The issue's goals: the filter adds at most
the DNC's own step time at 30 agents, and a filtered flock of 10,000 agents runs at
least 20 steps/s. ``--threads N`` pins XLA to N threads (set
before JAX starts: the script re-executes itself with XLA_FLAGS).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import time


def _timings(fn, args, repeats: int) -> tuple[float, float]:
    """(median, minimum) seconds of ``fn(*args)`` over ``repeats`` calls after a warm-up."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def run(
    sizes: list[int], repeats: int, scenario: str, model: str, neighbors: int, steps: int
) -> None:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from neuroflock.controllers import make_controller
    from neuroflock.core.config import RunConfig, SafetyConfig, ScenarioConfig
    from neuroflock.plants import make_plant
    from neuroflock.scenarios import initial_state, scenario_of
    from neuroflock.simulation import make_dynamics, run_closed_loop

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs")
    for n in sizes:
        base = RunConfig(
            scenario=ScenarioConfig(name=scenario, agents=n), controller="dnc", model=model
        )
        scen = scenario_of(base)
        start = initial_state(base)
        ctrl, params = make_controller(base, scen)
        dyn = make_dynamics(make_plant(base.plant, scen.dim), scen, base.scenario.predator_factor)
        traj = run_closed_loop(ctrl, params, start, dyn, 100)
        formed = start.replace(pos=jnp.asarray(traj.pos[:, -1]), vel=jnp.asarray(traj.vel[:, -1]))
        for label, state in (("formed", formed), ("initial", start)):
            row = {}
            for filt in ("none", "cbf"):
                cfg = dataclasses.replace(
                    base, safety=SafetyConfig(filter=filt, neighbors=neighbors)
                )
                ctrl, params = make_controller(cfg, scen)
                carry = jax.jit(ctrl.init)(params, state)
                reps = repeats if n <= 1000 else max(5, repeats // 10)
                row[filt] = _timings(jax.jit(ctrl.step), (params, state, carry), reps)
            (dn, dmin), (fn, fmin) = row["none"], row["cbf"]
            print(
                f"{n:>6} agents {label:>7}  DNC {1e3 * dn:8.3f} ms (min {1e3 * dmin:.3f})  "
                f"DNC+filter {1e3 * fn:8.3f} ms (min {1e3 * fmin:.3f})  "
                f"filter adds {(fn - dn) / dn:6.2f} x DNC  {1.0 / fn:8.1f} filtered steps/s"
            )
        if steps and n <= 1000:
            loop = {}
            for filt in ("none", "cbf"):
                cfg = dataclasses.replace(
                    base, safety=SafetyConfig(filter=filt, neighbors=neighbors)
                )
                ctrl, params = make_controller(cfg, scen)
                med, _ = _timings(
                    lambda c, p, s0, dy: run_closed_loop(c, p, s0, dy, steps).pos,
                    (ctrl, params, start, dyn),
                    3,
                )
                loop[filt] = med / steps
            added = loop["cbf"] - loop["none"]
            print(
                f"{n:>6} agents {'run':>7}  {steps} control steps: loop {1e3 * loop['none']:.3f}"
                f" ms / step, filtered {1e3 * loop['cbf']:.3f}; the filter adds "
                f"{1e3 * added:.3f} ms / step = {added / loop['none']:.2f} x the unfiltered step"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--sizes", type=int, nargs="+", default=[30, 1000, 10000])
    ap.add_argument("--scenario", default="collision")
    ap.add_argument("--model", default="collision-dnn")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--neighbors", type=int, default=12, help="safety.neighbors (slots)")
    ap.add_argument(
        "--steps", type=int, default=334, help="control steps of the whole-run row (0: none)"
    )
    args = ap.parse_args()
    flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads="
    if args.threads and flags not in os.environ.get("XLA_FLAGS", ""):
        env = dict(os.environ, XLA_FLAGS=f"{flags}{args.threads}")
        sys.exit(subprocess.call([sys.executable, *sys.argv], env=env))
    run(args.sizes, args.repeats, args.scenario, args.model, args.neighbors, args.steps)


if __name__ == "__main__":
    main()
