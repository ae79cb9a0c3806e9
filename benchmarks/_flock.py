"""The one flock the step benchmarks time (``benchmarks/set.py``, ``perturbed_step.py``,
``message.py``) and their round-robin timer.

Imports JAX only when called, so a script can pin its threads first (``_pin``).
"""

from __future__ import annotations

import statistics
import time
from typing import Any


def one_flock(agents: int) -> Any:
    """One flock of ``agents`` agents (a FlockState, batch 1): the basic scenario's
    initial state at 30 or fewer; beyond, uniform in a square of side
    ``30 sqrt(n / 30)`` (SPEC's initial density; the sampler's agent-by-agent redraws
    take minutes at 100,000), velocities uniform in [-1, 1], seeded."""
    import jax.numpy as jnp
    import numpy as np

    from neuroflock.core.config import RunConfig, ScenarioConfig
    from neuroflock.scenarios import initial_state

    small = initial_state(RunConfig(scenario=ScenarioConfig(agents=min(agents, 30)), runs=1))
    if agents <= 30:
        return small
    rng = np.random.default_rng(0)
    side = 30.0 * np.sqrt(agents / 30)
    pos = rng.uniform(-side / 2, side / 2, (1, agents, 2)).astype(np.float32)
    vel = rng.uniform(-1, 1, (1, agents, 2)).astype(np.float32)
    return small.replace(pos=jnp.asarray(pos), vel=jnp.asarray(vel))


def round_robin(cases: dict, state, rounds: int) -> dict[str, tuple[float, float]]:
    """Median and min seconds of one call of each case ``step(params, state, carry)``,
    one call of each per round (so a noisy machine's slow spells hit every case alike)."""
    import jax

    for step, params, carry in cases.values():
        jax.block_until_ready(step(params, state, carry))  # warm-up
    times: dict[str, list[float]] = {key: [] for key in cases}
    for _ in range(rounds):
        for key, (step, params, carry) in cases.items():
            t0 = time.perf_counter()
            jax.block_until_ready(step(params, state, carry))
            times[key].append(time.perf_counter() - t0)
    return {key: (statistics.median(t), min(t)) for key, t in times.items()}
