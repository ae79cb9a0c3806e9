"""Cost of a shipped set model's three-seed ensemble against the model alone (issue #27).

Usage: python benchmarks/ensemble.py [--repeats 400] [--agents 30] [--threads 1]

One flock of the scenario's held-out initial state (seed 0), the DNC's jitted step
compiled ahead of time (weights as arguments, as ``simulate`` runs it), synchronous
dispatch; the single model and its ensemble (the catalogue's entry, its members in the
order docs/results.md measured them) are called in turn, round robin, so a change in the
machine's load falls on both alike. Prints the median and minimum wall time per control
step of each, and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _pin import pin_threads

CASES = (
    # The best single seed (obstacles' seed 2, predator's seed 0) and the ensemble.
    ("obstacles", "obstacles-set-seed2", "obstacles-set"),
    ("predator", "predator-set-seed0", "predator-set"),
)


def run(repeats: int, agents: int) -> None:
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from neuroflock.controllers import make_controller
    from neuroflock.core.config import RunConfig, ScenarioConfig
    from neuroflock.scenarios import initial_state, scenario_of

    fns = {}
    for scen, *models in CASES:
        for model in models:
            base = RunConfig(
                scenario=ScenarioConfig(name=scen, agents=agents), controller="dnc", model=model
            )
            state = initial_state(base)
            ctrl, params = make_controller(base, scenario_of(base))
            carry = ctrl.init(params, state)

            def step(p, s, c, ctrl=ctrl):
                return ctrl.step(p, s, c)[0]

            fn = jax.jit(step).lower(params, state, carry).compile()
            jax.block_until_ready(fn(params, state, carry))
            fns[(scen, model)] = (fn, (params, state, carry))
    times: dict[tuple[str, str], list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, (fn, args) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[key].append(time.perf_counter() - t0)
    print(f"jax {jax.__version__}, {agents} agents, one flock, {repeats} calls each")
    for scen, single, ens in CASES:
        a, b = times[(scen, single)], times[(scen, ens)]
        ma, mb = statistics.median(a), statistics.median(b)
        for name, ts, m in ((single, a, ma), (ens, b, mb)):
            print(f"{scen:10s} {name:50s} median {1e6 * m:8.1f} us, min {1e6 * min(ts):8.1f} us")
        print(
            f"{scen:10s} ensemble / single: {mb / ma:.2f}x by medians, "
            f"{min(b) / min(a):.2f}x by minima"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=400)
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    pin_threads(args.threads)
    run(args.repeats, args.agents)


if __name__ == "__main__":
    main()
