"""Helpers of the hand-derived cost gradients in the planar layout.

The MPC controllers store every vector quantity as one array per spatial component
(:data:`neuroflock.core.planar.Vec`, e.g. ``x`` and ``y`` arrays of shape ``(T, B,
n)``), so that pairwise quantities are dense ``(T, B, n, n)`` arrays vectorised along
agents. These helpers give the built-in cost terms (:mod:`neuroflock.costs.builtin`)
their values together with the gradients; ``jax.grad`` of the terms' reference values
is their test oracle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from neuroflock.core import geometry
from neuroflock.core.planar import Vec, dot
from neuroflock.core.state import Array
from neuroflock.costs import terms


def slot_sum(x: Array) -> Array:
    """Sum over the last axis (neighbour-list slots) as a tree of halves: ``(..., K) -> (...)``.

    Elementwise adds of slices, not a reduce: XLA's CPU reduction fusions (YNNPACK, on
    by default) run the short trailing reduction up to 5x slower.
    """
    while x.shape[-1] > 1:
        half = x.shape[-1] // 2
        summed = x[..., :half] + x[..., half : 2 * half]
        x = summed if x.shape[-1] % 2 == 0 else jnp.concatenate([summed, x[..., -1:]], -1)
    return x[..., 0]


def violation(d2: Array, limit: float, mask: Array | None = None) -> tuple[Array, Array]:
    """Violations ``max(limit - |d|, 0)`` from squared distances, and their gradient weight.

    ``w`` is such that ``d(viol^2) / d(diff) = w * diff``.

    Coincident points (``d2 = 0``) violate by ``limit`` with a zero gradient, as the safe
    norm of :mod:`neuroflock.costs.terms` does.
    """
    close = d2 < limit * limit
    if mask is not None:
        close = close & mask
    inv = jax.lax.rsqrt(jnp.where(close & (d2 > 0.0), d2, 1.0))
    viol = jnp.where(close, limit - d2 * jnp.where(d2 > 0.0, inv, 0.0), 0.0)
    # d viol^2 = 2 viol d viol, d |diff| / d diff = diff / |diff|.
    w = jnp.where(close & (d2 > 0.0), -2.0 * viol * inv, 0.0)
    return viol, w


def separation(
    d2: Array, omega: float, r: float, smooth: bool, mask: Array | None = None
) -> tuple[Array, Array]:
    """J_sep's pair terms and their gradient weight ``wp`` (``d term / d diff = wp diff``).

    ``omega`` is applied to both; pairs closer than ``r`` (and inside ``mask``) count.
    """
    r2 = r * r
    inside = d2 < r2
    if mask is not None:
        inside = inside & mask
    inv = 1.0 / jnp.maximum(d2, terms.D2_FLOOR)
    sep = jnp.where(inside, inv - (1.0 / r2 if smooth else 0.0), 0.0)
    wp = jnp.where(inside & (d2 > terms.D2_FLOOR), -2.0 * omega * inv * inv, 0.0)
    return omega * sep, wp


def obstacle_terms(P: Vec, obstacles: Array, dmin: float) -> tuple[Array, Vec]:
    """Squared obstacle violations summed over obstacles and their gradient wrt ``P``.

    ``P``: ``(T, B, n)`` per component; ``obstacles``: ``(B, M, 6)``. Returns ``(T, B, n)``.
    """
    dist, gx, gy = geometry.obstacle_distance(P[0], P[1], obstacles[:, None], xp=jnp)
    viol = jnp.maximum(dmin - dist, 0.0)
    w = -2.0 * viol
    return jnp.sum(viol * viol, axis=-1), (jnp.sum(w * gx, axis=-1), jnp.sum(w * gy, axis=-1))


def predator_terms(P: Vec, Q: Vec, dpred: float) -> tuple[Array, Vec, Vec]:
    """Agent-predator violations ``s (T, B, n)`` summed over predators, ``ds/dP``, ``ds/dQ``.

    ``P``: agents ``(T, B, n)``; ``Q``: predators ``(T, B, P)`` per component, or each
    agent's own ``(T, B, n, P)`` (DMPC), and ``ds/dQ`` in the same shape as ``Q``.
    """
    own = Q[0].ndim == P[0].ndim + 1
    diff = tuple(
        p[..., None] - q if own else p[..., :, None] - q[..., None, :]
        for p, q in zip(P, Q, strict=True)
    )
    viol, w = violation(dot(diff, diff), dpred)
    wd = tuple(w * dk for dk in diff)
    return (
        jnp.sum(viol * viol, axis=-1),
        tuple(jnp.sum(x, axis=-1) for x in wd),
        tuple(-x if own else -jnp.sum(x, axis=-2) for x in wd),
    )
