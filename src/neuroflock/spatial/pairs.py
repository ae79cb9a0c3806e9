"""Pair statistics of flock states: diameter, minimum distance, close pairs, components.

The pair part of the flocking metrics (:mod:`neuroflock.spatial.metrics`, whose module
docstring gives the definitions and the scaling): for ``n <= 256`` pairwise quantities
are computed by NumPy broadcasting over chunks of states; for larger ``n`` each state
lists its pairs closer than ``2 * dmin`` (``r`` too where components are evaluated) with
a ``cKDTree``, and the diameter is the farthest pair among the convex hull's vertices.
:class:`PairwiseStream` counts them chunk by chunk in a thread beside the control loop.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

BRUTE_FORCE_MAX_AGENTS = 256
"""Above this many agents pairwise work switches from dense broadcasting to scipy.spatial."""
CHUNK_BYTES = 8 * 2**20
"""Working-set budget (bytes) for one chunk of broadcast arrays; keeps peak memory
bounded independently of B*K."""
LARGE_N_CURVE_POINTS = 100
"""For large n, the auto curve stride aims for about this many evaluated states per run."""


def diameter(pos: np.ndarray) -> np.ndarray:
    """Flock diameter ``max_{i,j} |p_i - p_j|`` of each state.

    Args:
        pos: ``(..., n, d)`` positions [length].

    Returns:
        ``(...)`` diameters [length] (0 for ``n <= 1``).
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim < 2:
        raise ValueError(f"diameter expects pos of shape (..., n, d), got {pos.shape}")
    lead = pos.shape[:-2]
    n, d = pos.shape[-2:]
    flat = pos.reshape(-1, n, d)
    if n <= BRUTE_FORCE_MAX_AGENTS:
        out = np.empty(flat.shape[0])
        for sl in chunks(flat.shape[0], n * n * max(d, 1)):
            out[sl] = np.sqrt(_pairwise_sq_dists(flat[sl]).max(axis=(-1, -2), initial=0.0))
    else:
        out = np.array([_diameter_hull(p) for p in flat])
    return out.reshape(lead)


def components(pos: np.ndarray, r: float) -> int:
    """Number of connected components of the graph joining agents strictly closer than ``r``.

    Args:
        pos: ``(n, d)`` positions of one state [length].
        r: connection radius [length].

    Returns:
        Number of components (0 for ``n == 0``).
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 2:
        raise ValueError(f"components expects pos of shape (n, d), got {pos.shape}")
    if pos.shape[0] == 0:
        return 0
    if pos.shape[0] <= BRUTE_FORCE_MAX_AGENTS:
        n = pos.shape[0]
        iu, ju = np.triu_indices(n, 1)
        close = _pairwise_sq_dists(pos[None])[:, iu, ju] < r * r
        return int(_components_dense(close, n)[0])
    return _components_tree(cKDTree(pos), pos, r)


def curve_plan(states: int, agents: int, curve_stride: int | None) -> tuple[int, np.ndarray]:
    """The curve stride (see :class:`neuroflock.spatial.metrics.MetricSettings`) and the
    ``(states,)`` bool mask of the states whose diameter and components are evaluated
    (the last always)."""
    large = agents > BRUTE_FORCE_MAX_AGENTS
    if curve_stride is None:
        curve_stride = max(1, math.ceil(states / LARGE_N_CURVE_POINTS)) if large else 1
    elif int(curve_stride) != curve_stride or curve_stride < 1:
        raise ValueError(f"curve_stride must be a positive integer, got {curve_stride!r}")
    curve_stride = int(curve_stride)
    curve_steps = np.zeros(states, dtype=bool)
    curve_steps[::curve_stride] = True
    curve_steps[-1] = True
    return curve_stride, curve_steps


def pairwise_stats(
    pos: np.ndarray, dmin: float, r: float, curve_steps: np.ndarray
) -> dict[str, np.ndarray]:
    """Per-state pair statistics of ``pos`` ``(B, T, n, d)``: ``diameter``, ``min_d``,
    ``ic_pairs``, ``components``, each ``(B, T)``; diameter and components NaN where
    ``curve_steps`` ``(T,)`` is False. Each state's values depend on that state alone,
    so states may be taken in any chunks (for large ``n``, ``min_d`` is ``inf`` where a
    state has no pair within ``2 dmin``; :func:`complete_min_distances` completes it)."""
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape[2] > BRUTE_FORCE_MAX_AGENTS:
        return _pairwise_large(pos, dmin, r, curve_steps)
    pw = _pairwise_small(pos, dmin, r)
    if not curve_steps.all():
        pw["diameter"][:, ~curve_steps] = np.nan
        pw["components"][:, ~curve_steps] = np.nan
    return pw


class PairwiseStream:
    """:func:`pairwise_stats` of a run's control states as the run produces them, in a
    worker thread (NumPy and SciPy release the GIL for the heavy parts): while the
    controller computes the next chunk, the last one's pairs are counted, so a large
    flock's metrics cost little wall time beyond its simulation.

    ``add(k, pos)`` takes the states ``k..k+m-1`` ``(B, m, n, d)`` in order;
    :meth:`result` waits and returns the ``(B, T)`` arrays for ``T`` states.
    """

    def __init__(self, states: int, agents: int, dmin: float, r: float) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.states = states
        self.curve_stride, self.curve_steps = curve_plan(states, agents, None)
        self.dmin, self.r = dmin, r
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="metrics")
        self._parts: list = []
        self._next = 0

    def add(self, first: int, pos: np.ndarray) -> None:
        if first != self._next:
            raise ValueError(f"states must come in order: expected {self._next}, got {first}")
        m = pos.shape[1]
        self._next += m
        mask = self.curve_steps[first : first + m]
        pos = np.array(pos)  # the caller's buffer may be reused
        self._parts.append(self._pool.submit(pairwise_stats, pos, self.dmin, self.r, mask))

    def result(self) -> dict[str, np.ndarray] | None:
        """The stats of every state, or None if the run did not give all ``states``."""
        try:
            parts = [f.result() for f in self._parts]
        finally:
            self._pool.shutdown(wait=True)
        if self._next != self.states:
            return None
        return {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}


def chunks(num: int, per_item: int) -> list[slice]:
    """Slices over ``num`` items so each chunk's ``per_item`` float64 values fit the budget."""
    step = max(1, CHUNK_BYTES // (8 * max(per_item, 1)))
    return [slice(i, min(i + step, num)) for i in range(0, num, step)]


def _pairwise_sq_dists(p: np.ndarray) -> np.ndarray:
    """``(S, n, d) -> (S, n, n)`` squared distances, accumulated per axis to avoid (S,n,n,d)."""
    out = np.zeros(p.shape[:-1] + p.shape[-2:-1])
    for a in range(p.shape[-1]):
        x = p[..., a]
        diff = x[..., :, None] - x[..., None, :]
        out += diff * diff
    return out


def _components_dense(close: np.ndarray, n: int) -> np.ndarray:
    """Components of S graphs given as upper-triangle edge masks -> ``(S,)`` counts.

    Args:
        close: ``(S, n*(n-1)/2)`` bool, edge flags in ``np.triu_indices(n, 1)`` order.
        n: number of nodes per graph.

    The S graphs are stacked as one block-diagonal sparse graph so a single csgraph call
    labels them all (much faster than per-state calls or iterative label propagation);
    components never cross blocks, so counting distinct labels per block is exact.
    """
    S = close.shape[0]
    iu, ju = np.triu_indices(n, 1)
    s, e = np.nonzero(close)
    offset = s * n
    graph = coo_matrix(
        (np.ones(s.size, dtype=np.int8), (offset + iu[e], offset + ju[e])), shape=(S * n, S * n)
    )
    _, labels = connected_components(graph, directed=False, return_labels=True)
    ordered = np.sort(labels.reshape(S, n), axis=1)
    return 1 + (np.diff(ordered, axis=1) != 0).sum(axis=1)


def _pairwise_small(pos: np.ndarray, dmin: float, r: float) -> dict[str, np.ndarray]:
    """Dense per-state pairwise stats for small ``n``; all outputs ``(B, T)``."""
    B, T, n, d = pos.shape
    flat = pos.reshape(B * T, n, d)
    S = flat.shape[0]
    diam = np.zeros(S)
    min_d = np.full(S, np.inf)
    ic = np.zeros(S, dtype=np.int64)
    comps = np.ones(S)
    if n >= 2:
        iu, ju = np.triu_indices(n, 1)
        # Several (S, n, n)-sized temporaries live at once (distances, pair copy, masks).
        for sl in chunks(S, 3 * n * n):
            pairs = _pairwise_sq_dists(flat[sl])[:, iu, ju]
            diam[sl] = np.sqrt(pairs.max(axis=-1))
            min_d[sl] = np.sqrt(pairs.min(axis=-1))
            ic[sl] = (pairs < dmin * dmin).sum(axis=-1)
            comps[sl] = _components_dense(pairs < r * r, n)
    shape = (B, T)
    return {
        "diameter": diam.reshape(shape),
        "min_d": min_d.reshape(shape),
        "ic_pairs": ic.reshape(shape),
        "components": comps.reshape(shape),
    }


def _pairs_within(tree: cKDTree, p: np.ndarray, radius: float) -> np.ndarray:
    """``(E, 2)`` index pairs strictly closer than ``radius`` (query_pairs is inclusive)."""
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if pairs.shape[0] == 0:
        return pairs
    dist = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=-1)
    return pairs[dist < radius]


def _graph_within(tree: cKDTree, p: np.ndarray, r: float) -> coo_matrix:
    """The ``(n, n)`` sparse graph joining the agents of ``p`` strictly closer than ``r``."""
    n = p.shape[0]
    pairs = _pairs_within(tree, p, r)
    return coo_matrix(
        (np.ones(pairs.shape[0], dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    )


def _components_tree(tree: cKDTree, p: np.ndarray, r: float) -> int:
    return int(connected_components(_graph_within(tree, p, r), directed=False, return_labels=False))


def component_labels(pos: np.ndarray, r: float) -> np.ndarray:
    """Component of each agent in the graph of :func:`components` (agents joined when
    strictly closer than ``r``).

    Args:
        pos: ``(n, d)`` positions of one state [length], ``n >= 1``.
        r: connection radius [length].

    Returns:
        ``(n,)`` int labels ``0 .. c - 1``, ``c`` the number of components.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[0] == 0:
        raise ValueError(f"component_labels expects pos of shape (n, d), n >= 1, got {pos.shape}")
    graph = _graph_within(cKDTree(pos), pos, r)
    return connected_components(graph, directed=False, return_labels=True)[1]


def _max_pair_distance(p: np.ndarray) -> float:
    """Brute-force ``max |p_i - p_j|`` over ``(m, d)`` points, chunked over rows."""
    m, d = p.shape
    best = 0.0
    for sl in chunks(m, m * (d + 1)):
        diff = p[sl, None, :] - p[None, :, :]
        best = max(best, float((diff * diff).sum(axis=-1).max()))
    return math.sqrt(best)


def _polygon_diameter(v: np.ndarray) -> float:
    """Diameter of a convex polygon ``v (m, 2)`` (vertices counter-clockwise), O(m).

    Rotating calipers: for each edge, the vertex farthest from its line advances
    monotonically around the polygon, and the farthest pair is among the (edge end,
    far vertex) pairs met on the way.
    """
    m = v.shape[0]
    if m <= 3:
        return _max_pair_distance(v)

    def area(i: int, j: int) -> float:
        """Twice the area of (v_i, v_{i+1}, v_j): v_j's distance from edge i's line."""
        a, b, c = v[i], v[(i + 1) % m], v[j % m]
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    best, j = 0.0, 1
    for i in range(m):
        while area(i, j + 1) > area(i, j):
            j += 1
        for a in (v[i], v[(i + 1) % m]):
            diff = a - v[j % m]
            best = max(best, float(diff @ diff))
    return math.sqrt(best)


# Above this many hull vertices the 2D diameter uses rotating calipers (O(m)) instead of
# the all-pairs search among the vertices (O(m^2), faster for the usual few hundred).
_CALIPERS_MIN_VERTICES = 2000


def _diameter_hull(p: np.ndarray) -> float:
    """Diameter of ``(n, d)`` points: the farthest pair lies on the convex hull."""
    n, d = p.shape
    if n < 2:
        return 0.0
    if d == 1:
        return float(p.max() - p.min())
    candidates = p
    if n > d + 1:
        try:
            hull = ConvexHull(p)
        except (QhullError, ValueError):
            # Degenerate (collinear/coplanar) sets have no full-dimensional hull.
            return _max_pair_distance(p)
        # 2D hull vertices come counter-clockwise; a ring-shaped flock has them all.
        if d == 2 and hull.vertices.size > _CALIPERS_MIN_VERTICES:
            return _polygon_diameter(p[hull.vertices])
        candidates = p[hull.vertices]
    return _max_pair_distance(candidates)


def _state_pairs(tree: cKDTree, p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(E, 2)`` within ``radius`` (inclusive) of one state and their distances ``(E,)``."""
    pairs = tree.query_pairs(radius, output_type="ndarray")
    diff = p[pairs[:, 0]] - p[pairs[:, 1]]
    return pairs, np.sqrt((diff * diff).sum(axis=-1))


def _pairwise_large(
    pos: np.ndarray, dmin: float, r: float, curve_steps: np.ndarray
) -> dict[str, np.ndarray]:
    """Per-state pairwise stats via cKDTree for large ``n``; all outputs ``(B, T)``.

    Diameter and components are evaluated only where ``curve_steps`` (``(T,)`` bool) is set
    and are NaN elsewhere.

    Every state lists only its pairs closer than ``reach = 2 * dmin`` (and ``r`` where the
    components are wanted): with a safety distance, few pairs are that close, so this
    is O(n) pairs, not O(n^2). Collisions (pairs < ``dmin``) and the fragmentation graph
    (pairs < ``r``) come from these lists. A state's minimum distance is exact where it
    has a listed pair and ``inf`` (meaning: at least ``reach``) where it has none; only the
    minimum over a run's states ``k >= 1`` is used, and that is exact whenever one of them
    has a pair. A run none of whose states has one falls back to an exact nearest
    neighbour query at every state (what every state cost before: about 2.5 times the
    pair list at 100,000 agents): :func:`complete_min_distances`, called by
    :func:`neuroflock.spatial.metrics.compute_metrics` once every state is in.
    """
    B, T, n, _ = pos.shape
    diam = np.full((B, T), np.nan)
    comps = np.full((B, T), np.nan)
    min_d = np.full((B, T), np.inf)
    ic = np.zeros((B, T), dtype=np.int64)
    reach = 2.0 * dmin
    for b in range(B):
        for k in range(T):
            p = pos[b, k]
            tree = cKDTree(p)
            wide = max(reach, r) if curve_steps[k] else reach
            pairs, dist = _state_pairs(tree, p, wide)
            if dist.size:  # every pair up to `wide` is listed, so the least is the minimum
                min_d[b, k] = dist.min()
            ic[b, k] = int((dist < dmin).sum())
            if curve_steps[k]:
                diam[b, k] = _diameter_hull(p)
                edges = pairs[dist < r]
                graph = coo_matrix(
                    (np.ones(edges.shape[0], dtype=np.int8), (edges[:, 0], edges[:, 1])),
                    shape=(n, n),
                )
                comps[b, k] = connected_components(graph, directed=False, return_labels=False)
    return {"diameter": diam, "min_d": min_d, "ic_pairs": ic, "components": comps}


def complete_min_distances(pos: np.ndarray, min_d: np.ndarray) -> None:
    """For a run none of whose states ``k >= 1`` has a pair within ``2 dmin`` (its
    :func:`_pairwise_large` minimum is ``inf`` throughout), fill ``min_d`` ``(B, T)`` in
    place with the exact nearest-neighbour distance of every state."""
    B, T, n, _ = pos.shape
    for b in range(B):
        if n >= 2 and not np.isfinite(min_d[b, 1:]).any():
            for k in range(1, T):
                dd, _ = cKDTree(pos[b, k]).query(pos[b, k], k=2, workers=-1)
                min_d[b, k] = dd[:, 1].min()
