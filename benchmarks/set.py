"""Speed of the set controller's step (issue #27): features (kNN + tokens) + network.

Usage: python benchmarks/set.py [--repeats 300] [--tokens 24 16] [--radius 20] [--threads 1]
    [--phi pv geo]

Cases: 30 agents in one flock (microseconds per control step), 10,000 and 100,000
agents in one flock (control steps per second; neighbours by the strip search of
``neuroflock.spatial.neighbors`` beyond 1,024 agents). A freshly initialised basic set
model (speed does not depend on the weights). Large flocks are uniform in a square of
side ``30 sqrt(n / 30)`` (SPEC's initial density; the sampler's agent-by-agent redraws
take minutes at 100,000). Each figure is the median (and minimum) wall time of one
call of the step compiled ahead of time with the weights built in
(:func:`neuroflock.controllers.dnc.compile_step`), with synchronous dispatch, after a
warm-up call. ``--threads N`` pins XLA to N threads (the script re-executes itself).
``--phi`` times each phi input (``pv``, ``geo``) at every size, one after the other in
the same run (compare them as ratios), and the token features alone (kNN + tokens);
``--tokens`` likewise times each view size K (the shipped set models: K = 24 within
radius 20).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from _flock import one_flock
from _pin import pin_threads


def _median(fn, args, repeats: int) -> tuple[float, float]:
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def run(
    repeats: int, views: list[int], radius: float, threads: int, phis: list[str], sizes: list[int]
) -> None:
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    import numpy as np

    from neuroflock.controllers.dnc import compile_step, make_dnc
    from neuroflock.learning import models
    from neuroflock.learning.features import feature_size
    from neuroflock.learning.modelio import Normalizer, TrainedModel
    from neuroflock.scenarios import get_scenario

    scen = get_scenario("basic")
    out = Normalizer(np.zeros(2, np.float32), np.ones(2, np.float32), 1e-3)
    ctrls = {}
    for tokens in views:
        f = feature_size(scen, tokens, "tokens")
        ones = Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32), 1e-3)
        meta = {
            "features": {"encoding": "tokens", "neighbors": tokens, "size": f, "radius": radius},
            "scenario": {"name": "basic", "dim": 2},
            "plant": {"amax": 1.5},
        }
        for phi in phis:
            spec = models.set_spec(f, 2, tokens=tokens, phi_inputs=phi)
            tensors = models.to_tensors(models.init_params(spec))
            model = TrainedModel(spec, tensors, ones, out, meta)
            ctrls[f"{phi}-K{tokens}"] = make_dnc(model, scen, 1.5)
    pinned = f"XLA threads pinned to {threads}" if threads else "XLA on all cores"
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPUs, {pinned}, sync dispatch, "
        f"K in {views}, radius {radius}"
    )
    for agents in sizes:
        state = one_flock(agents)
        reps = repeats if agents <= 30 else max(5, repeats // (30 if agents <= 10_000 else 100))
        for tokens in views:
            ctrl = ctrls[f"{phis[0]}-K{tokens}"][0]
            sec, best = _median(jax.jit(ctrl.features), (state,), reps)
            print(
                f"tokens-K{tokens} {agents:7d} agents: median {1e6 * sec:12.1f} us (kNN + "
                f"tokens alone; min {1e6 * best:.1f} us)",
                flush=True,
            )
        for phi, (ctrl, params) in ctrls.items():
            step = compile_step(ctrl, params, state)
            sec, best = _median(step, (state, ()), reps)
            print(
                f"set-{phi} {agents:7d} agents: median {1e6 * sec:12.1f} us per control step "
                f"({1 / sec:8.1f} steps/s; min {1e6 * best:.1f} us, {reps} calls)",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--tokens", type=int, nargs="+", default=[24], help="view sizes K")
    ap.add_argument("--radius", type=float, default=20.0, help="sensing radius")
    ap.add_argument("--threads", type=int, default=0, help="pin XLA to N threads (0: all)")
    ap.add_argument("--agents", type=int, nargs="+", default=[30, 10_000, 100_000])
    ap.add_argument("--phi", nargs="+", default=["pv", "geo"], choices=["pv", "geo"])
    args = ap.parse_args()
    pin_threads(args.threads)
    run(args.repeats, args.tokens, args.radius, args.threads, args.phi, args.agents)


if __name__ == "__main__":
    main()
