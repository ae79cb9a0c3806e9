"""Flocking metrics on batches of closed-loop trajectories (NumPy/SciPy, outside the jitted core).

All trajectories are sampled at control steps: index ``k = 0`` is the initial state and
``k = 1..K`` are the states after each control step, so time is ``k * control_dt``.

Shapes used throughout:

* ``pos``, ``vel``: ``(B, K+1, n, d)`` agent positions [length] and velocities [length/time],
  ``d`` in {2, 3};
* ``pred_pos``: ``(B, K+1, P, d)`` predator positions, ``P`` in {0, 1} (more are accepted);
* ``obstacles``: ``(B, M, 6)`` rows ``[kind, cx, cy, p1, p2, theta]`` (2D only): kind 0 is a
  circle of radius ``p1``, kind 1 a rectangle with half sides ``p1, p2`` rotated by ``theta``
  (rad, counter-clockwise), kind -1 is padding and is ignored;
* ``target``: ``(B, d)`` (or ``(d,)``, shared by all runs).

Definitions (from the project spec):

* diameter ``D(p) = max_{i,j} |p_i - p_j|``;
* velocity convergence ``VC(v) = (1/n) sum_i |v_i - mean(v)|^2``;
* collisions are counted over the states ``k = 1..K`` only. A state has an inter-agent
  collision (IC) when some pair is strictly closer than ``dmin``, an obstacle collision (OC)
  when some agent's signed distance to an obstacle is below ``dmin`` (inside counts), a
  predator collision (PC) when some agent is closer than ``dpred_min`` to a predator.
  ``*_count`` is the number of (run, step) states with at least one collision of that type,
  ``*_rate = count / (B*K)``, and ``*_pair_events`` sums the colliding (agent, agent),
  (agent, obstacle) or (agent, predator) pairs over those states;
* fragmentation is the number of connected components of the graph joining agents strictly
  closer than ``r``;
* target arrival time is the first ``k * control_dt`` (``k = 0`` included) at which the
  centroid is within ``target_radius`` (``<=``) of the target.

Scaling: for ``n <= 256`` pairwise quantities are computed by NumPy broadcasting over chunks
of states. For larger ``n`` no ``n x n`` matrix is built, in memory or time: each state
lists its pairs closer than ``2 * dmin`` (``r`` too where components are evaluated) with a
``cKDTree``, which gives the collisions, the minimum distance (exactly, see
:func:`_pairwise_large`) and the fragmentation graph (scipy's connected components over
those pairs); the diameter is the farthest pair among the convex hull's vertices (rotating
calipers for 2D hulls of many vertices). At 100,000 agents a state costs about 0.07 s
(0.17 s with the nearest-neighbour query used before), the diameter and components 0.1 s
more. In that regime the diameter and component curves may be subsampled in time (see
``curve_stride`` of :func:`compute_metrics`); collisions and minimum distances are always
evaluated at every state. Metrics run on the host, never inside the jitted control
loop: the pair statistics chunk by chunk in a thread beside the loop
(:class:`PairwiseStream`, as :func:`neuroflock.api.simulate` does), the rest once the
run is done (:func:`neuroflock.api.trajectory_metrics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from neuroflock.core import geometry

__all__ = [
    "Metrics",
    "PairwiseStream",
    "components",
    "compute_metrics",
    "diameter",
    "final_stats",
    "pairwise_stats",
    "velocity_convergence",
]

# Above this many agents pairwise work switches from dense broadcasting to scipy.spatial.
_BRUTE_FORCE_MAX_AGENTS = 256
# Working-set budget (bytes) for one chunk of broadcast arrays; keeps peak memory bounded
# independently of B*K.
_CHUNK_BYTES = 8 * 2**20
# For large n, the auto curve stride aims for about this many evaluated states per run.
_LARGE_N_CURVE_POINTS = 100

SummaryValue = float | int | None


def final_stats(values: np.ndarray) -> tuple[float, float]:
    """Mean and population standard deviation (``ddof=0``) over runs.

    Args:
        values: ``(B,)`` one value per run (any shape is flattened).

    Returns:
        ``(mean, sd)`` as Python floats; NaN entries propagate.
    """
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 0:
        raise ValueError("final_stats needs at least one value")
    return float(arr.mean()), float(arr.std(ddof=0))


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
    if n <= _BRUTE_FORCE_MAX_AGENTS:
        out = np.empty(flat.shape[0])
        for sl in _chunks(flat.shape[0], n * n * max(d, 1)):
            out[sl] = np.sqrt(_pairwise_sq_dists(flat[sl]).max(axis=(-1, -2), initial=0.0))
    else:
        out = np.array([_diameter_hull(p) for p in flat])
    return out.reshape(lead)


def velocity_convergence(vel: np.ndarray) -> np.ndarray:
    """Velocity convergence ``(1/n) sum_i |v_i - mean(v)|^2`` of each state.

    Args:
        vel: ``(..., n, d)`` velocities [length/time].

    Returns:
        ``(...)`` values [length^2/time^2].
    """
    vel = np.asarray(vel, dtype=np.float64)
    if vel.ndim < 2:
        raise ValueError(f"velocity_convergence expects vel of shape (..., n, d), got {vel.shape}")
    dev = vel - vel.mean(axis=-2, keepdims=True)
    return (dev * dev).sum(axis=-1).mean(axis=-1)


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
    if pos.shape[0] <= _BRUTE_FORCE_MAX_AGENTS:
        n = pos.shape[0]
        iu, ju = np.triu_indices(n, 1)
        close = _pairwise_sq_dists(pos[None])[:, iu, ju] < r * r
        return int(_components_dense(close, n)[0])
    return _components_tree(cKDTree(pos), pos, r)


@dataclass(frozen=True)
class Metrics:
    """Metrics of a batch of closed-loop trajectories.

    Scalars follow the module docstring. Min distances and target fields are ``None`` where
    the feature is absent (or, for ``target_arrival_time_mean``, no run arrived). SDs are
    population SDs (``ddof=0``) over runs.

    Attributes:
        curves: arrays over control steps: ``diameter`` and ``vc`` ``(B, K+1)`` with
            ``diameter_mean``, ``diameter_sd``, ``vc_mean``, ``vc_sd`` ``(K+1,)``;
            ``components`` ``(B, K+1)`` (float, NaN at steps not evaluated when subsampled)
            with ``components_mean`` ``(K+1,)``; ``time`` ``(K+1,)`` = ``k * control_dt``.
            NaN marks diameter/component steps skipped by ``curve_stride``; their mean/sd
            are NaN there too.
        per_run: ``(B,)`` arrays: ``final_diameter``, ``final_vc``, ``components_final``,
            ``min_distance`` (inf if ``n < 2``), ``ic_count``, ``arrival_time`` (NaN if never
            or no target).
    """

    runs: int
    control_steps: int
    agents: int
    dim: int
    curve_stride: int
    final_diameter_mean: float
    final_diameter_sd: float
    final_vc_mean: float
    final_vc_sd: float
    ic_count: int
    ic_rate: float
    ic_pair_events: int
    oc_count: int
    oc_rate: float
    oc_pair_events: int
    pc_count: int
    pc_rate: float
    pc_pair_events: int
    min_distance: float | None
    min_obstacle_distance: float | None
    min_predator_distance: float | None
    components_final_mean: float
    components_final_sd: float
    target_arrived_fraction: float | None
    target_arrival_time_mean: float | None
    curves: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    per_run: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    extra: dict[str, float] = field(default_factory=dict)
    """A scenario's own metrics (``Scenario.metrics``), by name; summarised beside the rest."""

    def summary(self) -> dict[str, SummaryValue]:
        """All scalar fields as a JSON-serialisable dict (plain ints/floats, NaN -> None)."""
        out: dict[str, SummaryValue] = {}
        for f in dataclasses.fields(self):
            if f.name in ("curves", "per_run", "extra"):
                continue
            out[f.name] = _plain(getattr(self, f.name))
        for name, value in self.extra.items():
            out.setdefault(name, _plain(value))
        return out


def compute_metrics(
    pos: np.ndarray,
    vel: np.ndarray,
    *,
    pred_pos: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    target: np.ndarray | None = None,
    dmin: float = 2.0,
    dpred_min: float = 4.0,
    r: float = 8.4,
    target_radius: float = 5.0,
    control_dt: float = 0.3,
    curve_stride: int | None = None,
    pairwise: dict[str, np.ndarray] | None = None,
) -> Metrics:
    """Compute all flocking metrics of a batch of trajectories.

    Args:
        pos: ``(B, K+1, n, d)`` agent positions [length], ``K >= 1``, ``d`` in {2, 3}.
        vel: ``(B, K+1, n, d)`` agent velocities [length/time].
        pred_pos: ``(B, K+1, P, d)`` predator positions or None (same as ``P = 0``).
        obstacles: ``(B, M, 6)`` obstacle rows (2D only) or None (same as ``M = 0``).
        target: ``(B, d)`` or ``(d,)`` target positions, or None.
        dmin: inter-agent and agent-obstacle safety distance [length].
        dpred_min: agent-predator safety distance [length].
        r: fragmentation (connection) radius [length].
        target_radius: arrival distance of the centroid to the target [length].
        control_dt: time per control step [time].
        curve_stride: evaluate the diameter and component curves every ``curve_stride``
            steps (the final state is always evaluated). None: 1 for ``n <= 256``, else
            ``ceil((K+1) / 100)`` so a large flock costs about 100 hull/graph evaluations per
            run. Collisions and min distances are always evaluated at every state.
        pairwise: the per-state pair statistics of ``pos`` already computed by
            :func:`pairwise_stats` (with this ``curve_stride``, e.g. chunk by chunk while
            the run went on: :class:`PairwiseStream`); None computes them here.

    Returns:
        :class:`Metrics`.

    Raises:
        ValueError: on wrong ndim, mismatched shapes, non-finite values or bad parameters.
    """
    pos, vel, pred_pos, obstacles, target = _validate(
        pos, vel, pred_pos, obstacles, target, dmin, dpred_min, r, target_radius, control_dt
    )
    B, T, n, d = pos.shape
    K = T - 1
    curve_stride, curve_steps = curve_plan(T, n, curve_stride)

    # Pairwise agent quantities, one value per (run, step).
    if pairwise is None:
        pw = pairwise_stats(pos, dmin, r, curve_steps)
    else:
        pw = {k: np.array(v) for k, v in pairwise.items()}
        if any(v.shape != (B, T) for v in pw.values()):
            raise ValueError(f"pairwise stats must be ({B}, {T}) per key")
    if n > _BRUTE_FORCE_MAX_AGENTS:
        _exact_min_fallback(pos, pw["min_d"])
    diam, comps = pw["diameter"], pw["components"]
    after = slice(1, None)  # collisions exclude the initial state k = 0

    ic_pairs = pw["ic_pairs"][:, after]
    ic_states = ic_pairs > 0
    min_d_run = pw["min_d"][:, after].min(axis=1)

    # Obstacles: (B, T) per-state pair counts and minima over agents and real obstacles.
    oc_count = oc_pairs_total = 0
    min_obs: float | None = None
    if obstacles is not None and np.any(obstacles[..., 0] >= 0):
        oc_pairs, obs_min = _obstacle_stats(pos[:, after], obstacles, dmin)
        oc_count = int((oc_pairs > 0).sum())
        oc_pairs_total = int(oc_pairs.sum())
        min_obs = float(obs_min.min())

    pc_count = pc_pairs_total = 0
    min_pred: float | None = None
    if pred_pos is not None and pred_pos.shape[2] > 0:
        pc_pairs, pred_min = _predator_stats(pos[:, after], pred_pos[:, after], dpred_min)
        pc_count = int((pc_pairs > 0).sum())
        pc_pairs_total = int(pc_pairs.sum())
        min_pred = float(pred_min.min())

    vc = velocity_convergence(vel)
    time = np.arange(T) * float(control_dt)

    arrival = np.full(B, np.nan)
    arrived_fraction: float | None = None
    arrival_mean: float | None = None
    if target is not None:
        centroid = pos.mean(axis=2)
        dist = np.linalg.norm(centroid - target[:, None, :], axis=-1)
        within = dist <= target_radius
        hit = within.any(axis=1)
        # argmax gives the first True index; only meaningful where some step arrived.
        arrival[hit] = time[within.argmax(axis=1)[hit]]
        arrived_fraction = float(hit.mean())
        arrival_mean = float(arrival[hit].mean()) if hit.any() else None

    fd_mean, fd_sd = final_stats(diam[:, -1])
    fvc_mean, fvc_sd = final_stats(vc[:, -1])
    cf_mean, cf_sd = final_stats(comps[:, -1])
    min_d_all = float(min_d_run.min())

    curves = {
        "time": time,
        "diameter": diam,
        "diameter_mean": _nan_stat(diam, np.mean),
        "diameter_sd": _nan_stat(diam, np.std),
        "vc": vc,
        "vc_mean": vc.mean(axis=0),
        "vc_sd": vc.std(axis=0, ddof=0),
        "components": comps,
        "components_mean": _nan_stat(comps, np.mean),
    }
    per_run = {
        "final_diameter": diam[:, -1].copy(),
        "final_vc": vc[:, -1].copy(),
        "components_final": comps[:, -1].copy(),
        "min_distance": min_d_run,
        "ic_count": ic_states.sum(axis=1),
        "arrival_time": arrival,
    }
    states = B * K
    return Metrics(
        runs=B,
        control_steps=K,
        agents=n,
        dim=d,
        curve_stride=curve_stride,
        final_diameter_mean=fd_mean,
        final_diameter_sd=fd_sd,
        final_vc_mean=fvc_mean,
        final_vc_sd=fvc_sd,
        ic_count=int(ic_states.sum()),
        ic_rate=float(ic_states.sum() / states),
        ic_pair_events=int(ic_pairs.sum()),
        oc_count=oc_count,
        oc_rate=float(oc_count / states),
        oc_pair_events=oc_pairs_total,
        pc_count=pc_count,
        pc_rate=float(pc_count / states),
        pc_pair_events=pc_pairs_total,
        min_distance=min_d_all if math.isfinite(min_d_all) else None,
        min_obstacle_distance=min_obs,
        min_predator_distance=min_pred,
        components_final_mean=cf_mean,
        components_final_sd=cf_sd,
        target_arrived_fraction=arrived_fraction,
        target_arrival_time_mean=arrival_mean,
        curves=curves,
        per_run=per_run,
    )


def curve_plan(states: int, agents: int, curve_stride: int | None) -> tuple[int, np.ndarray]:
    """The curve stride (see :func:`compute_metrics`) and the ``(states,)`` bool mask of
    the states whose diameter and components are evaluated (the last always)."""
    large = agents > _BRUTE_FORCE_MAX_AGENTS
    if curve_stride is None:
        curve_stride = max(1, math.ceil(states / _LARGE_N_CURVE_POINTS)) if large else 1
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
    state has no pair within ``2 dmin``; :func:`compute_metrics` completes it)."""
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape[2] > _BRUTE_FORCE_MAX_AGENTS:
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


def _validate(
    pos: np.ndarray,
    vel: np.ndarray,
    pred_pos: np.ndarray | None,
    obstacles: np.ndarray | None,
    target: np.ndarray | None,
    dmin: float,
    dpred_min: float,
    r: float,
    target_radius: float,
    control_dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    if pos.ndim != 4:
        raise ValueError(f"pos must have shape (B, K+1, n, d), got ndim {pos.ndim} {pos.shape}")
    B, T, n, d = pos.shape
    if d not in (2, 3):
        raise ValueError(f"pos must have d = 2 or 3 spatial dims, got shape {pos.shape}")
    if B < 1 or n < 1:
        raise ValueError(f"pos needs at least one run and one agent, got shape {pos.shape}")
    if T < 2:
        raise ValueError(f"pos needs K >= 1 control steps (K+1 >= 2 states), got shape {pos.shape}")
    if vel.shape != pos.shape:
        raise ValueError(f"vel shape {vel.shape} does not match pos shape {pos.shape}")
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        raise ValueError("pos and vel must be finite")

    if pred_pos is not None:
        pred_pos = np.asarray(pred_pos, dtype=np.float64)
        if pred_pos.ndim != 4 or pred_pos.shape[:2] != (B, T) or pred_pos.shape[3] != d:
            raise ValueError(
                f"pred_pos must have shape (B, K+1, P, d) = ({B}, {T}, P, {d}), "
                f"got {pred_pos.shape}"
            )
        if not np.isfinite(pred_pos).all():
            raise ValueError("pred_pos must be finite")

    if obstacles is not None:
        obstacles = np.asarray(obstacles, dtype=np.float64)
        if obstacles.ndim != 3 or obstacles.shape[0] != B or obstacles.shape[2] != 6:
            raise ValueError(
                f"obstacles must have shape (B, M, 6) = ({B}, M, 6), got {obstacles.shape}"
            )
        if obstacles.shape[1] > 0:
            kinds = obstacles[..., 0]
            if not np.isin(kinds, (-1.0, 0.0, 1.0)).all():
                raise ValueError("obstacle kind must be -1 (padding), 0 (circle) or 1 (rectangle)")
            real = kinds >= 0
            if real.any() and d != 2:
                raise ValueError(f"obstacles are 2D only, but pos has d = {d}")
            if not np.isfinite(obstacles[real]).all():
                raise ValueError("obstacle rows must be finite")

    if target is not None:
        target = np.asarray(target, dtype=np.float64)
        if target.shape == (d,):
            target = np.broadcast_to(target, (B, d))
        if target.shape != (B, d):
            raise ValueError(f"target must have shape (B, d) = ({B}, {d}), got {target.shape}")

    for name, value in (
        ("dmin", dmin),
        ("dpred_min", dpred_min),
        ("r", r),
        ("target_radius", target_radius),
        ("control_dt", control_dt),
    ):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
    return pos, vel, pred_pos, obstacles, target


def _chunks(num: int, per_item: int) -> list[slice]:
    """Slices over ``num`` items so each chunk's ``per_item`` float64 values fit the budget."""
    step = max(1, _CHUNK_BYTES // (8 * max(per_item, 1)))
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
        for sl in _chunks(S, 3 * n * n):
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
    for sl in _chunks(m, m * (d + 1)):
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
    pair list at 100,000 agents): :func:`_exact_min_fallback`, called by
    :func:`compute_metrics` once every state is in.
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


def _exact_min_fallback(pos: np.ndarray, min_d: np.ndarray) -> None:
    """For a run none of whose states ``k >= 1`` has a pair within ``2 dmin`` (its
    :func:`_pairwise_large` minimum is ``inf`` throughout), fill ``min_d`` ``(B, T)`` in
    place with the exact nearest-neighbour distance of every state."""
    B, T, n, _ = pos.shape
    for b in range(B):
        if n >= 2 and not np.isfinite(min_d[b, 1:]).any():
            for k in range(1, T):
                dd, _ = cKDTree(pos[b, k]).query(pos[b, k], k=2, workers=-1)
                min_d[b, k] = dd[:, 1].min()


def _obstacle_distances(pos: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Signed distance of agents to obstacle boundaries (:func:`geometry.signed_distance`).

    Args:
        pos: ``(..., n, 2)`` agent positions [length].
        obstacles: ``(..., M, 6)`` rows ``[kind, cx, cy, p1, p2, theta]`` (leading dims
            broadcast against ``pos``'s).

    Returns:
        ``(..., n, M)`` distances [length]: positive outside, negative inside, ``+inf`` for
        padding rows (kind -1).
    """
    return geometry.signed_distance(pos, obstacles, xp=np, pad=np.inf)


def _obstacle_stats(
    pos: np.ndarray, obstacles: np.ndarray, dmin: float
) -> tuple[np.ndarray, np.ndarray]:
    """``pos (B, T, n, 2)``, ``obstacles (B, M, 6)`` -> colliding pair counts and min distance.

    Returns ``(B, T)`` int counts of (agent, obstacle) pairs with signed distance ``< dmin``
    and ``(B, T)`` minimum signed distance over agents and real obstacles.
    """
    B, T, n, _ = pos.shape
    real = obstacles[..., 0] >= 0
    # Drop columns that are padding in every run so padding-heavy batches stay cheap.
    obstacles = obstacles[:, real.any(axis=0)]
    M = obstacles.shape[1]
    counts = np.zeros((B, T), dtype=np.int64)
    mins = np.full((B, T), np.inf)
    for b in range(B):
        for sl in _chunks(T, 8 * n * M):
            dist = _obstacle_distances(pos[b, sl], obstacles[b][None])
            counts[b, sl] = (dist < dmin).sum(axis=(-1, -2))
            mins[b, sl] = dist.min(axis=(-1, -2))
    return counts, mins


def _predator_stats(
    pos: np.ndarray, pred: np.ndarray, dpred_min: float
) -> tuple[np.ndarray, np.ndarray]:
    """``pos (B, T, n, d)``, ``pred (B, T, P, d)`` -> ``(B, T)`` close-pair counts and minima."""
    B, T, n, _ = pos.shape
    P = pred.shape[2]
    counts = np.zeros((B, T), dtype=np.int64)
    mins = np.full((B, T), np.inf)
    for b in range(B):
        for sl in _chunks(T, 2 * n * P):
            diff = pos[b, sl, :, None, :] - pred[b, sl, None, :, :]
            dist = np.sqrt((diff * diff).sum(axis=-1))  # (t, n, P)
            counts[b, sl] = (dist < dpred_min).sum(axis=(-1, -2))
            mins[b, sl] = dist.min(axis=(-1, -2))
    return counts, mins


def _nan_stat(values: np.ndarray, fn: Callable[..., np.ndarray]) -> np.ndarray:
    """Per-step mean/sd over runs of a ``(B, T)`` curve; steps skipped (NaN) stay NaN."""
    out = np.full(values.shape[1], np.nan)
    ok = ~np.isnan(values).any(axis=0)
    if ok.any():
        out[ok] = fn(values[:, ok], axis=0)
    return out


def _plain(value: object) -> SummaryValue:
    """Convert NumPy scalars to plain Python numbers and non-finite floats to None."""
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, int | np.integer):
        return int(value)
    as_float = float(value)  # type: ignore[arg-type]
    return as_float if math.isfinite(as_float) else None
