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


def bound_norm(x: Array, limit: float | Array, axis: int = -1) -> Array:
    """Rescale vectors over their norm bound to the bound (direction kept).

    ``x``: ``(..., d)`` (components on ``axis``); vectors with ``|x| <= limit`` are
    returned unchanged. The norm is computed with a safe square root so that the
    gradient is finite at 0. A vector whose squared norm overflows (``|x|`` above about
    1.8e19 in float32, or an infinite component) still comes out at length ``limit``:
    its direction is taken from ``x`` divided by its largest component (the signs of
    its infinite components). NaN stays NaN.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    over = sq > limit * limit
    norm = jnp.sqrt(jnp.where(over, sq, 1.0))
    return overflow_safe(x, sq, jnp.where(over, x * (limit / norm), x), limit, axis)


def overflow_safe(x: Array, sq: Array, out: Array, limit: float | Array, axis: int = -1) -> Array:
    """``out`` (``x`` bounded to ``limit``), with the vectors whose squared norm ``sq``
    overflowed replaced by ``limit`` times their direction (see :func:`bound_norm`)."""
    big = jnp.max(jnp.abs(x), axis=axis, keepdims=True)
    huge = jnp.isinf(sq) & ~jnp.isnan(big)
    unit = jnp.where(
        jnp.isinf(big), jnp.where(jnp.isinf(x), jnp.sign(x), 0.0), x / jnp.where(huge, big, 1.0)
    )
    usq = jnp.sum(unit * unit, axis=axis, keepdims=True)
    scaled = unit * (limit / jnp.sqrt(jnp.where(huge, usq, 1.0)))
    return jnp.where(huge, scaled, out)
