"""N-nearest neighbours, batched and memory-bounded.

For small flocks the full ``(n, n)`` squared-distance matrix is formed. For large
flocks (``n > DENSE_MAX``) rows are processed in blocks of ``BLOCK`` agents with
``lax.map``, so memory is ``O(BLOCK * n)`` rather than ``O(n^2)``; the work stays
``O(n^2)`` (about 10^8 distance evaluations per call at n = 10,000).

Ties are broken deterministically: ``lax.top_k`` returns the lower index first
among equal values, so among equidistant neighbours the lower agent index wins.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from neuroflock.state import Array

DENSE_MAX = 1024
BLOCK = 256


def _knn_rows(query: Array, rows: Array, points: Array, k: int) -> Array:
    """Indices ``(q, k)`` of the k nearest ``points (n, d)`` to ``query (q, d)``.

    ``rows (q,)`` are the query agents' own indices, excluded from their lists.
    """
    d2 = jnp.sum((query[:, None, :] - points[None, :, :]) ** 2, axis=-1)
    own = rows[:, None] == jnp.arange(points.shape[0])[None, :]
    d2 = jnp.where(own, jnp.inf, d2)
    _, idx = jax.lax.top_k(-d2, k)
    return idx


def _knn_one(points: Array, k: int) -> Array:
    n = points.shape[0]
    if n <= DENSE_MAX:
        return _knn_rows(points, jnp.arange(n), points, k)
    pad = (-n) % BLOCK
    q = jnp.concatenate([points, jnp.zeros((pad, points.shape[1]), points.dtype)])
    rows = jnp.arange(n + pad)
    blocks = jax.lax.map(
        lambda args: _knn_rows(args[0], args[1], points, k),
        (q.reshape(-1, BLOCK, points.shape[1]), rows.reshape(-1, BLOCK)),
    )
    return blocks.reshape(n + pad, k)[:n]


def knn(pos: Array, k: int) -> Array:
    """Indices of each agent's k nearest other agents, nearest first.

    Args:
      pos: ``(B, n, d)`` positions.
      k: neighbourhood size, ``1 <= k <= n - 1``.
    Returns:
      ``(B, n, k)`` int32 agent indices.
    """
    n = pos.shape[1]
    if not 1 <= k <= n - 1:
        raise ValueError(f"need 1 <= k <= n - 1 neighbours, got k={k} for n={n}")
    return jax.vmap(lambda p: _knn_one(p, k))(pos)


def gather(x: Array, idx: Array) -> Array:
    """Per-agent neighbour values: ``x (B, n, ...)``, ``idx (B, n, k)`` -> ``(B, n, k, ...)``."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)
