"""Large flocks (issue #18): the strip kNN and the large-n metrics against brute force.

The kNN cases use 3,000 agents, above ``DENSE_MAX``, so the strip path runs as it does
at 100,000 agents (same code, smaller strips); the metrics cases use 20,000 agents
against a blocked brute force (rows in blocks, ``O(block * n)`` memory).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

import neuroflock.spatial.neighbors as nb
from neuroflock.spatial import metrics, pairs

N = 3000
knn5 = jax.jit(nb.knn, static_argnums=1)


def brute_knn(pos: np.ndarray, k: int) -> np.ndarray:
    """``(n, k)`` k nearest by float32 squared distance, ties to the lower index.

    The squared distance is summed in axis order, as the package does, so equal
    pairs round alike and the comparison can be exact.
    """
    p = pos.astype(np.float32)
    out = np.empty((p.shape[0], k), np.int64)
    for lo in range(0, p.shape[0], 500):
        diff = p[lo : lo + 500, None, :] - p[None, :, :]
        d2 = diff[..., 0] * diff[..., 0]
        for a in range(1, p.shape[1]):
            d2 = d2 + diff[..., a] * diff[..., a]
        rows = np.arange(lo, min(lo + 500, p.shape[0]))
        d2[rows - lo, rows] = np.inf
        out[rows] = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return out


def flock(layout: str, d: int, rng: np.random.Generator) -> np.ndarray:
    """``(N, d)`` float32 positions of one test layout."""
    if layout == "uniform":
        side = 30 * math.sqrt(N / 30)  # the package's initial density
        pts = rng.uniform(-side / 2, side / 2, (N, d))
    elif layout == "clustered":
        # Tight clusters far apart plus stragglers: dense columns and isolated agents,
        # the cases the first level cannot vouch for.
        centres = rng.uniform(-600, 600, (60, d))
        pts = centres[rng.integers(0, 60, N - 100)] + rng.normal(0, 1.5, (N - 100, d))
        pts = np.concatenate([pts, rng.uniform(-2000, 2000, (100, d))])
    elif layout == "same_cell":
        # Groups of agents at one point (zero distances, exact ties) among others.
        base = rng.uniform(-150, 150, (N // 10, d))
        pts = np.concatenate([np.repeat(base[:100], 8, axis=0), base[100:]])
        pts = np.concatenate([pts, rng.uniform(-150, 150, (N - pts.shape[0], d))])
    else:  # lattice: many equal distances, the lower index must win
        side = math.ceil(N ** (1 / d))
        grid = np.stack(np.meshgrid(*[np.arange(side)] * d, indexing="ij"), -1).reshape(-1, d)
        pts = 2.5 * grid[:N]
    return rng.permutation(pts).astype(np.float32)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("layout", ["uniform", "clustered", "same_cell", "lattice"])
def test_strip_knn_equals_brute_force(layout: str, d: int) -> None:
    rng = np.random.default_rng(18 + d)
    pts = flock(layout, d, rng)
    got = np.asarray(knn5(jnp.asarray(pts[None]), 5))[0]
    np.testing.assert_array_equal(got, brute_knn(pts, 5))


def test_strip_knn_levels_are_exercised() -> None:
    """The clustered layout needs the wider levels and the brute-force rows (else the
    equality test above would not cover them)."""
    pts = jnp.asarray(flock("clustered", 2, np.random.default_rng(20)))
    plan = nb._plan(N, 2, 5)

    @jax.jit
    def exact(p: jax.Array) -> list[jax.Array]:
        """Agents vouched for after each level (cumulative)."""
        st = nb._build(p, plan)
        done, out = jnp.zeros(N, bool), []
        for h, w in plan.levels:
            done = done | nb._query(p, st, plan, jnp.arange(N), 5, h, w)[1]
            out.append(done)
        return out

    failing = [int(np.sum(~np.asarray(x))) for x in exact(pts)]
    assert len(failing) == 3  # 2D: the first window, twice it, then more strips
    # Every level leaves some agents to the next, and serves some: the last leaves
    # stragglers to brute force.
    assert all(a > b > 0 for a, b in itertools.pairwise(failing)), failing


def test_strip_knn_batches_and_large_k() -> None:
    """Two flocks at once (lax.map) and k = 24 (DMPC's sensing slots)."""
    rng = np.random.default_rng(3)
    pts = np.stack([flock("uniform", 2, rng), flock("clustered", 2, rng)])
    got = np.asarray(jax.jit(nb.knn, static_argnums=1)(jnp.asarray(pts), 24))
    for b in range(2):
        np.testing.assert_array_equal(got[b], brute_knn(pts[b], 24))


def brute_stats(p: np.ndarray, dmin: float, r: float) -> dict[str, float]:
    """Diameter, minimum distance, pairs closer than dmin and components (pairs < r) of
    ``p (n, d)`` from all n (n - 1) / 2 pair distances, 2,000 rows at a time (each
    row against the rows after it; ``cdist``, a code path of its own)."""
    n = p.shape[0]
    diam, mind, close = 0.0, math.inf, 0
    rows, cols = [], []
    for lo in range(0, n - 1, 2000):
        hi = min(lo + 2000, n)
        dist = cdist(p[lo:hi], p[lo:])  # (rows, n - lo), column c is agent lo + c
        i, j = np.triu_indices(hi - lo, 1)  # pairs within the block, each once
        inner, rest = dist[i, j], dist[:, hi - lo :]  # and the block against later rows
        diam = max(diam, float(inner.max(initial=0.0)), float(rest.max(initial=0.0)))
        mind = min(mind, float(inner.min(initial=math.inf)), float(rest.min(initial=math.inf)))
        close += int((inner < dmin).sum()) + int((rest < dmin).sum())
        a, b = np.nonzero(rest < r)
        rows += [i[inner < r] + lo, a + lo]
        cols += [j[inner < r] + lo, b + hi]
    e = (np.concatenate(rows), np.concatenate(cols))
    graph = coo_matrix((np.ones(e[0].size, np.int8), e), shape=(n, n))
    comps = connected_components(graph, directed=False, return_labels=False)
    return {"diameter": diam, "min_distance": mind, "pairs": close, "components": comps}


def metric_flock(d: int, rng: np.random.Generator) -> np.ndarray:
    """20,000 agents: uniform with some close pairs and some fragments; in 2D a ring
    around them so the hull has thousands of vertices (the rotating calipers)."""
    n = 20_000
    if d == 2:
        inner = rng.uniform(-1, 1, (n - 3000, 2)) * 330
        angle = rng.uniform(0, 2 * np.pi, 3000)
        ring = 520 * np.stack([np.cos(angle), np.sin(angle)], -1)
        return np.concatenate([inner, ring])
    return rng.uniform(-1, 1, (n, 3)) * 75


@pytest.mark.parametrize("d", [2, 3])
def test_large_metrics_equal_brute_force(d: int) -> None:
    rng = np.random.default_rng(d)
    dmin, r = 2.0, 6.0
    states = np.stack([metric_flock(d, rng), metric_flock(d, rng)])  # k = 0, 1
    # Run 2: a lattice with spacing 2.5 dmin, no pair within 2 dmin: the exact
    # nearest-neighbour fallback for the minimum distance.
    side = math.ceil(20_000 ** (1 / d))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * d, indexing="ij"), -1).reshape(-1, d)
    lattice = 5.0 * grid[:20_000] + rng.uniform(0, 0.1, (20_000, d))
    pos = np.stack([states, np.stack([lattice, lattice + 1.0])])
    m = metrics.compute_metrics(
        pos, np.zeros_like(pos), settings=metrics.MetricSettings(dmin=dmin, r=r, curve_stride=1)
    )
    refs = [brute_stats(pos[b, 1], dmin, r) for b in range(2)]  # final states
    for b, ref in enumerate(refs):
        assert m.per_run["final_diameter"][b] == pytest.approx(ref["diameter"], rel=1e-12)
        assert m.per_run["min_distance"][b] == pytest.approx(ref["min_distance"], rel=1e-12)
        assert m.per_run["components_final"][b] == ref["components"]
        assert m.per_run["ic_count"][b] == int(ref["pairs"] > 0)  # collisions count k >= 1
    assert refs[0]["pairs"] > 0 and m.ic_pair_events == refs[0]["pairs"]
    # The same states where no curve is wanted: pairs within 2 dmin only.
    bare = pairs._pairwise_large(pos[:, 1:], dmin, r, np.array([False]))
    np.testing.assert_array_equal(bare["ic_pairs"][:, 0], [ref["pairs"] for ref in refs])
    assert bare["min_d"][0, 0] == pytest.approx(refs[0]["min_distance"], rel=1e-12)
    assert refs[0]["components"] > 1  # fragments: the graph is really tested


def test_polygon_diameter_equals_all_pairs() -> None:
    rng = np.random.default_rng(5)
    for m in (3, 4, 5, 17, 400):
        angle = np.sort(rng.uniform(0, 2 * np.pi, m))
        radius = rng.uniform(1, 3, 2)
        v = np.stack([radius[0] * np.cos(angle), radius[1] * np.sin(angle)], -1)  # an ellipse
        want = pairs._max_pair_distance(v)
        assert pairs._polygon_diameter(v) == pytest.approx(want, rel=1e-12)
