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

Scaling: for ``n <= 256`` pairwise quantities are computed by NumPy broadcasting over
chunks of states. For larger ``n`` no ``n x n`` matrix is built, in memory or time: each
state lists its pairs closer than ``2 * dmin`` (``r`` too where components are
evaluated) with a ``cKDTree``, which gives the collisions, the minimum distance
(exactly, see :func:`neuroflock.spatial.pairs.pairwise_stats`) and the fragmentation
graph (scipy's connected components over those pairs); the diameter is the farthest pair
among the convex hull's vertices (rotating calipers for 2D hulls of many vertices). At
100,000 agents a state costs about 0.07 s (0.17 s with the nearest-neighbour query used
before), the diameter and components 0.1 s more. In that regime the diameter and
component curves may be subsampled in time (see ``curve_stride`` of
:class:`MetricSettings`); collisions and minimum distances are always evaluated at every
state. Metrics run on the host, never inside the jitted control loop: the pair
statistics chunk by chunk in a thread beside the loop (:class:`PairwiseStream`, as
:func:`neuroflock.api.simulate` does), the rest once the run is done
(:func:`neuroflock.api.trajectory_metrics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from neuroflock.core import geometry
from neuroflock.spatial.pairs import (
    BRUTE_FORCE_MAX_AGENTS,
    PairwiseStream,
    chunks,
    complete_min_distances,
    component_labels,
    components,
    curve_plan,
    diameter,
    pairwise_stats,
)

__all__ = [
    "MetricSettings",
    "Metrics",
    "PairwiseStream",
    "component_labels",
    "components",
    "compute_metrics",
    "curve_plan",
    "diameter",
    "final_stats",
    "pairwise_stats",
    "velocity_convergence",
]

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
            out[f.name] = _json_number(getattr(self, f.name))
        for name, value in self.extra.items():
            out.setdefault(name, _json_number(value))
        return out


@dataclass(frozen=True)
class MetricSettings:
    """The thresholds and the curve plan of :func:`compute_metrics` (lengths in the
    positions' units, time in time units).

    Attributes:
        dmin: inter-agent and agent-obstacle safety distance [length].
        dpred_min: agent-predator safety distance [length].
        r: fragmentation (connection) radius [length].
        target_radius: arrival distance of the centroid to the target [length].
        control_dt: time per control step [time].
        curve_stride: evaluate the diameter and component curves every ``curve_stride``
            steps (the final state is always evaluated). None: 1 for ``n <= 256``, else
            ``ceil((K+1) / 100)`` so a large flock costs about 100 hull/graph evaluations
            per run. Collisions and min distances are always evaluated at every state.
    """

    dmin: float = 2.0
    dpred_min: float = 4.0
    r: float = 8.4
    target_radius: float = 5.0
    control_dt: float = 0.3
    curve_stride: int | None = None


def compute_metrics(
    pos: np.ndarray,
    vel: np.ndarray,
    *,
    pred_pos: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    target: np.ndarray | None = None,
    settings: MetricSettings = MetricSettings(),
    pairwise: dict[str, np.ndarray] | None = None,
) -> Metrics:
    """Compute all flocking metrics of a batch of trajectories.

    Args:
        pos: ``(B, K+1, n, d)`` agent positions [length], ``K >= 1``, ``d`` in {2, 3}.
        vel: ``(B, K+1, n, d)`` agent velocities [length/time].
        pred_pos: ``(B, K+1, P, d)`` predator positions or None (same as ``P = 0``).
        obstacles: ``(B, M, 6)`` obstacle rows (2D only) or None (same as ``M = 0``).
        target: ``(B, d)`` or ``(d,)`` target positions, or None.
        settings: the thresholds and the curve stride (:class:`MetricSettings`).
        pairwise: the per-state pair statistics of ``pos`` already computed by
            :func:`pairwise_stats` (with this ``curve_stride``, e.g. chunk by chunk while
            the run went on: :class:`PairwiseStream`); None computes them here.

    Returns:
        :class:`Metrics`.

    Raises:
        ValueError: on wrong ndim, mismatched shapes, non-finite values or bad parameters.
    """
    s = settings
    pos, vel = _validate_trajectory(pos, vel)
    pred_pos, obstacles, target = _validate_world(pos.shape, pred_pos, obstacles, target)
    _validate_settings(s)
    B, T, n, d = pos.shape
    curve_stride, curve_steps = curve_plan(T, n, s.curve_stride)

    # Pairwise agent quantities, one value per (run, step).
    if pairwise is None:
        pw = pairwise_stats(pos, s.dmin, s.r, curve_steps)
    else:
        pw = {k: np.array(v) for k, v in pairwise.items()}
        if any(v.shape != (B, T) for v in pw.values()):
            raise ValueError(f"pairwise stats must be ({B}, {T}) per key")
    if n > BRUTE_FORCE_MAX_AGENTS:
        complete_min_distances(pos, pw["min_d"])
    after = slice(1, None)  # collisions exclude the initial state k = 0
    ic_pairs = pw["ic_pairs"][:, after]
    min_d_run = pw["min_d"][:, after].min(axis=1)
    vc = velocity_convergence(vel)
    time = np.arange(T) * float(s.control_dt)
    arrival, arrived_fraction, arrival_mean = _arrival(pos, target, s.target_radius, time)
    curves, per_run = _curves_and_runs(pw, vc, time, min_d_run, ic_pairs > 0, arrival)
    fd_mean, fd_sd = final_stats(pw["diameter"][:, -1])
    fvc_mean, fvc_sd = final_stats(vc[:, -1])
    cf_mean, cf_sd = final_stats(pw["components"][:, -1])
    min_d_all = float(min_d_run.min())
    states = B * (T - 1)
    ic_states = ic_pairs > 0
    return Metrics(
        runs=B,
        control_steps=T - 1,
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
        **_world_collisions(pos[:, after], pred_pos, obstacles, s, states),
        min_distance=min_d_all if math.isfinite(min_d_all) else None,
        components_final_mean=cf_mean,
        components_final_sd=cf_sd,
        target_arrived_fraction=arrived_fraction,
        target_arrival_time_mean=arrival_mean,
        curves=curves,
        per_run=per_run,
    )


def _world_collisions(
    pos: np.ndarray,
    pred_pos: np.ndarray | None,
    obstacles: np.ndarray | None,
    s: MetricSettings,
    states: int,
) -> dict[str, float | int | None]:
    """The obstacle and predator fields of :class:`Metrics` (``oc_*``, ``pc_*``, their
    minimum distances) from the states ``k >= 1`` ``pos (B, K, n, d)``; ``states = B K``."""
    out: dict[str, float | int | None] = {}
    oc_count = oc_pairs_total = 0
    min_obs: float | None = None
    if obstacles is not None and np.any(obstacles[..., 0] >= 0):
        oc_pairs, obs_min = _obstacle_stats(pos, obstacles, s.dmin)
        oc_count = int((oc_pairs > 0).sum())
        oc_pairs_total = int(oc_pairs.sum())
        min_obs = float(obs_min.min())
    pc_count = pc_pairs_total = 0
    min_pred: float | None = None
    if pred_pos is not None and pred_pos.shape[2] > 0:
        pc_pairs, pred_min = _predator_stats(pos, pred_pos[:, 1:], s.dpred_min)
        pc_count = int((pc_pairs > 0).sum())
        pc_pairs_total = int(pc_pairs.sum())
        min_pred = float(pred_min.min())
    out.update(oc_count=oc_count, oc_rate=float(oc_count / states), oc_pair_events=oc_pairs_total)
    out.update(pc_count=pc_count, pc_rate=float(pc_count / states), pc_pair_events=pc_pairs_total)
    out.update(min_obstacle_distance=min_obs, min_predator_distance=min_pred)
    return out


def _arrival(
    pos: np.ndarray, target: np.ndarray | None, radius: float, time: np.ndarray
) -> tuple[np.ndarray, float | None, float | None]:
    """Each run's first time ``(B,)`` its centroid is within ``radius`` of ``target`` (NaN:
    never, or no target), the fraction of runs that arrived and their mean arrival time
    (None without a target; the mean None too when no run arrived)."""
    arrival = np.full(pos.shape[0], np.nan)
    if target is None:
        return arrival, None, None
    centroid = pos.mean(axis=2)
    dist = np.linalg.norm(centroid - target[:, None, :], axis=-1)
    within = dist <= radius
    hit = within.any(axis=1)
    # argmax gives the first True index; only meaningful where some step arrived.
    arrival[hit] = time[within.argmax(axis=1)[hit]]
    return arrival, float(hit.mean()), (float(arrival[hit].mean()) if hit.any() else None)


def _curves_and_runs(
    pw: dict[str, np.ndarray],
    vc: np.ndarray,
    time: np.ndarray,
    min_d_run: np.ndarray,
    ic_states: np.ndarray,
    arrival: np.ndarray,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """:attr:`Metrics.curves` and :attr:`Metrics.per_run` from the pair statistics
    ``pw``, the velocity convergence ``vc (B, K+1)`` and the per-run values."""
    diam, comps = pw["diameter"], pw["components"]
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
    return curves, per_run


def _validate_trajectory(pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``pos`` and ``vel`` as float64 ``(B, K+1, n, d)``, or ValueError."""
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
    return pos, vel


def _validate_world(
    shape: tuple[int, ...],
    pred_pos: np.ndarray | None,
    obstacles: np.ndarray | None,
    target: np.ndarray | None,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The predator, obstacles and target as float64 arrays that fit a trajectory of
    ``shape = (B, K+1, n, d)`` (the target broadcast to ``(B, d)``), or ValueError."""
    B, T, _, d = shape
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

    return pred_pos, obstacles, target


def _validate_settings(s: MetricSettings) -> None:
    """ValueError unless every threshold of ``s`` is finite and non-negative."""
    for name, value in (
        ("dmin", s.dmin),
        ("dpred_min", s.dpred_min),
        ("r", s.r),
        ("target_radius", s.target_radius),
        ("control_dt", s.control_dt),
    ):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")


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
        for sl in chunks(T, 8 * n * M):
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
        for sl in chunks(T, 2 * n * P):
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


def _json_number(value: object) -> SummaryValue:
    """Convert NumPy scalars to plain Python numbers and non-finite floats to None."""
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, int | np.integer):
        return int(value)
    as_float = float(value)  # type: ignore[arg-type]
    return as_float if math.isfinite(as_float) else None
