"""The flock's state: one frozen pytree, batch first.

Every array has a leading flock axis B (one flock is a batch of one):

- ``pos``, ``vel``: ``(B, n, d)`` agent positions and velocities;
- ``pred_pos``, ``pred_vel``, ``pred_acc``: ``(B, P, d)`` the predator (P = 0 or 1);
- ``obstacles``: ``(B, M, 6)`` rows ``[kind, cx, cy, p1, p2, theta]`` (see
  :mod:`neuroflock.scenarios.obstacles`; M may be 0);
- ``target``: ``(B, d)`` the target position (zeros when the scenario has none);
- ``plant``: extra plant state (empty tuple for the point mass; attitude etc. for the
  quadrotor).
Absent features are zero-sized arrays, so one pytree structure serves every scenario.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlockState:
    """Batched flock state; see the module docstring for shapes."""

    pos: Array
    vel: Array
    pred_pos: Array
    pred_vel: Array
    pred_acc: Array
    obstacles: Array
    target: Array
    plant: Any = ()

    @property
    def batch(self) -> int:
        return self.pos.shape[0]

    @property
    def agents(self) -> int:
        return self.pos.shape[1]

    @property
    def dim(self) -> int:
        return self.pos.shape[2]

    def replace(self, **changes: Any) -> FlockState:
        return dataclasses.replace(self, **changes)

    def take(self, index: Any) -> FlockState:
        """The sub-batch ``index`` (an int keeps a batch axis of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return jax.tree_util.tree_map(lambda x: x[index], self)


def bound_norm(x: Array, limit: float | Array) -> Array:
    """Rescale vectors over their norm bound to the bound (direction kept).

    ``x``: ``(..., d)``; vectors with ``|x| <= limit`` are returned unchanged. The
    norm is computed with a safe square root so that the gradient is finite at 0.
    """
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    over = sq > limit * limit
    norm = jnp.sqrt(jnp.where(over, sq, 1.0))
    return jnp.where(over, x * (limit / norm), x)
