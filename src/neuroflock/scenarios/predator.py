"""The predator's known pursuit rule (SPEC section 2).

At every control step the predator accelerates at its maximum toward the flock's
centroid; if the direction has zero length, it keeps its previous acceleration
(never divides by zero). The same rule rolls the predator forward inside CMPC's
prediction.
"""

from __future__ import annotations

import jax.numpy as jnp

from neuroflock.core.state import Array


def pursuit_acceleration(pos: Array, pred_pos: Array, prev_acc: Array, amax_pred: float) -> Array:
    """Predator acceleration toward the centroid of ``pos``.

    Args:
      pos: ``(..., n, d)`` agent positions.
      pred_pos: ``(..., P, d)`` predator positions (P = 0 or 1).
      prev_acc: ``(..., P, d)`` the predator's previous acceleration.
      amax_pred: the predator's acceleration bound.
    Returns:
      ``(..., P, d)`` acceleration of norm ``amax_pred`` (or ``prev_acc``).
    """
    centroid = jnp.mean(pos, axis=-2, keepdims=True)
    delta = centroid - pred_pos
    sq = jnp.sum(delta * delta, axis=-1, keepdims=True)
    nonzero = sq > 1e-12
    unit = delta / jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    return jnp.where(nonzero, amax_pred * unit, prev_acc)
