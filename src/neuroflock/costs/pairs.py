r"""Fixed-capacity neighbour lists for CMPC's short-range pair terms (large flocks).

CMPC's separation and collision terms are zero for every pair at least their cutoff
apart (``w.r`` and ``w.dmin``). Over one control step's horizon a pair can only come
within the cutoff if its agents' *constant-velocity* paths come within the cutoff plus
how far any admissible plan can stray from them, so a list of such pairs, built once
per control step, holds every pair any solver iterate can make interact.

The drift bound (:func:`drift_bound`). The prediction (``controllers.mpc.rollout.rollout``)
integrates ``u = v + dt a``, ``v <- bound(u, vmax)``, ``p <- p + dt v`` with every
acceleration in the ``amax`` ball (the solver projects each iterate). The speed bound
is a projection onto a convex ball, so it never increases the distance to a point of
the ball; for an agent starting at speed ``|v0| <= vmax + e`` each substep moves its
velocity at most ``amax dt + e`` away from ``v0``, and after ``m`` substeps its position
is within

.. math::  D = (a_{max}\, dt + e)\, dt\, \frac{m (m + 1)}{2}

of ``p0 + v0 t`` (``e = max(|v0| - vmax, 0)``, 0 for agents the plant bounded). With
the defaults (T = 6, eta = 3, dt = 0.1, amax = 1.5) D = 2.57 m, against 3.6 m for the
plain speed bound ``vmax T eta dt``.

A pair (i, j) is a *candidate* when the least distance of ``dp + dv t`` over the
horizon ``t in [0, T eta dt]`` is below ``cutoff + D_i + D_j`` (times a small float
slack). The test is symmetric in i and j (bitwise: it only sees ``dp`` and ``dv``
squared or multiplied together), so when no agent has more candidates than the list's
K slots, j is in i's list exactly when i is in j's; the pair terms then count every
unordered pair twice, as over the dense ``(n, n)`` matrices, and the gradient on agent
i is the sum over its own list (no scatter). An agent with more than K candidates is an
*overflow*: the caller must not use the list (:class:`PairList` reports the counts).

The build is one dense ``(n, n)`` test and a top-K per control step (``O(n^2)`` once,
against the ``O(T n^2)`` of every solver iteration on the dense path).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.core import planar
from neuroflock.core.planar import Vec
from neuroflock.core.state import Array

__all__ = ["SLACK", "PairList", "drift_bound", "pair_list", "segment_d2"]

SLACK: tuple[float, float] = (1.0e-3, 1.0e-2)
"""Relative and absolute (m) slack on the candidate radius: float32 round-off in the
prediction (positions of 1e3 m carry about 1e-4 m) must never drop a pair."""


class PairList(NamedTuple):
    """Per-agent neighbour lists of one control step.

    Attributes:
      idx: ``(B, n, K)`` int32 agent indices, nearest (by the candidate test) first.
      mask: ``(B, n, K)`` bool, True where the slot holds a candidate; the other
        slots hold some agent that must be ignored.
      count: ``(B, n)`` int32 candidates per agent; any above K is an overflow and
        the list must not be used (pairs would be missing).
    """

    idx: Array
    mask: Array
    count: Array


def drift_bound(vel: Array, *, dt: float, substeps: int, amax: float, vmax: float) -> Array:
    """Per-agent bound (m) on a predicted position's distance from the constant-velocity path.

    Args:
      vel: current velocities ``(B, n, d)``, m per time unit.
      dt: substep, time units; ``substeps``: substeps over the horizon (T eta).
      amax: bound of every planned acceleration's norm; ``vmax``: the prediction's speed
        bound.
    Returns:
      ``(B, n)``, m: valid at every substep of the horizon (the module docstring).
    """
    speed = jnp.sqrt(planar.dot(planar.planes(vel), planar.planes(vel)))
    excess = jnp.maximum(speed - vmax, 0.0)
    return (amax * dt + excess) * (dt * substeps * (substeps + 1) / 2)


def segment_d2(dp: Vec, dv: Vec, duration: float) -> Array:
    """Least squared norm of ``dp + dv t`` over ``t in [0, duration]``.

    Args:
      dp, dv: relative positions (m) and velocities (m per time unit), ``(...)`` per
        component (planar: XLA's CPU reductions over a trailing axis of 2 or 3 cost up to
        50x more).
      duration: time units.
    Returns:
      ``(...)``, m^2. Symmetric: ``(-dp, -dv)`` gives bitwise the same value.
    """
    vv = planar.dot(dv, dv)
    pv = planar.dot(dp, dv)
    moving = vv > 0.0
    t = jnp.where(moving, jnp.clip(-pv / jnp.where(moving, vv, 1.0), 0.0, duration), 0.0)
    q = tuple(p + t * v for p, v in zip(dp, dv, strict=True))
    return planar.dot(q, q)


def pair_list(
    pos: Array, vel: Array, cutoff: float, drift: Array, duration: float, slots: int
) -> PairList:
    """Each agent's candidate partners over the horizon, in ``slots`` slots.

    Args:
      pos, vel: ``(B, n, d)`` now (m, m per time unit).
      cutoff: the pair terms' largest cutoff, m (every pair term is zero at and beyond
        it); a Python float or a traced scalar.
      drift: :func:`drift_bound` ``(B, n)``, m.
      duration: the horizon, time units.
      slots: K, at most n - 1.
    Returns:
      A :class:`PairList` (module docstring: candidates, symmetry, overflow).
    """
    n = pos.shape[1]
    dp = tuple(p[:, :, None] - p[:, None, :] for p in planar.planes(pos))  # (B, n, n)
    dv = tuple(v[:, :, None] - v[:, None, :] for v in planar.planes(vel))
    key = segment_d2(dp, dv, duration)  # (B, n, n), m^2
    # cutoff + (D_i + D_j): the inner sum commutes bitwise, keeping the test symmetric.
    reach = (cutoff + (drift[:, :, None] + drift[:, None, :])) * (1.0 + SLACK[0]) + SLACK[1]
    cand = (key < reach * reach) & ~jnp.eye(n, dtype=bool)
    count = jnp.sum(cand, axis=-1, dtype=jnp.int32)
    # The K most promising first: when count <= K this takes every candidate.
    score = jnp.where(cand, key, jnp.inf)
    neg, idx = jax.lax.top_k(-score, slots)
    return PairList(idx.astype(jnp.int32), neg > -jnp.inf, count)
