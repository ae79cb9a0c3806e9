"""Scenarios: the world of a run, everything but the controller (SPEC section 2).

A :class:`Scenario` names which features exist (obstacles, predator, target), the
space's dimension and the paper's objective (J1-J4 of Eq. 10) that MPC controllers
optimise. Scenarios are looked up by name in a registry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import FlockState
from neuroflock.scenarios.obstacles import generate_layout, pad_obstacles
from neuroflock.scenarios.sampling import (
    run_rng,
    safe_distance,
    sample_positions,
    sample_velocities,
)


@dataclass(frozen=True)
class Scenario:
    """Static description of a scenario (hashable: usable as a jit static argument)."""

    name: str
    dim: int
    objective: str
    """The paper's cost: J1 basic, J2 collision, J3 obstacles + target, J4 predator."""
    terms: tuple[str, ...] = ()
    """Names of the registered cost terms whose sum is the objective (paper Eq. 10)."""
    has_obstacles: bool = False
    has_predator: bool = False
    has_target: bool = False
    description: str = ""


_REGISTRY: dict[str, Scenario] = {}


def register_scenario(scenario: Scenario) -> Scenario:
    """Add ``scenario`` to the registry (names are unique)."""
    if scenario.name in _REGISTRY:
        raise ValueError(f"scenario {scenario.name!r} registered twice")
    _REGISTRY[scenario.name] = scenario
    return scenario


def get_scenario(name: str) -> Scenario:
    """The registered scenario ``name``; ConfigError listing the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(
            f"unknown scenario {name!r} (known: {', '.join(sorted(_REGISTRY))})"
        ) from None


def scenario_names() -> list[str]:
    return sorted(_REGISTRY)


def target_position(distance: float, dim: int) -> np.ndarray:
    """The target ``(dim,)``: ``distance`` from the origin along the drift (1, ..., 1)."""
    return np.full(dim, distance / math.sqrt(dim))


def _unit_vector(rng: np.random.Generator, dim: int) -> np.ndarray:
    while True:
        u = rng.normal(size=dim)
        norm = np.linalg.norm(u)
        if norm > 1e-6:
            return u / norm


def initial_state(
    cfg: RunConfig, runs: int | None = None, first_run: int | None = None
) -> FlockState:
    """Seeded initial states of ``runs`` flocks, runs ``first_run ..``, as one batch.

    Agents' positions and velocities come from ``rng([seed, run])`` and do not depend
    on the scenario, so every scenario (and controller) of a seed starts from the
    same agents; obstacles and the predator come from a second stream
    ``rng([seed, run, 1])``. Float32 arrays, see :class:`FlockState` for shapes.
    """

    scen = get_scenario(cfg.scenario.name)
    s, p = cfg.scenario, cfg.plant
    runs = cfg.runs if runs is None else runs
    first_run = cfg.first_run if first_run is None else first_run
    dim, n = scen.dim, s.agents
    spacing = safe_distance(s.dmin, p.amax, s.vel_low, s.vel_high, dim)
    side = s.box_side()
    target = target_position(s.target_distance, dim)
    pos, vel, pred, layouts = [], [], [], []
    for run in range(first_run, first_run + runs):
        rng = run_rng(cfg.seed, run)
        pos.append(sample_positions(rng, n, dim, side, spacing))
        vel.append(sample_velocities(rng, n, dim, s.vel_low, s.vel_high))
        world = np.random.default_rng([int(cfg.seed), int(run), 1])
        if scen.has_predator:
            centre = pos[-1].mean(axis=0)
            pred.append((centre + s.predator_distance * _unit_vector(world, dim))[None])
        else:
            pred.append(np.zeros((0, dim)))
        if scen.has_obstacles:
            if dim != 2:
                raise ConfigError("obstacles are only defined in 2D")
            layouts.append(
                generate_layout(
                    world, s.obstacles, dmin=s.dmin, start_half=side / 2, target=tuple(target)
                )
            )
        else:
            layouts.append(np.zeros((0, 6)))
    obstacles = pad_obstacles(layouts) if scen.has_obstacles else np.zeros((runs, 0, 6))
    pred_pos = np.stack(pred)
    f32: Callable[[np.ndarray], jnp.ndarray] = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    tgt = np.tile(target, (runs, 1)) if scen.has_target else np.zeros((runs, dim))
    return FlockState(
        pos=f32(np.stack(pos)),
        vel=f32(np.stack(vel)),
        pred_pos=f32(pred_pos),
        pred_vel=f32(np.zeros_like(pred_pos)),
        pred_acc=f32(np.zeros_like(pred_pos)),
        obstacles=f32(obstacles),
        target=f32(tgt),
    )
