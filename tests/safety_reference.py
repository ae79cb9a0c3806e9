"""The safety filter's per-agent statement: the oracle of its fused run-time version.

:func:`agent_filter` is the filter of :mod:`neuroflock.controllers.safety` written for
one agent on arrays with a trailing axis (vmapped over agents), the way docs/safety.md
states it; :func:`neuroflock.controllers.safety.fused.check_nominals` and
:func:`~neuroflock.controllers.safety.fused.solve_agents` compute the same on the planar
layout, fused, and the tests hold them to it. :func:`barrier_values` gives every
barrier densely (small flocks) and :func:`exact_qp_2d` solves the filter's QP exactly in
2D (NumPy), the oracle of :func:`dual_qp`. Nothing under ``src/`` imports this module;
``benchmarks/safety_qp.py`` does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.controllers.safety.barrier import (
    ROUND_OFF,
    TINY,
    UNCONSTRAINED,
    CBFFilter,
    braking_acc,
    braking_distance,
    closest_params,
)
from neuroflock.core.state import Array, FlockState, bound_norm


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
    ok = sq > TINY
    norm = jnp.sqrt(jnp.where(ok, sq, 1.0))
    return jnp.where(ok, x / norm, fallback), jnp.where(ok, norm, 0.0)[..., 0]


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
    s, t = closest_params(a, b, c, e, f)
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


def _seg_low(e: Array, p: Array, d: Array) -> Array:
    """``min`` of ``e . q`` over the segment ``p + s d``: its extent along ``-e``."""
    return jnp.sum(e * p, -1) + jnp.minimum(jnp.sum(e * d, -1), 0.0)


def _seg_high(e: Array, p: Array, d: Array) -> Array:
    return jnp.sum(e * p, -1) + jnp.maximum(jnp.sum(e * d, -1), 0.0)


def _segment_vec(vel: Array, f: CBFFilter) -> Array:
    """Braking segment as a vector ``(..., d)``: ``S(|v|) v / |v|`` (0 at rest)."""
    sq = jnp.sum(vel * vel, -1, keepdims=True)
    ok = sq > TINY
    speed = jnp.sqrt(jnp.where(ok, sq, 1.0))
    return jnp.where(ok, vel * (braking_distance(speed, f) / speed), 0.0)


def _rect_axes(obs: Array) -> tuple[Array, Array]:
    th = obs[..., 5]
    u1 = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
    u2 = jnp.stack([-jnp.sin(th), jnp.cos(th)], -1)
    return u1, u2


def obstacle_witness(p: Array, seg: Array, obs: Array) -> tuple[Array, Array]:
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


def agent_filter(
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
        e_obs, supp = obstacle_witness(p, seg, obstacles)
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
        hard = jnp.where(mask, low - bounds, UNCONSTRAINED)
        if not has_pred:
            return hard, jnp.asarray(UNCONSTRAINED)
        dist = jnp.sqrt(jnp.sum((ps - p_hat) ** 2, -1) + TINY) - r_hat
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
        return a0, jnp.all(hard >= -ROUND_OFF) & (pred >= 0.0)
    a_brake = braking_acc(v, f)
    # Linearise at the nominal; exact in the positions while the speed is not clipped.
    g0 = all_values(a0)
    jac = jax.jacfwd(all_values)(a0)  # (m, d)
    active = g0 < UNCONSTRAINED / 2
    G = jnp.where(active[:, None], -jac, 0.0)
    # A small tightening so the approximate answer tends to land inside.
    b = jnp.where(active, g0 - jac @ a0 - 1e-3, UNCONSTRAINED)
    a_qp = dual_qp(a0, G, b, f.amax, f.iterations)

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
    hard_ok = jnp.all(values[0] >= -ROUND_OFF, axis=1)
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


def dual_qp(a0: Array, G: Array, b: Array, amax: float, iterations: int) -> Array:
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
        e, supp = obstacle_witness(pi, si, obs)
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
