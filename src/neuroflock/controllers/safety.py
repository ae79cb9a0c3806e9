"""A minimally invasive safety filter around any controller (issue #28, docs/safety.md).

Each agent replaces its nominal acceleration by (nearly) the closest one in the
2-norm that keeps a discrete-time barrier of every pair, obstacle and (best effort)
predator constraint non-negative, using only what it senses: the positions and
velocities of the agents within its sensing radius, the obstacles, the predator.

The barrier is built on each agent's **braking segment**: the straight path its
position sweeps when it brakes with the law :func:`braking_acc` (full ``amax``
against its velocity, and a last control step that stops it exactly), held for
``eta`` steps of the semi-implicit Euler plant. Its length :func:`braking_distance`
is exact for that plant. For a pair,

.. math:: h_{ij} = \\operatorname{dist}(\\mathrm{Seg}_i, \\mathrm{Seg}_j) - D_s,
   \\qquad D_s = d_{min} + \\delta,

and for an obstacle O, :math:`h_{iO} = \\operatorname{dist}(\\mathrm{Seg}_i, O) - D_s`.
Braking keeps every segment inside the previous one, so it keeps every barrier from
decreasing, for all constraints at once: that is the fallback, always feasible.
Each control step the pair's gap is split at its middle along the separating axis
``e`` of the two segments; agent i asks that its positions after each substep and
its next braking segment stay on its side, ``D_s / 2`` (plus half the allowed
decrease) from the middle. If both agents keep their halves, the pair's distance at
every substep is at least ``D_s`` and its next barrier at least ``(1 - gamma) h``.
The argument, its assumptions (sensing radius, slots) and the predator's weaker,
best-effort constraint are in ``docs/safety.md``.

The per-agent problem is solved with a fixed number of accelerated dual projected
gradient iterations on constraints linearised at the nominal acceleration (exact
for the positions, first order for the braking term), then **checked exactly**: the
candidates (the nominal, the QP's answer, points on the way from it to braking, and
braking itself; fleeing from the predator when there is one) are evaluated with the
true nonlinear constraints through the plant, and the closest candidate that
satisfies them all wins. So the guarantee never rests on the solver's accuracy.

Every agent's nominal is checked first in one fused pass (:func:`_screen`); only the
agents whose nominal fails are solved (:func:`_vsolve`). Both hold vectors as tuples
of per-axis arrays, so that XLA fuses them into a few loops (docs/safety.md, Speed).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.neighbors import knn
from neuroflock.core.state import Array, FlockState, bound_norm

COUNT_KEYS: tuple[str, ...] = (
    "agent_steps",
    "modified_steps",
    "delta_acc_sum",
    "braking_steps",
    "infeasible_steps",
    "uncertified_steps",
)
"""Per-flock sums the filter keeps in its carry (see :func:`safety_summary`)."""

Controller = Any
"""Any controller of the protocol (``controllers.base``, which imports this module)."""
Params = Any
Carry = Any

_BIG = 1e6
"""Value of a constraint slot that holds nothing (masked): far on the safe side."""
_TINY = 1e-12
_ROUND = 1e-4
"""Tolerance of the exact check (float32 round-off; the margin delta absorbs it)."""

SAFETY_SLOTS = {2: 12, 3: 24}
"""Neighbour slots of ``safety.neighbors = 0`` by dimension: a formed 3D flock holds more
than 12 agents within an agent's reach (basic3d-set: 18% of agent-steps uncertified
with 12, none with 24; docs/safety.md)."""

SAFETY_SEP = "@"
"""``NAME@FILTER`` flies a controller behind a safety filter (``reynolds@cbf``,
``dnc:MODEL@cbf``); ``+`` stays the ensemble's."""


@dataclass(frozen=True)
class CBFFilter:
    """Static parameters of the filter (hashable: a jit static argument).

    Lengths in the positions' units, times in time units.
    """

    dim: int
    dt: float
    eta: int
    vmax: float
    amax: float
    dmin: float
    dpred_min: float
    margin: float
    gamma: float
    neighbors: int
    iterations: int
    obstacles: bool
    predator: bool
    pred_vmax: float
    pred_amax: float
    pred_headway: float
    pred_gamma: float

    @property
    def hold(self) -> float:
        """Duration of one control step, ``eta * dt``."""
        return self.eta * self.dt

    @property
    def reach_max(self) -> float:
        """Farthest any point of an agent's next braking segment lies from where it is now."""
        return self.hold * self.vmax + float(braking_distance(self.vmax, self, np))

    @property
    def sensing_radius(self) -> float:
        """Pairs farther apart than this cannot violate the barrier within one step."""
        return self.dmin + self.margin + 2.0 * self.reach_max


def braking_acc(vel: Array, f: CBFFilter) -> Array:
    """The braking law ``(..., d)``: ``amax`` against ``vel``, or exactly what stops it."""
    return -bound_norm(vel / f.hold, f.amax)


def braking_distance(speed: Any, f: CBFFilter, xp: Any = jnp) -> Any:
    """Length of the braking segment from ``speed`` (exact for the discrete plant).

    While the speed s at a control step exceeds ``T amax`` (T = eta dt) the law brakes
    at ``amax``: the step moves ``dt (eta s - u eta (eta + 1) / 2)`` with ``u = dt amax``
    and leaves ``s - T amax``; the last step (``r <= T amax``) brakes at ``r / T`` and
    moves ``dt r (eta - 1) / 2``. The sum is continuous in s, and from any state on the
    way the remaining distance is the same formula (the segment shrinks into itself).
    """
    s = xp.maximum(xp.asarray(speed, xp.float32 if xp is jnp else xp.float64), 0.0)
    ta = f.hold * f.amax
    u = f.dt * f.amax
    e = f.eta
    full = xp.maximum(xp.ceil(s / ta) - 1.0, 0.0)
    r = s - full * ta
    dist = e * full * s - e * ta * full * (full - 1.0) / 2.0 - full * u * e * (e + 1) / 2.0
    return f.dt * (dist + r * (e - 1) / 2.0)


def _substeps(f: CBFFilter, p: Array, v: Array, a: Array) -> tuple[Array, Array]:
    """The plant's ``eta`` substeps from ``(p, v)`` under ``a`` (``(d,)`` each).

    The operations of :func:`neuroflock.plants.point_mass.point_mass_substeps`
    unrolled (a loop of 3 tiny steps costs more as a loop than its body on CPU).
    Returns the positions after each substep ``(eta, d)`` and the final velocity.
    """
    a = bound_norm(a, f.amax)
    ps = []
    for _ in range(f.eta):
        v = bound_norm(v + f.dt * a, f.vmax)
        p = p + f.dt * v
        ps.append(p)
    return jnp.stack(ps), v


def _unit(x: Array, fallback: Array) -> tuple[Array, Array]:
    """``x / |x|`` over the last axis (``fallback`` where ``|x|`` is ~0) and ``|x|``."""
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    ok = sq > _TINY
    norm = jnp.sqrt(jnp.where(ok, sq, 1.0))
    return jnp.where(ok, x / norm, fallback), jnp.where(ok, norm, 0.0)[..., 0]


def _closest_params(a: Array, b: Array, c: Array, e: Array, f: Array) -> tuple[Array, Array]:
    """The parameters ``(s, t)`` in [0, 1] of the closest points of two segments from
    their dot products (``a = d1.d1, e = d2.d2, b = d1.d2, c = d1.r, f = d2.r``, ``r =
    p1 - p2``); shared by :func:`_segment_points` and :func:`_vsegment_points`.
    Degenerate segments (points) are handled and every divisor is made safe by ``max``,
    not ``where(cond, x, 1)``: XLA may read a condition at its boundary differently in
    two kernels (one contracting ``x*x + y*y`` to an FMA), and ``max`` leaves no branch to
    disagree on; in the branch taken the divisor is the value itself."""
    eps = 1e-10
    a_ok, e_ok = a > eps, e > eps
    sa = jnp.maximum(a, eps)  # = a wherever a_ok, the only place it is used
    se = jnp.maximum(e, eps)
    denom = a * e - b * b
    # Non-parallel: the general formula. Nearly parallel (either reading of the guard):
    # any s in [0, 1] gives a closest pair after the clamps below, to within the angle
    # times the length.
    thresh = eps * a * e + _TINY
    s_gen = jnp.where(denom > thresh, (b * f - c * e) / jnp.maximum(denom, thresh), 0.0)
    s_gen = jnp.clip(s_gen, 0.0, 1.0)
    t_gen = (b * s_gen + f) / se
    s_gen = jnp.where(t_gen < 0.0, jnp.clip(-c / sa, 0.0, 1.0), s_gen)
    s_gen = jnp.where(t_gen > 1.0, jnp.clip((b - c) / sa, 0.0, 1.0), s_gen)
    t_gen = jnp.clip(t_gen, 0.0, 1.0)
    s = jnp.where(a_ok, jnp.where(e_ok, s_gen, jnp.clip(-c / sa, 0.0, 1.0)), 0.0)
    t = jnp.where(e_ok, jnp.where(a_ok, t_gen, jnp.clip(f / se, 0.0, 1.0)), 0.0)
    return s, t


def _segment_points(p1: Array, d1: Array, p2: Array, d2: Array) -> tuple[Array, Array]:
    """Closest points of segments ``p1 + s d1`` and ``p2 + t d2`` (s, t in [0, 1]).

    Shapes broadcast over leading axes, vectors on the last. Degenerate segments
    (points) are handled; every branch is computed with safe denominators.
    """
    r = p1 - p2
    a = jnp.sum(d1 * d1, -1)
    e = jnp.sum(d2 * d2, -1)
    f = jnp.sum(d2 * r, -1)
    c = jnp.sum(d1 * r, -1)
    b = jnp.sum(d1 * d2, -1)
    s, t = _closest_params(a, b, c, e, f)
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


def _seg_low(e: Array, p: Array, d: Array) -> Array:
    """``min`` of ``e . q`` over the segment ``p + s d``: its extent along ``-e``."""
    return jnp.sum(e * p, -1) + jnp.minimum(jnp.sum(e * d, -1), 0.0)


def _seg_high(e: Array, p: Array, d: Array) -> Array:
    return jnp.sum(e * p, -1) + jnp.maximum(jnp.sum(e * d, -1), 0.0)


def _segment_vec(vel: Array, f: CBFFilter) -> Array:
    """Braking segment as a vector ``(..., d)``: ``S(|v|) v / |v|`` (0 at rest)."""
    sq = jnp.sum(vel * vel, -1, keepdims=True)
    ok = sq > _TINY
    speed = jnp.sqrt(jnp.where(ok, sq, 1.0))
    return jnp.where(ok, vel * (braking_distance(speed, f) / speed), 0.0)


def _rect_axes(obs: Array) -> tuple[Array, Array]:
    th = obs[..., 5]
    u1 = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    u2 = jnp.stack([-jnp.sin(th), jnp.cos(th)], -1)
    return u1, u2


def _obstacle_witness(p: Array, seg: Array, obs: Array) -> tuple[Array, Array]:
    """Separating axis ``e (M, 2)`` and support ``max_{o in O} e . o`` ``(M,)`` per obstacle.

    ``e`` points from the obstacle's closest point to the segment's: for a segment
    outside the obstacle, the gap along ``e`` equals their distance.
    """
    kind, c = obs[:, 0], obs[:, 1:3]
    p1, p2 = obs[:, 3], obs[:, 4]
    # Circle: the closest point of the segment to the centre.
    q_c, _ = _segment_points(p[None], seg[None], c, jnp.zeros_like(c))
    e_c, _ = _unit(q_c - c, jnp.array([1.0, 0.0]))
    supp_c = jnp.sum(e_c * c, -1) + p1
    # Rectangle: the closest pair between the segment and one of its four edges.
    u1, u2 = _rect_axes(obs)
    h1, h2 = p1[:, None] * u1, p2[:, None] * u2
    corners = jnp.stack([c + h1 + h2, c - h1 + h2, c - h1 - h2, c + h1 - h2], 1)  # (M, 4, 2)
    edges = jnp.roll(corners, -1, axis=1) - corners
    qs, qo = _segment_points(p[None, None], seg[None, None], corners, edges)
    d2 = jnp.sum((qs - qo) ** 2, -1)
    k = jnp.argmin(d2, axis=1)
    qs = jnp.take_along_axis(qs, k[:, None, None], 1)[:, 0]
    qo = jnp.take_along_axis(qo, k[:, None, None], 1)[:, 0]
    e_r, _ = _unit(qs - qo, u1)
    supp_r = (
        jnp.sum(e_r * c, -1)
        + p1 * jnp.abs(jnp.sum(e_r * u1, -1))
        + p2 * jnp.abs(jnp.sum(e_r * u2, -1))
    )
    rect = (kind > 0.5)[:, None]
    return jnp.where(rect, e_r, e_c), jnp.where(rect[:, 0], supp_r, supp_c)


def _agent_filter(
    f: CBFFilter,
    p: Array,
    v: Array,
    a_nom: Array,
    npos: Array,
    nvel: Array,
    nmask: Array,
    obstacles: Array,
    ppos: Array,
    pvel: Array,
    check_only: bool = False,
) -> tuple[Array, Array]:
    """One agent's filtered acceleration ``(d,)`` and its flags ``(4,)``.

    The per-agent statement of the filter, vmapped over agents: the reference that
    :func:`_screen` and :func:`_vsolve` (the same arithmetic on per-axis arrays, what
    :func:`filter_accelerations` runs) are tested against.

    Args:
      p, v, a_nom: the agent's position, velocity and nominal acceleration ``(d,)``.
      npos, nvel, nmask: its sensed neighbours ``(K, d)``, ``(K, d)``, ``(K,)``.
      obstacles: ``(M, 6)`` (M may be 0).
      ppos, pvel: the predator ``(P, d)`` (P = 0 or 1).
      check_only: only check the nominal: return ``(a_nom bounded, ok)``.
    Returns:
      ``(acc, flags)``, flags = (modified, |acc - a_nom|, braking chosen, infeasible).
    """
    D = f.dmin + f.margin
    seg = _segment_vec(v, f)

    # --- pairs: separating axis of the two braking segments, split at the middle.
    nseg = _segment_vec(nvel, f)
    qi, qj = _segment_points(p[None], seg[None], npos, nseg)
    e_fb, _ = _unit(p[None] - npos, jnp.eye(f.dim)[0])
    e_pair, _ = _unit(qi - qj, e_fb)
    lo_i = _seg_low(e_pair, p[None], seg[None])
    hi_j = _seg_high(e_pair, npos, nseg)
    h_pair = lo_i - hi_j - D
    rhs_pair = jnp.where(h_pair >= 0, (1.0 - f.gamma) * h_pair, h_pair)
    # Agent i's bound along e: the middle, plus its half of D and of the allowed h.
    bound_pair = (lo_i + hi_j) / 2.0 + D / 2.0 + rhs_pair / 2.0

    # --- obstacles (2D only): the agent takes the whole constraint.
    if f.obstacles and obstacles.shape[0]:
        e_obs, supp = _obstacle_witness(p, seg, obstacles)
        h_obs = _seg_low(e_obs, p[None], seg[None]) - supp - D
        rhs_obs = jnp.where(h_obs >= 0, (1.0 - f.gamma) * h_obs, h_obs)
        bound_obs = supp + D + rhs_obs
        obs_mask = obstacles[:, 0] > -0.5
    else:
        e_obs = jnp.zeros((0, f.dim))
        bound_obs = jnp.zeros((0,))
        obs_mask = jnp.zeros((0,), bool)
    axes = jnp.concatenate([e_pair, e_obs])
    bounds = jnp.concatenate([bound_pair, bound_obs])
    mask = jnp.concatenate([nmask, obs_mask])

    # --- predator (best effort): worst-case ball about its constant-velocity path.
    has_pred = f.predator and ppos.shape[0] > 0
    if has_pred:
        pp, pv = ppos[0], pvel[0]
        dp = f.dpred_min + f.margin
        steps = jnp.arange(1, f.eta + 1, dtype=jnp.float32)
        p_hat = pp + (steps * f.dt)[:, None] * pv  # (eta, d)
        r_hat = f.dt**2 * f.pred_amax * steps * (steps + 1) / 2.0
        n0, d0 = _unit(p - pp, jnp.eye(f.dim)[0])
        c0 = -jnp.dot(n0, v - pv)
        h_pred = d0 - dp - f.pred_headway * jnp.maximum(c0, 0.0)
        rhs_pred = (1.0 - f.pred_gamma) * h_pred

    def constraints(a: Array) -> tuple[Array, Array]:
        """Hard constraint values ``(K + M,)`` (>= 0 holds) and the predator's (scalar)."""
        ps, v3 = _substeps(f, p, v, a)
        end = ps[-1]
        seg3 = _segment_vec(v3, f)
        # Lowest point along each axis: every substep position and the next segment.
        low = jnp.minimum(
            jnp.min(axes @ ps[:-1].T, axis=1) if f.eta > 1 else jnp.inf,
            _seg_low(axes, end[None], seg3[None]),
        )
        hard = jnp.where(mask, low - bounds, _BIG)
        if not has_pred:
            return hard, jnp.asarray(_BIG)
        dist = jnp.sqrt(jnp.sum((ps - p_hat) ** 2, -1) + _TINY) - r_hat
        n3, _ = _unit(end - p_hat[-1], n0)
        c3 = -jnp.dot(n3, v3 - pv) + f.hold * f.pred_amax
        h3 = dist[-1] - dp - f.pred_headway * jnp.maximum(c3, 0.0)
        pred = jnp.minimum(jnp.min(dist) - dp, h3 - rhs_pred)
        return hard, pred

    def all_values(a: Array) -> Array:
        hard, pred = constraints(a)
        return jnp.concatenate([hard, pred[None]])

    a0 = bound_norm(a_nom, f.amax)
    if check_only:
        hard, pred = constraints(a0)
        return a0, jnp.all(hard >= -_ROUND) & (pred >= 0.0)
    a_brake = braking_acc(v, f)
    # Linearise at the nominal; exact in the positions while the speed is not clipped.
    g0 = all_values(a0)
    jac = jax.jacfwd(all_values)(a0)  # (m, d)
    active = g0 < _BIG / 2
    G = jnp.where(active[:, None], -jac, 0.0)
    # A small tightening so the approximate answer tends to land inside.
    b = jnp.where(active, g0 - jac @ a0 - 1e-3, _BIG)
    a_qp = _dual_qp(a0, G, b, f.amax, f.iterations)

    cands = [a0, a_qp]
    cands += [a_brake + t * (a_qp - a_brake) for t in (0.75, 0.5, 0.25)]
    cands.append(a_brake)
    if has_pred:
        # Out of the predator's way: away from it, and sideways off its line of travel
        # (a faster pursuer cannot be outrun straight ahead).
        rel = p - pp
        u_p, _ = _unit(pv, n0)
        side, _ = _unit(rel - jnp.dot(rel, u_p) * u_p, n0)
        lateral, _ = _unit(side + n0, n0)
        cands += [f.amax * n0, f.amax * side, f.amax * lateral]
    cands = jnp.stack(cands)
    values = jax.vmap(constraints)(cands)
    # Float32 round-off at positions ~100 is ~1e-5: far below the margin delta.
    hard_ok = jnp.all(values[0] >= -_ROUND, axis=1)
    pred_ok = values[1] >= 0.0
    dist2 = jnp.sum((cands - a0) ** 2, -1)
    # Every hard constraint first, then the predator's, then closeness; braking
    # (index 5) is the last resort that keeps the hard ones.
    score = dist2 + jnp.where(hard_ok, 0.0, 1e8) + jnp.where(pred_ok, 0.0, 1e4)
    score = score.at[5].set(jnp.where(hard_ok[5], score[5], 1e8 - 1.0))
    k = jnp.argmin(score)
    acc = cands[k]
    delta = jnp.sqrt(dist2[k])
    infeasible = ~(hard_ok[k] & pred_ok[k])
    modified = delta > 1e-6 * f.amax
    flags = jnp.stack(
        [
            modified.astype(jnp.float32),
            delta,
            ((k == 5) & modified).astype(jnp.float32),
            infeasible.astype(jnp.float32),
        ]
    )
    return acc, flags


def _dual_qp(a0: Array, G: Array, b: Array, amax: float, iterations: int) -> Array:
    """Approximately ``argmin |a - a0|^2`` s.t. ``G a <= b``, ``|a| <= amax``.

    Accelerated projected gradient ascent on the dual: for multipliers ``lam >= 0`` the
    inner minimiser over the ball is ``proj(a0 - G^T lam)`` (a projection, since the
    Lagrangian is a shifted square), and the dual gradient ``G a - b`` is Lipschitz
    with constant at most the largest eigenvalue of ``G G^T``. ``iterations`` steps, no
    early exit.
    """
    # Unit rows (the same set) make the dual far better conditioned.
    norm = jnp.sqrt(jnp.sum(G * G, -1))
    ok = norm > 1e-9
    G = jnp.where(ok[:, None], G / jnp.where(ok, norm, 1.0)[:, None], 0.0)
    b = jnp.where(ok, b / jnp.where(ok, norm, 1.0), jnp.abs(b))
    # Gershgorin: the largest eigenvalue of G G^T is at most its largest absolute row sum.
    step = 1.0 / (jnp.max(jnp.sum(jnp.abs(G @ G.T), -1)) + 1e-9)

    def primal(lam: Array) -> Array:
        return bound_norm(a0 - G.T @ lam, amax)

    def body(i: int, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        lam, y = carry
        new = jnp.maximum(y + step * (G @ primal(y) - b), 0.0)
        y = new + (i / (i + 3.0)) * (new - lam)
        return new, y

    lam0 = jnp.zeros_like(b)
    lam, _ = jax.lax.fori_loop(0, iterations, body, (lam0, lam0))
    return primal(lam)


def filter_slots(f: CBFFilter, n: int) -> int:
    """kNN slots the filter reads for ``n`` agents: its ``neighbors`` and one more, which
    tells whether they held everyone that matters (fewer when the flock is smaller)."""
    k = min(f.neighbors, n - 1)
    return k + 1 if k + 1 <= n - 1 else k


def _knn_once(pos: Array, k: int) -> Array:
    """``knn(pos, k)`` ``(B, n, k)`` for several readers taking their own slices.

    Behind a barrier: XLA turns the kNN's sort back into its fast TopK only where one
    slice of the sort reads it; several slices (the filter's k slots, the one beyond,
    a DNC's first N) would reach through and leave a full n x n sort (~200 ms at
    1,000 agents, against 4 ms).
    """
    return jax.lax.optimization_barrier(knn(pos, k))


def filter_accelerations(
    f: CBFFilter, state: FlockState, acc: Array, idx: Array | None = None
) -> tuple[Array, Array]:
    """Filter nominal accelerations ``acc (B, n, d)`` for ``state``.

    ``idx (B, n, K')``: the flock's kNN (:func:`neuroflock.core.neighbors.knn`),
    nearest first, with ``K' >= safety.neighbors + 1`` (or ``n - 1``) slots, when the
    caller already has it (a DNC's, computed once for both); otherwise computed here.
    Returns the safe accelerations ``(B, n, d)`` (norm at most amax) and per-flock
    counts ``(B, len(COUNT_KEYS))`` of this control step.
    """
    n = state.agents
    acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
    k = min(f.neighbors, n - 1)
    slots = filter_slots(f, n)
    if idx is None:
        idx = _knn_once(state.pos, slots)
    elif idx.shape[-1] < slots:
        raise ValueError(f"the filter needs {slots} kNN slots, got {idx.shape[-1]}")
    idx = idx[..., :slots]
    nominal = bound_norm(acc, f.amax)
    ok, uncertified = _screen(f, state, nominal, idx, k)

    # Most agents of a flock that flies well need no change: the exact check of the
    # nominal is all they cost. Those that fail are gathered, `cap` per flock at a
    # time, and solved; a while loop, so the solver is one copy in the program: XLA's
    # CPU runtime pays per call for every kernel of the program, run or not (two
    # copies, one per branch of a switch, cost 50 us a step at 30 agents).
    cap = min(n, max(32, n // 32))
    b = jnp.arange(state.batch)[:, None]
    pick = jax.vmap(lambda x, r: x[r])

    def solve_some(carry: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        out, flags, todo = carry
        # Rows past the failing agents hold n: read as agent n - 1, their writes dropped.
        rows = jax.vmap(lambda t: jnp.nonzero(t, size=cap, fill_value=n)[0])(todo)
        at = jnp.minimum(rows, n - 1)
        solved, sub_flags = _vsolve(f, state, at, pick(idx[..., :k], at), pick(acc, at))
        out = out.at[b, rows].set(solved, mode="drop")
        flags = flags.at[b, rows].set(sub_flags, mode="drop")
        return out, flags, todo.at[b, rows].set(False, mode="drop")

    zeros = jnp.zeros((*acc.shape[:2], 4), jnp.float32)
    out, flags, _ = jax.lax.while_loop(lambda c: jnp.any(c[2]), solve_some, (nominal, zeros, ~ok))
    per_flock = jnp.concatenate(
        [
            jnp.full((state.batch, 1), n, jnp.float32),
            flags.sum(axis=1),
            uncertified.sum(axis=1, keepdims=True).astype(jnp.float32),
        ],
        axis=1,
    )
    return out, per_flock


def _reach(speed: Array, f: CBFFilter) -> Array:
    """Bound on how far an agent's next braking segment reaches from where it is now."""
    s1 = jnp.minimum(speed + f.hold * f.amax, f.vmax)
    return f.hold * s1 + braking_distance(s1, f)


# --- the exact check of every agent's nominal, fused --------------------------------
#
# The same arithmetic as `_agent_filter(..., check_only=True)`, written on vectors held
# as tuples of per-axis arrays (`Vec`: d arrays of one shape, agents leading) instead
# of arrays with a trailing axis of 2 or 3. A sum over that short axis is an XLA
# reduction, and each becomes its own loop over memory; per axis it is an add, and the
# whole check (kNN slots gathered, segments, substeps, every constraint) fuses into a
# handful of loops: at 30 agents the per-kernel overhead was most of the filter's time,
# at 10,000 the memory traffic of the (B, n, K, d) temporaries.

Vec = tuple[Array, ...]
"""A vector as its ``d`` components, each an array of the same shape."""


def _split(x: Array) -> Vec:
    return tuple(x[..., a] for a in range(x.shape[-1]))


def _vdot(x: Vec, y: Vec) -> Array:
    out = x[0] * y[0]
    for a, b in zip(x[1:], y[1:], strict=True):
        out = out + a * b
    return out


def _vadd(x: Vec, y: Vec) -> Vec:
    return tuple(a + b for a, b in zip(x, y, strict=True))


def _vsub(x: Vec, y: Vec) -> Vec:
    return tuple(a - b for a, b in zip(x, y, strict=True))


def _vscale(x: Vec, s: Array | float) -> Vec:
    return tuple(a * s for a in x)


def _vwhere(c: Array, x: Vec, y: Vec) -> Vec:
    return tuple(jnp.where(c, a, b) for a, b in zip(x, y, strict=True))


# The guards below take safe denominators by `max`, not by `where(cond, x, 1)`: XLA
# copies a cheap elementwise value such as `sq` into every fusion that reads it, and
# LLVM may contract `x*x + y*y` to an FMA in one copy and not in another, so a
# condition at its boundary (a bounded vector's `sq` is at `limit**2` by construction)
# can read true in one kernel and false in the next. With `where(over, sq, 1)` that
# once scaled an already bounded acceleration by 1.5; with `max` both readings give
# the same value to an ulp. Where the condition holds consistently, the values are
# those of the reference helpers bit for bit (`max(sq, c) == sq` there).


def _vunit(x: Vec, fallback: Vec) -> Vec:
    """:func:`_unit` on components (``fallback`` where ``|x|`` is ~0), without the norm."""
    sq = _vdot(x, x)
    norm = jnp.sqrt(jnp.maximum(sq, _TINY))
    return tuple(jnp.where(sq > _TINY, a / norm, b) for a, b in zip(x, fallback, strict=True))


def _vbound(x: Vec, limit: float) -> Vec:
    """:func:`bound_norm` on components, for vectors whose squared norm is finite
    (velocities and bounded accelerations: the overflow branch never applies).

    The same values and derivatives (the identity unless over the limit: the QP's
    linearisation at a bounded nominal, which sits on the limit, depends on it); a
    kernel that reads ``over`` differently from another still gets a scale within
    an ulp of 1 there, since ``limit / sqrt(max(sq, limit**2))`` is 1 below it."""
    sq = _vdot(x, x)
    scale = jnp.where(sq > limit * limit, limit / jnp.sqrt(jnp.maximum(sq, limit * limit)), 1.0)
    return tuple(a * scale for a in x)


def _vsegment(vel: Vec, f: CBFFilter) -> Vec:
    """:func:`_segment_vec` on components."""
    sq = _vdot(vel, vel)
    speed = jnp.sqrt(jnp.maximum(sq, _TINY))
    scale = braking_distance(speed, f) / speed
    return tuple(jnp.where(sq > _TINY, a * scale, 0.0) for a in vel)


def _vsegment_points(p1: Vec, d1: Vec, p2: Vec, d2: Vec) -> tuple[Vec, Vec]:
    """:func:`_segment_points` on components (same branches; denominators safe by max)."""
    r = _vsub(p1, p2)
    a = _vdot(d1, d1)
    e = _vdot(d2, d2)
    f = _vdot(d2, r)
    c = _vdot(d1, r)
    b = _vdot(d1, d2)
    s, t = _closest_params(a, b, c, e, f)
    return _vadd(p1, _vscale(d1, s)), _vadd(p2, _vscale(d2, t))


def _vseg_low(e: Vec, p: Vec, d: Vec) -> Array:
    return _vdot(e, p) + jnp.minimum(_vdot(e, d), 0.0)


def _vseg_high(e: Vec, p: Vec, d: Vec) -> Array:
    return _vdot(e, p) + jnp.maximum(_vdot(e, d), 0.0)


def _vobstacle_witness(p: Vec, seg: Vec, obs: Array) -> tuple[Vec, Array]:
    """:func:`_obstacle_witness` on components: ``p``, ``seg`` ``(B, n, 1)`` each, ``obs
    (B, 1, M, 6)``; the axis ``e`` and support ``(B, n, M)``."""
    kind, c = obs[..., 0], (obs[..., 1], obs[..., 2])
    p1, p2 = obs[..., 3], obs[..., 4]
    zero = jnp.zeros_like(p1)
    q_c, _ = _vsegment_points(p, seg, c, (zero, zero))
    e_c = _vunit(_vsub(q_c, c), (1.0, 0.0))
    supp_c = _vdot(e_c, c) + p1
    th = obs[..., 5]
    u1 = (jnp.cos(th), jnp.sin(th))
    u2 = (-jnp.sin(th), jnp.cos(th))
    h1, h2 = _vscale(u1, p1), _vscale(u2, p2)
    corners = [
        _vadd(_vadd(c, h1), h2),
        _vadd(_vsub(c, h1), h2),
        _vsub(_vsub(c, h1), h2),
        _vsub(_vadd(c, h1), h2),
    ]
    best = None
    for i, corner in enumerate(corners):
        edge = _vsub(corners[(i + 1) % 4], corner)
        qs, qo = _vsegment_points(p, seg, corner, edge)
        diff = _vsub(qs, qo)
        d2 = _vdot(diff, diff)
        if best is None:
            best = (d2, diff)
        else:
            # argmin keeps the first of equal distances: replace only on a strict drop.
            closer = d2 < best[0]
            best = (jnp.where(closer, d2, best[0]), _vwhere(closer, diff, best[1]))
    e_r = _vunit(best[1], u1)
    supp_r = _vdot(e_r, c) + p1 * jnp.abs(_vdot(e_r, u1)) + p2 * jnp.abs(_vdot(e_r, u2))
    rect = kind > 0.5
    return _vwhere(rect, e_r, e_c), jnp.where(rect, supp_r, supp_c)


def _local(
    f: CBFFilter, state: FlockState, p: Vec, v: Vec, s: Vec, npos: Vec, nseg: Vec
) -> Callable[[Vec], tuple[Array, Array]]:
    """The constraints of agents ``p``, ``v``, ``s`` (position, velocity, segment; ``(B,
    m)`` each) with neighbours ``npos``, ``nseg`` (``(B, m, K)``), as in _agent_filter.

    Returns ``values(a)``: for accelerations ``a`` of shape ``(B, m)`` or ``(B, m, C)``
    (C candidates each), the hard constraint values ``(..., K + M)`` (>= 0 holds;
    ``_BIG`` where a slot holds nothing) and the predator's ``(...)`` (``_BIG``
    without one).
    """
    D = f.dmin + f.margin
    d = f.dim
    first = (1.0,) + (0.0,) * (d - 1)
    pe, se = (tuple(x[..., None] for x in y) for y in (p, s))  # against the slots
    rel = _vsub(pe, npos)
    nmask = jnp.sqrt(_vdot(rel, rel)) <= f.sensing_radius
    qi, qj = _vsegment_points(pe, se, npos, nseg)
    e_pair = _vunit(_vsub(qi, qj), _vunit(rel, first))
    lo_i = _vseg_low(e_pair, pe, se)
    hi_j = _vseg_high(e_pair, npos, nseg)
    h_pair = lo_i - hi_j - D
    rhs_pair = jnp.where(h_pair >= 0, (1.0 - f.gamma) * h_pair, h_pair)
    groups = [(e_pair, (lo_i + hi_j) / 2.0 + D / 2.0 + rhs_pair / 2.0, nmask)]
    if f.obstacles and state.obstacles.shape[1]:
        obs = state.obstacles[:, None]  # (B, 1, M, 6)
        e_obs, supp = _vobstacle_witness(pe, se, obs)
        h_obs = _vseg_low(e_obs, pe, se) - supp - D
        rhs_obs = jnp.where(h_obs >= 0, (1.0 - f.gamma) * h_obs, h_obs)
        groups.append((e_obs, supp + D + rhs_obs, obs[..., 0] > -0.5))
    has_pred = f.predator and state.pred_pos.shape[1] > 0

    def values(a: Vec) -> tuple[Array, Array]:
        extra = a[0].ndim - p[0].ndim  # 1 with a candidate axis

        def lift(x: Array) -> Array:  # (B, m, ...) -> (B, m, [1,] ...)
            return x.reshape(x.shape[:2] + (1,) * extra + x.shape[2:])

        # The plant's substeps (_substeps: the acceleration bounded once more there).
        acc = _vbound(a, f.amax)
        vs, pp, ps = tuple(lift(x) for x in v), tuple(lift(x) for x in p), []
        for _ in range(f.eta):
            vs = _vbound(_vadd(vs, _vscale(acc, f.dt)), f.vmax)
            pp = _vadd(pp, _vscale(vs, f.dt))
            ps.append(pp)
        seg3 = tuple(x[..., None] for x in _vsegment(vs, f))
        hard = []
        for e, bound, mask in groups:
            e = tuple(lift(x) for x in e)
            low = _vseg_low(e, tuple(x[..., None] for x in ps[-1]), seg3)
            for q in ps[:-1]:
                low = jnp.minimum(_vdot(e, tuple(x[..., None] for x in q)), low)
            hard.append(jnp.where(lift(mask), low - lift(bound), _BIG))
        hard = jnp.concatenate(hard, -1) if len(hard) > 1 else hard[0]
        if not has_pred:
            return hard, jnp.full(hard.shape[:-1], _BIG, hard.dtype)
        lp = tuple(lift(x) for x in p)
        return hard, _vpredator(f, lp, tuple(lift(x) for x in v), ps, vs, state, 2 + extra)

    return values


def _neighbourhood(
    f: CBFFilter, state: FlockState, seg: Vec, rows: Array | None, nidx: Array
) -> tuple[Vec, Vec, Vec, Vec, Vec]:
    """``p, v, s`` of agents ``rows (B, m)`` (all when None) and ``npos, nseg`` of their
    slots ``nidx (B, m, K)``, on components."""
    pos, vel = _split(state.pos), _split(state.vel)
    take = jax.vmap(lambda x, r: x[r])
    if rows is None:
        p, v, s = pos, vel, seg
    else:
        p, v, s = (tuple(take(x, rows) for x in y) for y in (pos, vel, seg))
    npos = tuple(take(x, nidx) for x in pos)
    nseg = tuple(take(x, nidx) for x in seg)
    return p, v, s, npos, nseg


def _screen(
    f: CBFFilter,
    state: FlockState,
    a0: Array,
    idx: Array,
    k: int,
) -> tuple[Array, Array]:
    """The exact check of every agent's bounded nominal ``a0 (B, n, d)`` at once.

    ``idx (B, n, K')``: the kNN slots, nearest first, ``K' >= k``; the first ``k`` are
    the agent's constraints and slot ``k`` (when ``K' > k``) is the first agent left
    out. Returns ``ok (B, n)``, the nominal meets every constraint (what
    ``_agent_filter(..., check_only=True)`` returns), and ``uncertified (B, n)``, the
    first agent left out could matter within this step (assumption 2).
    """
    seg = _vsegment(_split(state.vel), f)  # every agent's segment, once
    p, v, s, npos, nseg = _neighbourhood(f, state, seg, None, idx[..., :k])
    if idx.shape[-1] > k:
        take = jax.vmap(lambda x, r: x[r])
        last = _vsub(p, tuple(take(x, idx[..., k]) for x in p))
        need = f.dmin + f.margin + _reach(jnp.sqrt(_vdot(v, v)), f) + f.reach_max
        uncertified = jnp.sqrt(_vdot(last, last)) <= need
    else:
        uncertified = jnp.zeros(state.pos.shape[:2], bool)
    hard, pred = _local(f, state, p, v, s, npos, nseg)(_split(a0))
    return jnp.all(hard >= -_ROUND, axis=-1) & (pred >= 0.0), uncertified


def _vsolve(
    f: CBFFilter, state: FlockState, rows: Array, nidx: Array, a_nom: Array
) -> tuple[Array, Array]:
    """The filtered accelerations ``(B, m, d)`` and flags ``(B, m, 4)`` of agents ``rows
    (B, m)`` with slots ``nidx (B, m, K)`` and nominals ``a_nom (B, m, d)``: what
    :func:`_agent_filter` computes, on components (one fused pass per stage).

    Linearise at the bounded nominal, solve the QP (:func:`_vdual_qp`), then check the
    candidates exactly and keep the closest that meets every hard constraint (then
    the predator's); braking is the last resort. Flags as in :func:`_agent_filter`.
    """
    seg = _vsegment(_split(state.vel), f)
    p, v, s, npos, nseg = _neighbourhood(f, state, seg, rows, nidx)
    values = _local(f, state, p, v, s, npos, nseg)

    def g_all(a: Vec) -> Array:
        hard, pred = values(a)
        return jnp.concatenate([hard, pred[..., None]], -1)

    a0 = _split(bound_norm(a_nom, f.amax))
    g0 = g_all(a0)
    # Each agent's values depend on its own acceleration only: one forward pass per
    # axis gives every agent's Jacobian (jacfwd in _agent_filter).
    jac = []
    for c in range(f.dim):
        tangent = tuple(jnp.ones_like(x) if i == c else jnp.zeros_like(x) for i, x in enumerate(a0))
        jac.append(jax.jvp(g_all, (a0,), (tangent,))[1])
    active = g0 < _BIG / 2
    G = tuple(jnp.where(active, -j, 0.0) for j in jac)
    lin = jac[0] * a0[0][..., None]
    for j, x in zip(jac[1:], a0[1:], strict=True):
        lin = lin + j * x[..., None]
    b = jnp.where(active, g0 - lin - 1e-3, _BIG)
    a_qp = _vdual_qp(a0, G, b, f.amax, f.iterations)

    brake = tuple(-x for x in _vbound(tuple(x / f.hold for x in v), f.amax))
    cands = [a0, a_qp]
    cands += [_vadd(brake, _vscale(_vsub(a_qp, brake), t)) for t in (0.75, 0.5, 0.25)]
    cands.append(brake)
    if f.predator and state.pred_pos.shape[1] > 0:
        # Out of the predator's way: away from it, and sideways off its line of travel.
        first = (1.0,) + (0.0,) * (f.dim - 1)
        pp, pv = _split(state.pred_pos[:, :1]), _split(state.pred_vel[:, :1])
        rel = _vsub(p, pp)
        n0 = _vunit(rel, first)
        u_p = _vunit(tuple(jnp.broadcast_to(x, rel[0].shape) for x in pv), n0)
        side = _vunit(_vsub(rel, _vscale(u_p, _vdot(rel, u_p))), n0)
        lateral = _vunit(_vadd(side, n0), n0)
        cands += [_vscale(n0, f.amax), _vscale(side, f.amax), _vscale(lateral, f.amax)]
    C = tuple(jnp.stack([c[i] for c in cands], -1) for i in range(f.dim))  # (B, m, NC)
    hard, pred = values(C)
    hard_ok = jnp.all(hard >= -_ROUND, axis=-1)
    pred_ok = pred >= 0.0
    diff = _vsub(C, tuple(x[..., None] for x in a0))
    dist2 = _vdot(diff, diff)
    # Every hard constraint first, then the predator's, then closeness; braking
    # (index 5) is the last resort that keeps the hard ones.
    score = dist2 + jnp.where(hard_ok, 0.0, 1e8) + jnp.where(pred_ok, 0.0, 1e4)
    score = score.at[..., 5].set(jnp.where(hard_ok[..., 5], score[..., 5], 1e8 - 1.0))
    kbest = jnp.argmin(score, axis=-1)[..., None]

    def pick(x: Array) -> Array:
        return jnp.take_along_axis(x, kbest, axis=-1)[..., 0]

    acc = jnp.stack([pick(x) for x in C], -1)
    delta = jnp.sqrt(pick(dist2))
    infeasible = ~(pick(hard_ok) & pick(pred_ok))
    modified = delta > 1e-6 * f.amax
    flags = jnp.stack(
        [
            modified.astype(jnp.float32),
            delta,
            ((kbest[..., 0] == 5) & modified).astype(jnp.float32),
            infeasible.astype(jnp.float32),
        ],
        -1,
    )
    return acc, flags


def _vdual_qp(a0: Vec, G: Vec, b: Array, amax: float, iterations: int) -> Vec:
    """:func:`_dual_qp` on components: ``a0`` ``(B, m)`` each, rows ``G`` ``(B, m, L)``
    each, ``b (B, m, L)``; the same iteration, every agent at once."""
    sq = _vdot(G, G)
    ok = sq > 1e-18  # |G_i| > 1e-9
    norm = jnp.sqrt(jnp.maximum(sq, 1e-18))
    G = tuple(jnp.where(ok, x / norm, 0.0) for x in G)
    b = jnp.where(ok, b / norm, jnp.abs(b))
    gram = _vdot(tuple(x[..., :, None] for x in G), tuple(x[..., None, :] for x in G))
    step = 1.0 / (jnp.max(jnp.sum(jnp.abs(gram), -1), -1) + 1e-9)  # (B, m): Gershgorin

    def primal(lam: Array) -> Vec:
        return _vbound(tuple(a - jnp.sum(g * lam, -1) for a, g in zip(a0, G, strict=True)), amax)

    def body(i: int, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        lam, y = carry
        u = primal(y)
        grad = _vdot(G, tuple(x[..., None] for x in u)) - b
        new = jnp.maximum(y + step[..., None] * grad, 0.0)
        y = new + (i / (i + 3.0)) * (new - lam)
        return new, y

    lam0 = jnp.zeros_like(b)
    lam, _ = jax.lax.fori_loop(0, iterations, body, (lam0, lam0))
    return primal(lam)


def _vpredator(
    f: CBFFilter, p: Vec, v: Vec, ps: list[Vec], v3: Vec, state: FlockState, ndim: int
) -> Array:
    """The predator's constraint value ``(B, n)`` (>= 0 holds) for substeps ``ps`` and
    final velocity ``v3`` (as ``constraints`` in :func:`_agent_filter`)."""
    # The predator (B, 1, ...): broadcast against the agents' (B, m[, C]).
    shape = (state.batch,) + (1,) * (ndim - 1)
    ppos = tuple(x.reshape(shape) for x in _split(state.pred_pos[:, 0]))
    pvel = tuple(x.reshape(shape) for x in _split(state.pred_vel[:, 0]))
    dp = f.dpred_min + f.margin
    first = (1.0,) + (0.0,) * (f.dim - 1)
    rel = _vsub(p, ppos)
    sq = _vdot(rel, rel)
    d0 = jnp.where(sq > _TINY, jnp.sqrt(jnp.maximum(sq, _TINY)), 0.0)
    n0 = _vunit(rel, first)
    c0 = -_vdot(n0, _vsub(v, pvel))
    h_pred = d0 - dp - f.pred_headway * jnp.maximum(c0, 0.0)
    rhs_pred = (1.0 - f.pred_gamma) * h_pred
    steps = jnp.arange(1, f.eta + 1, dtype=jnp.float32)
    t_hat = steps * f.dt
    r_hat = f.dt**2 * f.pred_amax * steps * (steps + 1) / 2.0
    dists = []
    for s, q in enumerate(ps):
        gap = _vsub(q, _vadd(ppos, _vscale(pvel, t_hat[s])))
        dists.append(jnp.sqrt(_vdot(gap, gap) + _TINY) - r_hat[s])
    n3 = _vunit(gap, n0)
    c3 = -_vdot(n3, _vsub(v3, pvel)) + f.hold * f.pred_amax
    h3 = dists[-1] - dp - f.pred_headway * jnp.maximum(c3, 0.0)
    low = dists[0]
    for x in dists[1:]:
        low = jnp.minimum(low, x)
    return jnp.minimum(low - dp, h3 - rhs_pred)


@dataclass(frozen=True)
class SafetyFiltered:
    """``inner`` with every acceleration passed through the CBF filter ``filt``.

    Same protocol as any controller: the carry is ``(inner carry, counts)`` with the
    per-flock counts ``(B, len(COUNT_KEYS))`` summed over the control steps so far.
    """

    inner: Controller
    filt: CBFFilter

    @property
    def name(self) -> str:
        return f"{self.inner.name}+cbf"

    def init(self, params: Params, state: FlockState) -> Carry:
        counts = jnp.zeros((state.batch, len(COUNT_KEYS)), jnp.float32)
        return (self.inner.init(params, state), counts)

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, counts = carry
        # A controller that reads kNN slots (a DNC: `knn_slots`) takes the filter's:
        # one kNN of the larger count serves both, since the first N slots of a kNN
        # of K >= N are the kNN of N (nearest first, ties by index: core/neighbors).
        own = getattr(self.inner, "knn_slots", 0)
        if own:
            idx = _knn_once(state.pos, max(own, filter_slots(self.filt, state.agents)))
            acc, inner_carry = self.inner.step(params, state, inner_carry, idx=idx)
        else:
            idx = None
            acc, inner_carry = self.inner.step(params, state, inner_carry)
        safe, step_counts = filter_accelerations(self.filt, state, acc, idx)
        return safe, (inner_carry, counts + step_counts)


def make_filter(cfg: Any, scenario: Any) -> CBFFilter:
    """The :class:`CBFFilter` of a run config's ``safety`` section for ``scenario``."""
    s, p, sc = cfg.safety, cfg.plant, cfg.scenario
    return CBFFilter(
        dim=scenario.dim,
        dt=float(p.dt),
        eta=int(p.eta),
        vmax=float(p.vmax),
        amax=float(p.amax),
        dmin=float(sc.dmin),
        dpred_min=float(sc.dpred_min),
        margin=float(s.margin),
        gamma=float(s.gamma),
        neighbors=int(s.neighbors) or SAFETY_SLOTS[scenario.dim],
        iterations=int(s.iterations),
        obstacles=any(el.field == "obstacles" for el in scenario.elements),
        predator=bool(scenario.has_predator),
        pred_vmax=float(sc.predator_factor * p.vmax),
        pred_amax=float(sc.predator_factor * p.amax),
        pred_headway=float(s.predator_headway),
        pred_gamma=float(s.predator_gamma),
    )


def wrap(controller: Controller, cfg: Any, scenario: Any) -> Controller:
    """``controller`` behind the filter when ``cfg.safety.filter`` asks for one."""
    if cfg.safety.filter == "none":
        return controller
    return SafetyFiltered(controller, make_filter(cfg, scenario))


def safety_summary(counts: Any) -> dict[str, float]:
    """``metrics.json`` entries from the summed counts ``(B, len(COUNT_KEYS))``.

    ``modified_steps``: agent-control-steps whose acceleration the filter changed;
    ``mean_delta_acc``: mean ``|a - a_nom|`` over all agent-steps (acceleration units);
    ``braking_steps``: agent-steps that fell back to braking; ``infeasible_steps``:
    agent-steps where no candidate met every constraint (the hard ones still hold);
    ``uncertified_steps``: agent-steps with more agents in range than slots.
    """
    tot = np.asarray(counts, dtype=np.float64).sum(axis=0)
    c = dict(zip(COUNT_KEYS, tot, strict=True))
    steps = max(c["agent_steps"], 1.0)
    return {
        "safety_agent_steps": int(c["agent_steps"]),
        "modified_steps": int(c["modified_steps"]),
        "modified_fraction": float(c["modified_steps"] / steps),
        "mean_delta_acc": float(c["delta_acc_sum"] / steps),
        "braking_steps": int(c["braking_steps"]),
        "infeasible_steps": int(c["infeasible_steps"]),
        "uncertified_steps": int(c["uncertified_steps"]),
    }


def barrier_values(f: CBFFilter, state: FlockState) -> tuple[Array, Array]:
    """The barriers of every pair and agent-obstacle pair, dense (small flocks, tests).

    Returns ``h_pair (B, n, n)`` (``dist(Seg_i, Seg_j) - D_s``, ``+inf`` on the
    diagonal) and ``h_obs (B, n, M)`` (``+inf`` for padding; ``M = 0`` without
    obstacles). A state is *filter-safe* when every entry is ``>= 0``.
    """
    D = f.dmin + f.margin
    seg = _segment_vec(state.vel, f)
    p, s = state.pos, seg
    qi, qj = _segment_points(p[:, :, None], s[:, :, None], p[:, None], s[:, None])
    h_pair = jnp.sqrt(jnp.sum((qi - qj) ** 2, -1)) - D
    n = state.agents
    h_pair = jnp.where(jnp.eye(n, dtype=bool)[None], jnp.inf, h_pair)
    if not (f.obstacles and state.obstacles.shape[1]):
        return h_pair, jnp.zeros((*p.shape[:2], 0))

    def one(pi: Array, si: Array, obs: Array) -> Array:
        e, supp = _obstacle_witness(pi, si, obs)
        return jnp.where(obs[:, 0] > -0.5, _seg_low(e, pi[None], si[None]) - supp - D, jnp.inf)

    h_obs = jax.vmap(jax.vmap(one, in_axes=(0, 0, None)))(p, s, state.obstacles)
    return h_pair, h_obs


def exact_qp_2d(a0: np.ndarray, G: np.ndarray, b: np.ndarray, amax: float) -> np.ndarray:
    """Reference (NumPy, outside jit): ``argmin |a - a0|`` over ``{G a <= b, |a| <= amax}``
    in 2D, exactly, by enumerating the faces: the optimum is ``a0``'s projection onto
    the disc or onto one line, or a vertex (two lines, or a line and the circle).
    ``G (m, 2)``, ``b (m,)``, ``a0 (2,)``; the set must not be empty."""
    cands = [a0 * min(1.0, amax / max(np.linalg.norm(a0), 1e-12))]
    for i, (g, bi) in enumerate(zip(G, b, strict=True)):
        gg = g @ g
        cands.append(a0 - (g @ a0 - bi) / gg * g)
        foot = bi / gg * g  # the line's point nearest the origin
        r2 = amax**2 - foot @ foot
        if r2 >= 0:
            t = np.array([-g[1], g[0]]) / np.sqrt(gg)
            cands += [foot + np.sqrt(r2) * t, foot - np.sqrt(r2) * t]
        for g2, b2 in zip(G[i + 1 :], b[i + 1 :], strict=True):
            m = np.stack([g, g2])
            if abs(np.linalg.det(m)) > 1e-12:
                cands.append(np.linalg.solve(m, [bi, b2]))
    ok = [c for c in cands if np.all(G @ c <= b + 1e-9) and c @ c <= amax**2 + 1e-9]
    return min(ok, key=lambda c: np.sum((c - a0) ** 2))
