"""Closed-loop control steps per second under the Reynolds controller.

Usage: python benchmarks/reynolds.py [--steps 100] [--repeats 5]

Cases: 30 agents x 100 flocks, and 10,000 agents x 1 flock. Neighbours at 10,000
agents are found by the strip search of ``neuroflock.spatial.neighbors`` (O(n log n) time,
O(n) memory; ``benchmarks/sizes.py`` times it up to 100,000 agents). Compile time is excluded
(one warm-up call). XLA uses all cores of this machine (2) unless XLA_FLAGS pins it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax

from neuroflock.controllers import make_controller
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.plants import make_plant
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import _run_chunk, make_dynamics


def steps_per_second(agents: int, flocks: int, steps: int, repeats: int) -> float:
    """Median control steps per second of the jitted closed loop (all flocks together)."""
    cfg = RunConfig(scenario=ScenarioConfig(agents=agents), runs=flocks)
    scen = get_scenario("basic")
    ctrl, params = make_controller(cfg, scen)
    dyn = make_dynamics(make_plant(cfg.plant, 2), scen, 1.25)
    state = initial_state(cfg)
    carry = ctrl.init(params, state)
    jax.block_until_ready(_run_chunk(ctrl, dyn, steps, params, state, carry))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(_run_chunk(ctrl, dyn, steps, params, state, carry))
        times.append(time.perf_counter() - t0)
    return steps / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; {args.steps} control steps")
    for agents, flocks, steps in ((30, 100, args.steps), (10_000, 1, max(5, args.steps // 10))):
        sps = steps_per_second(agents, flocks, steps, args.repeats)
        print(
            f"reynolds {agents:6d} agents x {flocks:3d} flocks: {sps:9.1f} control steps/s"
            f" ({sps * flocks:9.1f} flock-steps/s, {1e3 / sps:8.3f} ms/step)"
        )


if __name__ == "__main__":
    main()
