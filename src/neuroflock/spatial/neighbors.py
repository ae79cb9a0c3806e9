"""N-nearest neighbours, batched, exact, O(n log n) time and O(n) memory per flock.

Small flocks (``n <= DENSE_MAX``) form the full ``(n, n)`` squared-distance matrix.
Larger ones use equal-count strips, a cell grid whose cell edges are placed by rank
rather than at multiples of a cell size, so there is no cell size to tune and the
layout follows the flock at any scale or density:

* 2D: agents are cut into ``T`` horizontal strips of ``S`` agents each by their rank
  in y, and sorted by x within each strip. 3D: ``T`` slabs by rank in z, each cut
  into strips by rank in y, each strip sorted by x. ``T`` is fixed by ``n``, ``k`` and
  ``d`` (:data:`STRIP_HEIGHT`) so that a strip is about as high as the k-th neighbour
  distance in a uniform flock; all shapes are static, one program per ``(n, k, d)``.
* An agent looks at the ``2w`` agents around its own x in its strip and in the
  strips beside it (``h`` each way: ``(2h+1)^(d-1)`` strips, ``2w (2h+1)^(d-1)``
  candidates), and keeps the k nearest by (distance, index).
* The answer is provably exact when the k-th distance is below every lower bound on
  the distance to what it did not look at: the gap to the first strip (slab) skipped
  on either side, and in each strip looked at, the x gap to the first agent past
  either end of the window combined with the distance to that strip's y (z) range.
  Each bound sums squared per-axis gaps the way the distances are summed; float
  rounding is monotone, so the bounds hold for the float32 distances too.
* Agents that fail the check (stragglers, the agents of clusters narrower than a
  strip) are redone with wider windows (in 2D first in the same strips, then over
  more strips; :data:`WINDOW`), ``max(128, n //
  FIX_FRACTION)`` at a time, and the few that fail again exactly against all agents,
  ``BLOCK`` at a time. Memory stays ``O(n)`` (``O(BLOCK * n)`` in that last step),
  never ``O(n^2)``; time is O(n log n) (the sorts) plus the redone agents' share.

Ties are broken deterministically: among equidistant neighbours the lower agent index
wins (``lax.top_k`` keeps the lower index first among equal values; the strip path
picks the least distance, then the least index among the candidates at it). Both
paths compute each pair's squared distance with the same float32 operations
(:func:`_sq_norm`), so they give the same indices, ties included. ``docs/scaling.md``
has the measurements behind the design.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from neuroflock.core.state import Array

DENSE_MAX = 1024
"""Flocks of at most this many agents use the dense ``(n, n)`` path."""
BLOCK = 256
"""Rows per block of the exact brute-force fallback (memory ``BLOCK * n``)."""
CHUNK_ELEMENTS = 2**15
"""(candidate, agent) pairs per block of the first level's pass over all agents: the
block's temporaries (distances, candidate indices, about 128 KB each) then stay in
the core's L2 beside the selection loop's other arrays. At k = 24 (234 candidates),
blocks of 128 agents against 512: 1.5x faster at 10,000 agents and 1.8x at 100,000
with two other jobs on the 2 cores, 1.07-1.10x on a quiet machine; at k = 13 (the
safety filter's 12 slots) 256 as fast as 64 or 128 (``benchmarks/knn_chunks.py``,
docs/scaling.md)."""
FIX_FRACTION = 400
"""Agents that fail a level are redone ``max(128, n // FIX_FRACTION)`` at a time.
Smaller passes keep a pass's candidates in cache: at 100,000 agents on one thread,
passes of 250 against 1,562 (``FIX_FRACTION`` 64, the earlier value) took the kNN of 24
in 2D from 236 to 203 ms, of 16 in 3D from 390 to 305 ms, and of 16 in a clustered 3D
flock from 2.86 to 2.39 s (``benchmarks/knn_chunks.py --fix-fractions``)."""
WINDOW = 0.65
"""2D: the first level's window half-width over ``k * STRIP_HEIGHT`` agents. The levels
(1, 25), (1, 50), (3, 117) at k = 24 against the earlier (1, 39), (3, 117) give
the same indices in 0.81-0.90x the time on `basic-set` flocks of 10,000 agents (steps
250 and 1002 from the scenario's start, 1002 from a packed one) and 0.80x on a uniform
flock of 100,000; at k = 13 (the filter's) 0.89-0.91x and 0.85x (one thread,
``benchmarks/knn_chunks.py --chunks --windows before 0.65 0.8 --trajectories ...``)."""
STRIP_HEIGHT = {2: 1.6, 3: 1.3}
"""Strip (slab) thickness over a uniform flock's mean k-th neighbour distance, by d.
Measured on Reynolds and DNC flocks of 10,000 agents: thinner strips fail more agents
at their edges, thicker ones need wider windows (``docs/scaling.md``)."""


@dataclass(frozen=True)
class _Plan:
    """Static layout of the strips for ``n`` agents in ``d`` dimensions.

    ``slabs`` groups of ``s1`` agents by rank along the slab axis (y in 2D, z in
    3D); in 3D each slab is cut into ``strips`` strips of ``s2`` agents by rank in y
    (in 2D ``strips == 1`` and ``s2 == s1``). Levels ``(h, w)``: strips looked at
    each way and window half-width; the first level serves every agent, each next
    one the agents the previous could not vouch for.
    """

    n: int
    d: int
    slabs: int
    strips: int
    s1: int
    s2: int
    levels: tuple[tuple[int, int], ...]


def _plan(n: int, d: int, k: int) -> _Plan:
    """Strip counts and window widths for ``n`` agents, ``k`` neighbours, ``d`` in {2, 3}."""
    height = STRIP_HEIGHT[d]
    if d == 2:
        # Uniform density rho: the k-th neighbour lies at about sqrt(k / (pi rho)), a
        # square flock of side L holds rho L^2 = n, so L / d_k = sqrt(pi n / k).
        slabs = max(1, round(math.sqrt(math.pi * n / k) / height))
        s1 = -(-n // slabs)
        slabs = -(-n // s1)  # no empty last slab
        # A window of w agents each way spans about w / (rho H d_k) = pi d_k w / (k H)
        # in x for strips of height H d_k, so w = k H spans pi d_k. Real flocks (voids,
        # edges) need about that for nearly every agent; WINDOW of it serves 94-99% of
        # them, and a second pass at twice WINDOW all but a few, which costs less than
        # the full window for all (docs/scaling.md).
        full = max(4, math.ceil(k * height))
        w = max(4, math.ceil(WINDOW * k * height))
        return _Plan(n, d, slabs, 1, s1, s1, ((1, w), (1, 2 * w), (3, 3 * full)))
    g = max(1, round((4 * math.pi * n / (3 * k)) ** (1 / 3) / height))
    s1 = -(-n // g)
    slabs = -(-n // s1)
    s2 = max(1, -(-s1 // g))
    strips = -(-s1 // s2)
    w = max(4, math.ceil(1.2 * k * height))
    # Clustered 3D flocks (clusters narrower than a column) need whole columns: the
    # second level widens the window, the third also looks two columns away.
    return _Plan(n, d, slabs, strips, s1, s2, ((1, w), (1, 3 * w), (2, 3 * w)))


def _sq_norm(parts: list[Array]) -> Array:
    """Squared norm of per-axis differences ``parts`` (one array per axis, same shapes).

    Summed by explicit adds in axis order, never by a reduction: XLA reduces a
    trailing axis of 3 in its own order (``(x0 + x2) + x1`` on CPU), which would
    make the two paths round 3D distances differently. Every distance here, dense and
    strip path alike, goes through this function, so equal pairs give equal bits.
    """
    out = parts[0] * parts[0]
    for p in parts[1:]:
        out = out + p * p
    return out


def _knn_rows(query: Array, rows: Array, points: Array, k: int) -> Array:
    """Indices ``(q, k)`` of the k nearest ``points (n, d)`` to ``query (q, d)``.

    ``rows (q,)`` are the query agents' own indices, excluded from their lists.
    """
    diff = query[:, None, :] - points[None, :, :]
    d2 = _sq_norm([diff[..., a] for a in range(points.shape[1])])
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


def _lower_bound(keys: Array, lo: Array, hi: Array, x: Array, iters: int) -> Array:
    """First position ``p`` in ``[lo, hi)`` with ``keys[p] >= x`` (``hi`` if none).

    ``keys (n,)`` is sorted within every ``[lo, hi)`` range; ``lo``, ``hi``, ``x`` share
    any shape. ``iters`` must be at least ``ceil(log2(max(hi - lo) + 1))``.
    """
    n = keys.shape[0]

    def body(_: int, bounds: tuple[Array, Array]) -> tuple[Array, Array]:
        lo, hi = bounds
        mid = (lo + hi) // 2
        less = keys[jnp.clip(mid, 0, n - 1)] < x
        active = lo < hi
        return jnp.where(active & less, mid + 1, lo), jnp.where(active & ~less, mid, hi)

    return jax.lax.fori_loop(0, iters, body, (lo, hi))[0]


@dataclass(frozen=True)
class _Strips:
    """The sorted layout of one flock (all arrays device arrays, ``n`` agents).

    ``xs (n,)`` x coordinates in strip order (strips in turn, each sorted by x),
    ``coords`` every axis's ``(n,)`` coordinates in that order (``coords[0] is xs``);
    ``order (n,)`` the agent at each strip-order position, ``where (n,)`` the inverse;
    ``slab (n,)``, ``strip (n,)`` each agent's slab and strip in its slab; ``lo (T,)``,
    ``hi (T,)`` each slab's least and greatest slab-axis coordinate; 3D only:
    ``ys (n,)`` y coordinates in (slab, y) order, ``ylo``, ``yhi (T, Q)`` per strip.
    """

    xs: Array
    coords: tuple[Array, ...]
    order: Array
    where: Array
    slab: Array
    strip: Array
    lo: Array
    hi: Array
    ys: Array | None
    ylo: Array | None
    yhi: Array | None


def _build(points: Array, plan: _Plan) -> _Strips:
    """Sort ``points (n, d)`` into ``plan``'s slabs and strips (two or three sorts)."""
    n, d = points.shape
    ids = jnp.arange(n, dtype=jnp.int32)
    axis = d - 1  # the slab axis: y in 2D, z in 3D
    zs, by_z = jax.lax.sort((points[:, axis], ids), num_keys=1, is_stable=True)
    starts = jnp.arange(plan.slabs) * plan.s1
    ends = jnp.minimum(starts + plan.s1, n)
    lo, hi = zs[starts], zs[ends - 1]
    slab_ranked = ids // plan.s1  # slab of the agent at each z rank
    if d == 2:
        strip_ranked = jnp.zeros_like(ids)
        ys = ylo = yhi = None
        col_ranked, col_ids = slab_ranked, by_z
    else:
        # Within each slab, rank by y: sort by (slab, y), slab order kept.
        _, ys, by_y = jax.lax.sort((slab_ranked, points[by_z, 1], by_z), num_keys=2, is_stable=True)
        strip_ranked = (ids - slab_ranked * plan.s1) // plan.s2
        col_ranked = slab_ranked * plan.strips + strip_ranked
        col_ids = by_y
        first = starts[:, None] + jnp.arange(plan.strips)[None, :] * plan.s2  # (T, Q)
        last = jnp.minimum(first + plan.s2, ends[:, None])
        empty = first >= last
        ylo = jnp.where(empty, jnp.inf, ys[jnp.clip(first, 0, n - 1)])
        yhi = jnp.where(empty, -jnp.inf, ys[jnp.clip(last - 1, 0, n - 1)])
    # Strips are contiguous in col_ranked order already: sorting by (strip, x) keeps
    # every strip at the same positions and orders it by x.
    _, xs, order = jax.lax.sort(
        (col_ranked, points[col_ids, 0], col_ids), num_keys=2, is_stable=True
    )
    where = jnp.zeros(n, jnp.int32).at[order].set(ids)
    slab = jnp.zeros(n, jnp.int32).at[col_ids].set(slab_ranked)
    strip = jnp.zeros(n, jnp.int32).at[col_ids].set(strip_ranked)
    coords = (xs, *(points[order, a] for a in range(1, d)))
    return _Strips(xs, coords, order, where, slab, strip, lo, hi, ys, ylo, yhi)


def _sq_gaps(gaps: dict[int, Array], d: int, zero: Array) -> Array:
    """Squared norm of per-axis gaps (missing axes: 0), shapes broadcast."""
    parts = [gaps.get(a, zero) for a in range(d)]
    shape = jnp.broadcast_shapes(*(jnp.shape(p) for p in parts))
    return _sq_norm([jnp.broadcast_to(p, shape) for p in parts])


def _perp(lo: Array, hi: Array, v: Array) -> Array:
    """Distance along one axis from ``v`` to the range ``[lo, hi]`` (0 inside)."""
    return jnp.maximum(jnp.maximum(lo - v, v - hi), 0)


@dataclass(frozen=True)
class _Windows:
    """The strips looked at for ``m`` agents: ``O`` strips each, ``(O, m)`` arrays.

    ``cs``, ``ce`` each strip's first and past-last strip-order position (empty where
    the strip does not exist), ``dperp`` the per-axis distances (the axes other than
    x) from the agent to each strip, ``me`` the index among the ``O`` of the agent's own
    strip, ``iters`` the binary search's steps over a strip, ``bounds`` the squared
    lower bounds ``(m,)`` on the distance to the agents of the slabs (3D: and strips)
    not looked at.
    """

    cs: Array
    ce: Array
    dperp: list[Array]
    me: int
    iters: int
    bounds: list[Array]


def _windows(points: Array, st: _Strips, plan: _Plan, rows: Array, h: int) -> _Windows:
    """The strips looked at for agents ``rows (m,)``: ``h`` slabs (3D: and strips in
    each) each way of the agent's own."""
    n, d = points.shape
    m = rows.shape[0]
    q = points[rows]  # (m, d)
    inf = jnp.asarray(jnp.inf, points.dtype)
    zero = jnp.zeros((), points.dtype)
    axis = d - 1  # the slab axis: y in 2D, z in 3D
    # Squared lower bounds on the distance to every agent not looked at; the least of
    # them must exceed the k-th distance. Each is a squared norm of per-axis gaps, each
    # gap no larger than the matching coordinate difference of every agent it covers,
    # summed like the distances themselves: float rounding is monotone, so the bound
    # holds for the float32 distances, not just for the exact ones.
    bounds: list[Array] = []
    t0 = st.slab[rows]
    below, above = t0 - h - 1, t0 + h + 1  # the nearest slabs not looked at
    gap = jnp.where(below >= 0, q[:, axis] - st.hi[jnp.clip(below, 0, None)], inf)
    bounds.append(_sq_gaps({axis: gap}, d, zero))
    top = jnp.clip(above, None, plan.slabs - 1)
    gap = jnp.where(above < plan.slabs, st.lo[top] - q[:, axis], inf)
    bounds.append(_sq_gaps({axis: gap}, d, zero))
    offs = jnp.arange(-h, h + 1)
    span = 2 * h + 1
    t = t0[None, :] + offs[:, None]  # (2h+1, m) slabs looked at
    t_ok = (t >= 0) & (t < plan.slabs)
    tc = jnp.clip(t, 0, plan.slabs - 1)
    s_start = tc * plan.s1
    s_end = jnp.minimum(s_start + plan.s1, n)
    dz = _perp(st.lo[tc], st.hi[tc], q[None, :, axis])  # (2h+1, m)
    if d == 2:
        cs, ce = s_start, jnp.where(t_ok, s_end, s_start)  # (O, m), O = 2h+1
        return _Windows(cs, ce, [dz], h, int(plan.s1).bit_length() + 1, bounds)
    # In each slab looked at, the strip holding the agent's y (its own in its own
    # slab), then h strips each way.
    qy = jnp.broadcast_to(q[None, :, 1], t.shape)
    p = _lower_bound(st.ys, s_start, s_end, qy, int(plan.s1).bit_length() + 1)
    count = -(-(s_end - s_start) // plan.s2)
    s_mid = jnp.clip((p - s_start) // plan.s2, 0, jnp.maximum(count - 1, 0))
    s_mid = s_mid.at[h].set(st.strip[rows])
    lo_strip, hi_strip = s_mid - h - 1, s_mid + h + 1  # the nearest strips skipped
    yhi = st.yhi[tc, jnp.clip(lo_strip, 0, plan.strips - 1)]
    ylo = st.ylo[tc, jnp.clip(hi_strip, 0, plan.strips - 1)]
    gap = jnp.where(t_ok & (lo_strip >= 0), qy - yhi, inf)
    bounds.append(jnp.min(_sq_gaps({1: gap, 2: dz}, d, zero), axis=0))
    gap = jnp.where(t_ok & (hi_strip < plan.strips), ylo - qy, inf)
    bounds.append(jnp.min(_sq_gaps({1: gap, 2: dz}, d, zero), axis=0))
    s = s_mid[:, None, :] + offs[None, :, None]  # (2h+1, 2h+1, m)
    ok = t_ok[:, None, :] & (s >= 0) & (s < plan.strips)
    sc = jnp.clip(s, 0, plan.strips - 1)
    first = jnp.minimum(s_start[:, None, :] + sc * plan.s2, s_end[:, None, :])
    last = jnp.minimum(first + plan.s2, s_end[:, None, :])
    cs = jnp.where(ok, first, 0).reshape(span * span, m)
    ce = jnp.where(ok, last, 0).reshape(span * span, m)
    tt = jnp.broadcast_to(tc[:, None, :], sc.shape)
    dy = _perp(st.ylo[tt, sc], st.yhi[tt, sc], q[None, None, :, 1])
    dperp = [dy.reshape(-1, m), jnp.broadcast_to(dz[:, None, :], sc.shape).reshape(-1, m)]
    return _Windows(cs, ce, dperp, h * span + h, int(plan.s2).bit_length() + 1, bounds)


def _pick_nearest(d2: Array, cand: Array, k: int, n: int) -> tuple[Array, Array]:
    """The ``k`` nearest of candidates ``cand (C, m)`` at squared distances ``d2 (C, m)``
    (``inf`` where invalid): ``(k, m)`` agents, nearest first, the least index among
    equals, and the k-th squared distance ``(m,)``."""
    inf = jnp.asarray(jnp.inf, d2.dtype)

    def pick(i: int, carry: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        # The i-th nearest: the least distance, the least index among equals.
        d2, picked, _ = carry
        dmin = jnp.min(d2, axis=0)
        j = jnp.min(jnp.where(d2 == dmin[None, :], cand, n), axis=0)
        return jnp.where(cand == j[None, :], inf, d2), picked.at[i].set(j), dmin

    # A loop, not k unrolled rounds: the same speed, a fraction of the compile time.
    m = d2.shape[1]
    init = (d2, jnp.zeros((k, m), jnp.int32), jnp.zeros((m,), d2.dtype))
    _, picked, dmin = jax.lax.fori_loop(0, k, pick, init)
    return picked, dmin


def _query(
    points: Array, st: _Strips, plan: _Plan, rows: Array, k: int, h: int, w: int
) -> tuple[Array, Array]:
    """k nearest of agents ``rows (m,)`` from their windows: ``(m, k)`` and exact ``(m,)``.

    ``h`` slabs (3D: and strips in each) each way, ``w`` agents each way of the agent's
    x in each of the ``O = (2h+1)^(d-1)`` strips looked at. Vectorised over the strips
    (arrays ``(O, m)``), so the program's size does not grow with ``h``.
    """
    n, d = points.shape
    m = rows.shape[0]
    q = points[rows]  # (m, d)
    qx = q[:, 0]
    inf = jnp.asarray(jnp.inf, points.dtype)
    win = _windows(points, st, plan, rows, h)
    cs, ce, bounds = win.cs, win.ce, win.bounds
    # Where the agent's x falls in each strip: a binary search (any insertion point
    # serves the bounds below), its own position in its own strip.
    ins = _lower_bound(st.xs, cs, ce, jnp.broadcast_to(qx, cs.shape), win.iters)
    ins = ins.at[win.me].set(st.where[rows])
    left, right = ins - w - 1, ins + w  # the first agents past either end of the window
    gap_l = jnp.where(left >= cs, qx - st.xs[jnp.clip(left, 0, n - 1)], inf)
    gap_r = jnp.where(right < ce, st.xs[jnp.clip(right, 0, n - 1)] - qx, inf)
    for g in (gap_l, gap_r):
        bounds.append(jnp.min(_sq_norm([g, *win.dperp]), axis=0))
    bound = jnp.min(jnp.stack(bounds), axis=0)
    # Candidates (C, m), C = O * 2w, agents as the leading axis: the reductions below
    # then run across rows of contiguous memory, several times faster on CPU.
    at = ins[:, None, :] + jnp.arange(-w, w)[None, :, None]  # (O, 2w, m)
    valid = (at >= cs[:, None, :]) & (at < ce[:, None, :])
    at = jnp.clip(at, 0, n - 1).reshape(-1, m)
    cand = st.order[at]
    valid = valid.reshape(-1, m) & (cand != rows[None, :])
    cand = jnp.where(valid, cand, n)
    # The same float32 operations per pair as _knn_rows (_sq_norm). Candidates'
    # coordinates are read in strip order, where every window is a contiguous run.
    d2 = _sq_norm([q[:, a][None, :] - st.coords[a][at] for a in range(d)])
    d2 = jnp.where(valid, d2, inf)
    picked, dmin = _pick_nearest(d2, cand, k, n)
    # A few ulps of margin on top: the bounds are summed like the distances, so this
    # only guards against a compiler fusing one of them differently.
    exact = dmin < bound * (1 - 1e-6)
    return picked.T, exact


def _redo_inexact(
    idx: Array, todo: Array, rows_per_pass: int, solve: Callable[[Array], tuple[Array, Array]]
) -> tuple[Array, Array]:
    """Recompute the agents flagged in ``todo (n,)``, ``rows_per_pass`` at a time.

    ``solve(rows (r,)) -> (idx (r, k), exact (r,))``. Returns the updated ``idx (n, k)``
    and which agents are still not exact. A while loop: its cost follows the number
    of flagged agents, and none flagged costs one check.
    """
    n = idx.shape[0]

    def body(carry: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        idx, todo, failed = carry
        rows = jnp.nonzero(todo, size=rows_per_pass, fill_value=n)[0]
        new, exact = solve(jnp.minimum(rows, n - 1))
        # Padding rows (index n) are dropped by the scatters.
        idx = idx.at[rows].set(new.astype(idx.dtype), mode="drop")
        todo = todo.at[rows].set(False, mode="drop")
        failed = failed.at[rows].set(~exact, mode="drop")
        return idx, todo, failed

    idx, _, failed = jax.lax.while_loop(
        lambda c: jnp.any(c[1]), body, (idx, todo, jnp.zeros_like(todo))
    )
    return idx, failed


def _block_rows(plan: _Plan, k: int) -> int:
    """Agents per first-level block: the largest power of two in 64 .. 2048 with at
    most :data:`CHUNK_ELEMENTS` (candidate, agent) pairs (64 if none is)."""
    h, w = plan.levels[0]
    candidates = (2 * h + 1) ** (plan.d - 1) * 2 * w
    chunk = 64
    while chunk < 2048 and 2 * chunk * candidates <= CHUNK_ELEMENTS:
        chunk *= 2
    return chunk


def _knn_strips(points: Array, k: int) -> Array:
    """Exact kNN ``(n, k)`` of one flock ``points (n, d)``, d in {2, 3}, by strips."""
    n, d = points.shape
    plan = _plan(n, d, k)
    st = _build(points, plan)
    h, w = plan.levels[0]
    # Every agent, a chunk at a time: the (candidates, agents) temporaries of a chunk
    # stay in cache (at 100,000 agents, one pass over all was three times slower).
    chunk = min(_block_rows(plan, k), n)
    chunks = -(-n // chunk)
    rows = jnp.minimum(jnp.arange(chunks * chunk, dtype=jnp.int32), n - 1)
    idx, exact = jax.lax.map(
        lambda r: _query(points, st, plan, r, k, h, w), rows.reshape(chunks, chunk)
    )
    idx, exact = idx.reshape(-1, k)[:n], exact.reshape(-1)[:n]
    failed = ~exact
    rows = max(1, min(n, max(128, n // FIX_FRACTION)))
    for h, w in plan.levels[1:]:
        idx, failed = _redo_inexact(
            idx, failed, rows, lambda r, h=h, w=w: _query(points, st, plan, r, k, h, w)
        )

    def brute(r: Array) -> tuple[Array, Array]:
        return _knn_rows(points[r], r, points, k), jnp.ones(r.shape, bool)

    idx, _ = _redo_inexact(idx, failed, min(BLOCK, n), brute)
    return idx


def _knn_one(points: Array, k: int) -> Array:
    n, d = points.shape
    if n <= DENSE_MAX:
        return _knn_rows(points, jnp.arange(n), points, k)
    if d not in (2, 3):
        return _knn_blocked(points, k)
    return _knn_strips(points, k)


def knn(pos: Array, k: int, rows: int = 0) -> Array:
    """Indices of each agent's k nearest other agents, nearest first.

    Args:
      pos: ``(B, n, d)`` positions [length].
      k: neighbourhood size, ``1 <= k <= n - 1``.
      rows: only each flock's first ``rows`` agents (0: all): ``knn(pos, k)[:, :rows]``,
        the same indices, searched for those agents alone in a small flock (a local view
        of ``controllers/perturb.py``, whose observer is row 0).
    Returns:
      ``(B, n, k)`` (``(B, rows, k)``) int32 agent indices; equidistant neighbours by
      lower index.
    """
    n = pos.shape[1]
    if not 1 <= k <= n - 1:
        raise ValueError(f"need 1 <= k <= n - 1 neighbours, got k={k} for n={n}")
    if rows and rows < n:
        if n > DENSE_MAX:
            return knn(pos, k)[:, :rows]
        first = jnp.arange(rows)
        return jax.vmap(lambda p: _knn_rows(p[:rows], first, p, k).astype(jnp.int32))(pos)
    if n <= DENSE_MAX:
        return jax.vmap(lambda p: _knn_one(p, k))(pos)
    # lax.map, not vmap: under vmap the while loops that redo failed agents would run
    # as long as the worst flock's, with every branch for every flock.
    return jax.lax.map(lambda p: _knn_one(p, k).astype(jnp.int32), pos)


def gather(x: Array, idx: Array) -> Array:
    """Per-agent neighbour values: ``x (B, n, ...)``, ``idx (B, n, k)`` -> ``(B, n, k, ...)``."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)
