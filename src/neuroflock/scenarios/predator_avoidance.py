"""Predator avoidance (paper Eq. 10d): the predator scenario.

Its world holds one :class:`Predator` (usable by a scenario of one's own): it starts
``predator_distance`` from the flock's centre in a random direction of the world
stream and chases the centroid by the pursuit rule of
:func:`~neuroflock.scenarios.predator.pursuit_acceleration` (the runner flies it); the
flock's features gain its position and velocity; the PC metrics count agents closer
than dpred_min to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from neuroflock.core.state import Array, FlockState
from neuroflock.core.trajectory import Trajectory
from neuroflock.scenarios.base import Layout, Scenario, WorldElement, register_scenario


def _unit_vector(rng: np.random.Generator, dim: int) -> np.ndarray:
    while True:
        u = rng.normal(size=dim)
        norm = np.linalg.norm(u)
        if norm > 1e-6:
            return u / norm


@dataclass(frozen=True)
class Predator(WorldElement):
    """One predator per flock: positions ``(B, 1, d)`` (velocity and acceleration start at 0)."""

    name: ClassVar[str] = "predator"
    field: ClassVar[str] = "pred_pos"
    flock_blocks: ClassVar[tuple[str, ...]] = ("pred.p", "pred.v")
    table: ClassVar[str] = "predator"
    hazard: ClassVar[str] = "pred.p"
    token_block: ClassVar[str] = "pr"
    token_count: ClassVar[int] = 1

    def sample(self, layout: Layout) -> np.ndarray:
        centre = layout.pos.mean(axis=0)
        return (centre + layout.cfg.predator_distance * _unit_vector(layout.rng, layout.dim))[None]

    def flock_features(self, state: FlockState) -> tuple[tuple[Array, bool], ...]:
        if state.pred_pos.shape[1] < 1:
            raise ValueError("the predator scenario needs a predator in the state")
        return ((state.pred_pos[:, :1], True), (state.pred_vel[:, :1], False))

    def token_points(self, state: FlockState) -> tuple[Array, Array, Array]:
        # The predator is always in view (as in the context): distance 0 for the view test.
        b, n = state.pos.shape[:2]
        point = jnp.broadcast_to(state.pred_pos[:, None, :1], (b, n, 1, state.pos.shape[-1]))
        return jnp.zeros((b, n, 1), state.pos.dtype), point, state.pred_vel[:, :1]

    def metric_inputs(self, traj: Trajectory) -> dict[str, np.ndarray]:
        return {"pred_pos": traj.control_pred_pos()}


PREDATOR = register_scenario(
    Scenario(
        "predator",
        2,
        terms=("cohesion", "collision", "predator"),
        elements=(Predator(),),
        description="predator avoidance (Eq. 10d)",
    )
)
