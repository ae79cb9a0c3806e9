"""Obstacle avoidance with target seeking (paper Eq. 10c): the obstacles scenario.

Its world holds two elements, each a :class:`~neuroflock.scenarios.base.WorldElement`
usable by a scenario of one's own:

- :class:`Obstacles`: circles and rotated rectangles laid out between the start box
  and the target (:func:`~neuroflock.scenarios.obstacles.generate_layout`, 2D only);
  every agent's feature slot gains the closest obstacle boundary point ``o`` of that
  agent; the OC metrics count agents closer than dmin to an obstacle.
- :class:`Target`: a fixed point ``target_distance`` from the origin along the drift;
  the flock's features gain it (``g``); the arrival metrics time the centroid's arrival.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState
from neuroflock.core.trajectory import Trajectory
from neuroflock.scenarios.base import Layout, Scenario, WorldElement, register_scenario
from neuroflock.scenarios.obstacles import (
    generate_layout,
    nearest_obstacle,
    pad_obstacles,
    signed_distance_and_closest,
)


@dataclass(frozen=True)
class Obstacles(WorldElement):
    """``scenario.obstacles`` obstacles per run, ``(B, M, 6)`` rows (see ``obstacles.py``)."""

    name: ClassVar[str] = "obstacles"
    field: ClassVar[str] = "obstacles"
    slot_blocks: ClassVar[tuple[str, ...]] = ("o",)
    table: ClassVar[str] = "obstacles"
    hazard: ClassVar[str] = "s0.o"
    token_block: ClassVar[str] = "o"
    token_count: ClassVar[int] = 4

    def check(self, cfg: RunConfig, dim: int) -> None:
        if dim != 2:
            raise ConfigError("obstacles are only defined in 2D")

    def sample(self, layout: Layout) -> np.ndarray:
        s = layout.cfg
        return generate_layout(
            layout.rng,
            s.obstacles,
            dmin=s.dmin,
            start_half=layout.side / 2,
            target=tuple(layout.target),
        )

    def stack(self, runs: list[np.ndarray]) -> np.ndarray:
        return pad_obstacles(runs)

    def slot_features(self, state: FlockState) -> tuple[tuple[Array, bool], ...]:
        _, point = nearest_obstacle(state.pos, state.obstacles)  # (B, n, d)
        return ((point.astype(state.pos.dtype), True),)

    def token_points(self, state: FlockState) -> tuple[Array, Array, Array]:
        # Every obstacle's signed distance (padding rows: FAR) and closest boundary point;
        # obstacles do not move.
        dist, point = signed_distance_and_closest(state.pos, state.obstacles)
        dt = state.pos.dtype
        still = jnp.zeros((*state.obstacles.shape[:2], state.pos.shape[-1]), dt)
        return dist.astype(dt), point.astype(dt), still

    def metric_inputs(self, traj: Trajectory) -> dict[str, np.ndarray]:
        return {"obstacles": traj.obstacles}


@dataclass(frozen=True)
class Target(WorldElement):
    """The target point ``(B, d)``, the same for every run of a config."""

    name: ClassVar[str] = "target"
    field: ClassVar[str] = "target"
    flock_blocks: ClassVar[tuple[str, ...]] = ("g",)

    def sample(self, layout: Layout) -> np.ndarray:
        return np.asarray(layout.target, dtype=float)

    def flock_features(self, state: FlockState) -> tuple[tuple[Array, bool], ...]:
        return ((state.target[:, None, :], True),)

    def metric_inputs(self, traj: Trajectory) -> dict[str, np.ndarray]:
        return {"target": traj.target}


OBSTACLES = register_scenario(
    Scenario(
        "obstacles",
        2,
        terms=("cohesion", "collision", "obstacle", "target"),
        elements=(Obstacles(), Target()),
        description="obstacle avoidance with target seeking (Eq. 10c)",
    )
)
