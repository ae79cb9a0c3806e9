"""N-nearest neighbours, batched and memory-bounded.

For small flocks the full ``(n, n)`` squared-distance matrix is formed. For large
flocks (``n > DENSE_MAX``) a hashed uniform grid finds candidates: agents are sorted
by the hash of their cell (side ``CELL`` from ``CELLS``, tried in turn: the coarser
grid serves sparse flocks), and every agent looks at up to ``SLOTS``
agents in each of the 3^d cells around its own. An agent's result is exact when its
k-th neighbour lies within ``CELL`` (then every closer agent is in those cells) and
none of those cells holds more than ``SLOTS`` agents. Agents that fail the check
(isolated ones, or ones in an overfull cell) are recomputed exactly against all
agents, up to ``BLOCK`` of them; if more fail, the next cell size is tried, and
after the last the whole call falls back to exact blocked brute force (rows in
blocks of ``BLOCK`` against all agents). Memory is ``O(BLOCK * n)`` at worst, never
``O(n^2)``; the grid path does ``3^d * SLOTS`` distance evaluations per agent
instead of n.

Ties are broken deterministically: among equidistant neighbours the lower agent
index wins (``lax.top_k`` keeps the lower index first among equal values; the grid
path orders its short list of nearest candidates by (distance, index)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from neuroflock.core.state import Array

DENSE_MAX = 1024
BLOCK = 256
CELLS = (8.0, 16.0)
SLOTS = 32


def _knn_rows(query: Array, rows: Array, points: Array, k: int) -> Array:
    """Indices ``(q, k)`` of the k nearest ``points (n, d)`` to ``query (q, d)``.

    ``rows (q,)`` are the query agents' own indices, excluded from their lists.
    """
    d2 = jnp.sum((query[:, None, :] - points[None, :, :]) ** 2, axis=-1)
    own = rows[:, None] == jnp.arange(points.shape[0])[None, :]
    d2 = jnp.where(own, jnp.inf, d2)
    _, idx = jax.lax.top_k(-d2, k)
    return idx


def _knn_blocked(points: Array, k: int) -> Array:
    n = points.shape[0]
    pad = (-n) % BLOCK
    q = jnp.concatenate([points, jnp.zeros((pad, points.shape[1]), points.dtype)])
    rows = jnp.arange(n + pad)
    blocks = jax.lax.map(
        lambda args: _knn_rows(args[0], args[1], points, k),
        (q.reshape(-1, BLOCK, points.shape[1]), rows.reshape(-1, BLOCK)),
    )
    return blocks.reshape(n + pad, k)[:n]


def _knn_grid(points: Array, k: int, cell_size: float) -> tuple[Array, Array]:
    """Grid-candidate kNN ``(n, k)`` and whether it is provably exact (a bool scalar)."""
    n, d = points.shape
    table = 1 << max(4, (2 * n - 1).bit_length())  # hash buckets, a power of two >= 2n
    cell = jnp.floor(points / cell_size).astype(jnp.int32)  # (n, d)
    primes = jnp.array([73856093, 19349663, 83492791][:d], jnp.int32)

    def bucket(c: Array) -> Array:
        return jnp.bitwise_and(jnp.sum(c * primes, axis=-1), table - 1)

    own = bucket(cell)
    order = jnp.argsort(own, stable=True)  # agents by bucket, then by index
    keys = own[order]
    start = jnp.searchsorted(keys, jnp.arange(table), side="left")
    count = jnp.searchsorted(keys, jnp.arange(table), side="right") - start
    offsets = jnp.stack(jnp.meshgrid(*[jnp.arange(-1, 2)] * d, indexing="ij"), -1).reshape(-1, d)
    nb = bucket(cell[:, None, :] + offsets[None])  # (n, 3^d)
    # Hash collisions may put one bucket in two of an agent's cells: count it once.
    nb_sorted = jnp.sort(nb, axis=1)
    first = jnp.concatenate([jnp.ones((n, 1), bool), nb_sorted[:, 1:] != nb_sorted[:, :-1]], axis=1)
    slot = jnp.arange(SLOTS)
    pos_in_sorted = start[nb_sorted][..., None] + slot  # (n, 3^d, SLOTS)
    valid = (slot < count[nb_sorted][..., None]) & first[..., None]
    cand = order[jnp.clip(pos_in_sorted, 0, n - 1)].reshape(n, -1)
    valid = valid.reshape(n, -1) & (cand != jnp.arange(n)[:, None])
    d2 = jnp.sum((points[:, None, :] - points[cand]) ** 2, axis=-1)
    d2 = jnp.where(valid, d2, jnp.inf)
    # Candidates are not in index order, so top_k alone would not break ties by index:
    # take two extra, order that short window by (distance, index), and keep the first
    # k. That is exact unless a tie at the k-th distance reaches past the window.
    m = min(k + 2, d2.shape[1])
    neg, j = jax.lax.top_k(-d2, m)
    vals, ids = jax.lax.sort((-neg, jnp.take_along_axis(cand, j, axis=1)), num_keys=2)
    idx = ids[:, :k]
    untied = vals[:, m - 1] > vals[:, k - 1] if m > k else jnp.ones((n,), bool)
    exact = (
        (vals[:, k - 1] <= cell_size * cell_size)
        & untied
        & jnp.all(count[nb_sorted] <= SLOTS, axis=1)
    )
    return idx, exact


def _knn_patched(points: Array, k: int, cell_size: float) -> tuple[Array, Array]:
    """Grid kNN with its failing agents (up to BLOCK) redone exactly; and whether that sufficed."""
    idx, exact = _knn_grid(points, k, cell_size)
    # Agents the grid cannot vouch for (isolated, or in an overfull cell) are few:
    # redo up to BLOCK of them exactly against all agents.
    rows = jnp.argsort(exact, stable=True)[:BLOCK]  # failing agents first
    fixed = _knn_rows(points[rows], rows, points, k)
    patched = idx.at[rows].set(jnp.where(exact[rows][:, None], idx[rows], fixed))
    return patched, jnp.sum(~exact) <= BLOCK


def _knn_one(points: Array, k: int) -> Array:
    n = points.shape[0]
    if n <= DENSE_MAX:
        return _knn_rows(points, jnp.arange(n), points, k)

    def attempt(level: int) -> Array:
        if level == len(CELLS):
            return _knn_blocked(points, k)
        idx, ok = _knn_patched(points, k, CELLS[level])
        # A coarser grid for sparse flocks, then exact blocked brute force.
        return jax.lax.cond(ok, lambda: idx, lambda: attempt(level + 1))

    return attempt(0)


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
    if n <= DENSE_MAX:
        return jax.vmap(lambda p: _knn_one(p, k))(pos)
    # lax.map, not vmap: under vmap the grid's lax.cond fallbacks would become selects
    # that run every branch (brute force included) for every flock.
    return jax.lax.map(lambda p: _knn_one(p, k), pos)


def gather(x: Array, idx: Array) -> Array:
    """Per-agent neighbour values: ``x (B, n, ...)``, ``idx (B, n, k)`` -> ``(B, n, k, ...)``."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)
