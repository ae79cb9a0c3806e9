"""The safety filter as it runs: every agent's check and solve, fused (docs/safety.md).

The per-agent problem is solved with a fixed number of accelerated dual projected
gradient iterations on constraints linearised at the nominal acceleration (exact
for the positions, first order for the braking term), then **checked exactly**: the
candidates (the nominal, the QP's answer, points on the way from it to braking, and
braking itself; fleeing from the predator when there is one) are evaluated with the
true nonlinear constraints through the plant, and the closest candidate that
satisfies them all wins. So the guarantee never rests on the solver's accuracy.

Every agent's nominal is checked first in one fused pass (:func:`check_nominals`);
only the agents whose nominal fails are solved (:func:`solve_agents`). Both compute what
the per-agent statement of the filter does (its test oracle,
``tests/safety_reference.py``), on vectors in the planar layout
(:mod:`neuroflock.core.planar`: d arrays of one shape, agents leading) instead of arrays
with a trailing axis of 2 or 3. A sum over that short axis is an XLA reduction, and
each becomes its own loop over memory; per axis it is an add, and the whole check (kNN
slots gathered, segments, substeps, every constraint) fuses into a handful of loops: at
30 agents the per-kernel overhead was most of the filter's time, at 10,000 the memory
traffic of the (B, n, K, d) temporaries (docs/safety.md, Speed).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from neuroflock.controllers.safety.barrier import (
    ROUND_OFF,
    TINY,
    UNCONSTRAINED,
    CBFFilter,
    braking_distance,
    closest_params,
    reach,
)
from neuroflock.core import planar
from neuroflock.core.planar import Vec
from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.spatial.neighbors import knn


def filter_slots(f: CBFFilter, n: int) -> int:
    """kNN slots the filter reads for ``n`` agents: its ``neighbors`` and one more, which
    tells whether they held everyone that matters (fewer when the flock is smaller)."""
    k = min(f.neighbors, n - 1)
    return k + 1 if k + 1 <= n - 1 else k


def knn_once(pos: Array, k: int) -> Array:
    """``knn(pos, k)`` ``(B, n, k)`` for several readers taking their own slices.

    Behind a barrier: XLA turns the kNN's sort back into its fast TopK only where one
    slice of the sort reads it; several slices (the filter's k slots, the one beyond,
    a DNC's first N) would reach through and leave a full n x n sort (~200 ms at
    1,000 agents, against 4 ms).
    """
    return jax.lax.optimization_barrier(knn(pos, k))


def filter_accelerations(
    f: CBFFilter,
    state: FlockState,
    acc: Array,
    idx: Array | None = None,
    wind: Array | None = None,
) -> tuple[Array, Array]:
    """Filter nominal accelerations ``acc (B, n, d)`` for ``state``.

    ``idx (B, n, K')``: the flock's kNN (:func:`neuroflock.spatial.neighbors.knn`),
    nearest first, with ``K' >= safety.neighbors + 1`` (or ``n - 1``) slots, when the
    caller already has it (a DNC's, computed once for both); otherwise computed here.
    ``wind (B, n, d)``: each agent's estimate of the disturbance acceleration the plant
    adds to its command (norm at most ``f.wind``; only with ``f.wind > 0``).
    Returns the safe accelerations ``(B, n, d)`` (norm at most amax) and per-flock
    counts ``(B, len(COUNT_KEYS))`` of this control step.
    """
    n = state.agents
    acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
    k = min(f.neighbors, n - 1)
    slots = filter_slots(f, n)
    if idx is None:
        idx = knn_once(state.pos, slots)
    elif idx.shape[-1] < slots:
        raise ValueError(f"the filter needs {slots} kNN slots, got {idx.shape[-1]}")
    idx = idx[..., :slots]
    nominal = bound_norm(acc, f.amax)
    ok, uncertified = check_nominals(f, state, nominal, idx, k, wind)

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
        w = None if wind is None else pick(wind, at)
        solved, sub_flags = solve_agents(f, state, at, pick(idx[..., :k], at), pick(acc, at), w)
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


def filter_views(
    f: CBFFilter, views: FlockState, acc: Array, wind: Array | None = None
) -> tuple[Array, Array]:
    """The filter of each view's observer (row 0) on what it senses: ``views`` holds
    ``B * n`` local views of ``V + 1`` agents (the observer first, at its true state),
    ``acc (B * n, d)`` their nominals, ``wind (B * n, d)`` their disturbance estimates.

    Returns the safe accelerations ``(B * n, d)`` and per-view flags ``(B * n, 5)``
    (modified, |a - a_nom|, braking, infeasible, uncertified). Every observer is solved
    (the nominal is the first candidate, so one that passes comes back unchanged).
    """
    m = views.agents
    k = min(f.neighbors, m - 1)
    slots = filter_slots(f, m)
    idx = knn(views.pos, slots, rows=1)  # (B * n, 1, slots)
    rows = jnp.zeros((views.batch, 1), jnp.int32)
    w = None if wind is None else wind[:, None]
    out, flags = solve_agents(f, views, rows, idx[..., :k], acc[:, None], w)
    if slots > k:
        take = jax.vmap(lambda x, r: x[r])
        gap = views.pos[:, 0] - take(views.pos, idx[:, 0, k])
        speed = jnp.linalg.norm(views.vel[:, 0], axis=-1)
        uncertified = jnp.linalg.norm(gap, axis=-1) <= _certified_reach(f, speed)
    else:
        uncertified = jnp.zeros((views.batch,), bool)
    flags = jnp.concatenate([flags[:, 0], uncertified[:, None].astype(jnp.float32)], -1)
    return out[:, 0], flags


def _certified_reach(f: CBFFilter, speed: Array) -> Array:
    """The distance within which the first agent left out of an agent's slots (at
    ``speed``) could make a barrier negative this step: that agent uncertified."""
    need = f.dmin + f.margin + reach(speed, f) + f.reach_max
    return need + f.sense_pos if f.sense_pos > 0 else need


def braking_segment(vel: Vec, f: CBFFilter) -> Vec:
    """The braking segment ``S(|v|) v / |v|`` of velocities ``vel`` (0 at rest)."""
    sq = planar.dot(vel, vel)
    speed = jnp.sqrt(jnp.maximum(sq, TINY))
    scale = braking_distance(speed, f) / speed
    return tuple(jnp.where(sq > TINY, a * scale, 0.0) for a in vel)


def _closest_points(p1: Vec, d1: Vec, p2: Vec, d2: Vec) -> tuple[Vec, Vec]:
    """Closest points of segments ``p1 + s d1`` and ``p2 + t d2`` (s, t in [0, 1]; the
    reference's branches, denominators safe by max)."""
    r = planar.sub(p1, p2)
    a = planar.dot(d1, d1)
    e = planar.dot(d2, d2)
    f = planar.dot(d2, r)
    c = planar.dot(d1, r)
    b = planar.dot(d1, d2)
    s, t = closest_params(a, b, c, e, f)
    return planar.add(p1, planar.scale(d1, s)), planar.add(p2, planar.scale(d2, t))


def _seg_low(e: Vec, p: Vec, d: Vec) -> Array:
    return planar.dot(e, p) + jnp.minimum(planar.dot(e, d), 0.0)


def _seg_high(e: Vec, p: Vec, d: Vec) -> Array:
    return planar.dot(e, p) + jnp.maximum(planar.dot(e, d), 0.0)


def _obstacle_witness(p: Vec, seg: Vec, obs: Array) -> tuple[Vec, Array]:
    """Separating axis and support per obstacle (the reference's ``obstacle_witness`` on
    components): ``p``, ``seg`` ``(B, n, 1)`` each, ``obs
    (B, 1, M, 6)``; the axis ``e`` and support ``(B, n, M)``."""
    kind, c = obs[..., 0], (obs[..., 1], obs[..., 2])
    p1, p2 = obs[..., 3], obs[..., 4]
    zero = jnp.zeros_like(p1)
    q_c, _ = _closest_points(p, seg, c, (zero, zero))
    e_c = planar.unit(planar.sub(q_c, c), (1.0, 0.0))
    supp_c = planar.dot(e_c, c) + p1
    th = obs[..., 5]
    u1 = (jnp.cos(th), jnp.sin(th))
    u2 = (-jnp.sin(th), jnp.cos(th))
    h1, h2 = planar.scale(u1, p1), planar.scale(u2, p2)
    corners = [
        planar.add(planar.add(c, h1), h2),
        planar.add(planar.sub(c, h1), h2),
        planar.sub(planar.sub(c, h1), h2),
        planar.sub(planar.add(c, h1), h2),
    ]
    best = None
    for i, corner in enumerate(corners):
        edge = planar.sub(corners[(i + 1) % 4], corner)
        qs, qo = _closest_points(p, seg, corner, edge)
        diff = planar.sub(qs, qo)
        d2 = planar.dot(diff, diff)
        if best is None:
            best = (d2, diff)
        else:
            # argmin keeps the first of equal distances: replace only on a strict drop.
            closer = d2 < best[0]
            best = (jnp.where(closer, d2, best[0]), planar.where(closer, diff, best[1]))
    e_r = planar.unit(best[1], u1)
    supp_r = (
        planar.dot(e_r, c) + p1 * jnp.abs(planar.dot(e_r, u1)) + p2 * jnp.abs(planar.dot(e_r, u2))
    )
    rect = kind > 0.5
    return planar.where(rect, e_r, e_c), jnp.where(rect, supp_r, supp_c)


def _agent_constraints(
    f: CBFFilter,
    state: FlockState,
    own: tuple[Vec, Vec, Vec],
    npos: Vec,
    nseg: Vec,
    wind: Vec | None = None,
) -> Callable[[Vec], tuple[Array, Array]]:
    """The constraints of agents ``own = (p, v, s)`` (position, velocity, segment; ``(B,
    m)`` each) with neighbours ``npos``, ``nseg`` (``(B, m, K)``), as in the reference's
    ``agent_filter``; ``wind`` ``(B, m)`` each: the disturbance estimate the plant is
    taken to add to every candidate (``f.wind > 0``).

    Returns ``values(a)``: for accelerations ``a`` of shape ``(B, m)`` or ``(B, m, C)``
    (C candidates each), the hard constraint values ``(..., K + M)`` (>= 0 holds;
    ``UNCONSTRAINED`` where a slot holds nothing) and the predator's ``(...)``
    (``UNCONSTRAINED`` without one).
    """
    p, v, s = own
    D = f.dmin + f.margin
    d = f.dim
    first = (1.0,) + (0.0,) * (d - 1)
    pe, se = (tuple(x[..., None] for x in y) for y in (p, s))  # against the slots
    rel = planar.sub(pe, npos)
    nmask = jnp.sqrt(planar.dot(rel, rel)) <= f.sensing_radius
    qi, qj = _closest_points(pe, se, npos, nseg)
    e_pair = planar.unit(planar.sub(qi, qj), planar.unit(rel, first))
    lo_i = _seg_low(e_pair, pe, se)
    hi_j = _seg_high(e_pair, npos, nseg)
    h_pair = lo_i - hi_j - D
    rhs_pair = jnp.where(h_pair >= 0, (1.0 - f.gamma) * h_pair, h_pair)
    groups = []
    if f.agent_sensing:
        # Capsules: agent i stays within rho_i of its own segment, rho_i at most half of
        # what each pair's barrier certainly holds (sensed minus its error bound), so
        # rho_i + rho_j <= gamma h_ij whatever j sensed (docs/safety.md).
        rho_ij = f.gamma * jnp.maximum(h_pair - f.sense_seg, 0.0) / 2.0
        rho = jnp.min(jnp.where(nmask, rho_ij, UNCONSTRAINED), axis=-1)  # (B, m)
    else:
        groups.append((e_pair, (lo_i + hi_j) / 2.0 + D / 2.0 + rhs_pair / 2.0, nmask))
    if f.obstacles and state.obstacles.shape[1]:
        obs = state.obstacles[:, None]  # (B, 1, M, 6)
        e_obs, supp = _obstacle_witness(pe, se, obs)
        h_obs = _seg_low(e_obs, pe, se) - supp - D
        real = obs[..., 0] > -0.5
        if f.agent_sensing:  # an obstacle does not move: the whole certain barrier
            rho_o = f.gamma * jnp.maximum(h_obs - f.sense_obs, 0.0)
            rho = jnp.minimum(rho, jnp.min(jnp.where(real, rho_o, UNCONSTRAINED), axis=-1))
        else:
            rhs_obs = jnp.where(h_obs >= 0, (1.0 - f.gamma) * h_obs, h_obs)
            groups.append((e_obs, supp + D + rhs_obs, real))
    has_pred = f.predator and state.pred_pos.shape[1] > 0

    def values(a: Vec) -> tuple[Array, Array]:
        extra = a[0].ndim - p[0].ndim  # 1 with a candidate axis

        def lift(x: Array) -> Array:  # (B, m, ...) -> (B, m, [1,] ...)
            return x.reshape(x.shape[:2] + (1,) * extra + x.shape[2:])

        # The plant's substeps (the reference's `_substeps`: the acceleration bounded once
        # more there).
        acc = planar.bound(a, f.amax)
        if wind is not None:  # what the plant applies: the command plus the disturbance
            acc = planar.add(acc, tuple(lift(x) for x in wind))
        vs, pp, ps = tuple(lift(x) for x in v), tuple(lift(x) for x in p), []
        for _ in range(f.eta):
            vs = planar.bound(planar.add(vs, planar.scale(acc, f.dt)), f.vmax)
            pp = planar.add(pp, planar.scale(vs, f.dt))
            ps.append(pp)
        seg3 = tuple(x[..., None] for x in braking_segment(vs, f))
        hard = []
        for e, bound, mask in groups:
            e = tuple(lift(x) for x in e)
            low = _seg_low(e, tuple(x[..., None] for x in ps[-1]), seg3)
            for q in ps[:-1]:
                low = jnp.minimum(planar.dot(e, tuple(x[..., None] for x in q)), low)
            hard.append(jnp.where(lift(mask), low - lift(bound), UNCONSTRAINED))
        if f.agent_sensing:
            own_p, own_s = tuple(lift(x) for x in p), tuple(lift(x) for x in s)
            far = jnp.zeros_like(ps[0][0])
            for q in [*ps, planar.add(ps[-1], braking_segment(vs, f))]:
                far = jnp.maximum(far, _point_segment_distance(q, own_p, own_s))
            r = lift(rho)
            hard.insert(0, jnp.where(r < UNCONSTRAINED / 2, r - far, UNCONSTRAINED)[..., None])
        hard = jnp.concatenate(hard, -1) if len(hard) > 1 else hard[0]
        if not has_pred:
            return hard, jnp.full(hard.shape[:-1], UNCONSTRAINED, hard.dtype)
        lp = tuple(lift(x) for x in p)
        return hard, _predator_value(f, lp, tuple(lift(x) for x in v), ps, vs, state, 2 + extra)

    return values


def _point_segment_distance(q: Vec, p: Vec, s: Vec) -> Array:
    """Distance from points ``q`` to the segments ``[p, p + s]`` (all broadcast)."""
    r = planar.sub(q, p)
    t = jnp.clip(planar.dot(r, s) / jnp.maximum(planar.dot(s, s), TINY), 0.0, 1.0)
    gap = planar.sub(r, planar.scale(s, t))
    return jnp.sqrt(planar.dot(gap, gap) + TINY)


def _neighbourhood(
    f: CBFFilter, state: FlockState, seg: Vec, rows: Array | None, nidx: Array
) -> tuple[Vec, Vec, Vec, Vec, Vec]:
    """``p, v, s`` of agents ``rows (B, m)`` (all when None) and ``npos, nseg`` of their
    slots ``nidx (B, m, K)``, on components."""
    pos, vel = planar.planes(state.pos), planar.planes(state.vel)
    take = jax.vmap(lambda x, r: x[r])
    if rows is None:
        p, v, s = pos, vel, seg
    else:
        p, v, s = (tuple(take(x, rows) for x in y) for y in (pos, vel, seg))
    npos = tuple(take(x, nidx) for x in pos)
    nseg = tuple(take(x, nidx) for x in seg)
    return p, v, s, npos, nseg


def check_nominals(
    f: CBFFilter,
    state: FlockState,
    a0: Array,
    idx: Array,
    k: int,
    wind: Array | None = None,
) -> tuple[Array, Array]:
    """The exact check of every agent's bounded nominal ``a0 (B, n, d)`` at once (with
    the disturbance estimate ``wind (B, n, d)`` added, when given).

    ``idx (B, n, K')``: the kNN slots, nearest first, ``K' >= k``; the first ``k`` are
    the agent's constraints and slot ``k`` (when ``K' > k``) is the first agent left
    out. Returns ``ok (B, n)``, the nominal meets every constraint (what
    the reference's ``agent_filter(..., check_only=True)`` returns), and ``uncertified (B, n)``, the
    first agent left out could matter within this step (assumption 2).
    """
    seg = braking_segment(planar.planes(state.vel), f)  # every agent's segment, once
    p, v, s, npos, nseg = _neighbourhood(f, state, seg, None, idx[..., :k])
    if idx.shape[-1] > k:
        take = jax.vmap(lambda x, r: x[r])
        last = planar.sub(p, tuple(take(x, idx[..., k]) for x in p))
        need = _certified_reach(f, jnp.sqrt(planar.dot(v, v)))
        uncertified = jnp.sqrt(planar.dot(last, last)) <= need
    else:
        uncertified = jnp.zeros(state.pos.shape[:2], bool)
    w = None if wind is None else planar.planes(wind)
    hard, pred = _agent_constraints(f, state, (p, v, s), npos, nseg, w)(planar.planes(a0))
    return jnp.all(hard >= -ROUND_OFF, axis=-1) & (pred >= 0.0), uncertified


def solve_agents(
    f: CBFFilter,
    state: FlockState,
    rows: Array,
    nidx: Array,
    a_nom: Array,
    wind: Array | None = None,
) -> tuple[Array, Array]:
    """The filtered accelerations ``(B, m, d)`` and flags ``(B, m, 4)`` of agents ``rows
    (B, m)`` with slots ``nidx (B, m, K)`` and nominals ``a_nom (B, m, d)``: what
    the reference's ``agent_filter`` computes, on components (one fused pass per stage).

    Linearise at the bounded nominal, solve the QP (:func:`_dual_qp`), then check the
    candidates exactly and keep the closest that meets every hard constraint (then
    the predator's); braking is the last resort. Flags as in ``agent_filter``:
    (modified, |acc - a_nom|, braking chosen, infeasible).
    """
    seg = braking_segment(planar.planes(state.vel), f)
    p, v, s, npos, nseg = _neighbourhood(f, state, seg, rows, nidx)
    w = None if wind is None else planar.planes(wind)
    values = _agent_constraints(f, state, (p, v, s), npos, nseg, w)

    def g_all(a: Vec) -> Array:
        hard, pred = values(a)
        return jnp.concatenate([hard, pred[..., None]], -1)

    a0 = planar.planes(bound_norm(a_nom, f.amax))
    g0 = g_all(a0)
    # Each agent's values depend on its own acceleration only: one forward pass per
    # axis gives every agent's Jacobian (jacfwd in the reference).
    jac = []
    for c in range(f.dim):
        tangent = tuple(jnp.ones_like(x) if i == c else jnp.zeros_like(x) for i, x in enumerate(a0))
        jac.append(jax.jvp(g_all, (a0,), (tangent,))[1])
    active = g0 < UNCONSTRAINED / 2
    G = tuple(jnp.where(active, -j, 0.0) for j in jac)
    lin = jac[0] * a0[0][..., None]
    for j, x in zip(jac[1:], a0[1:], strict=True):
        lin = lin + j * x[..., None]
    b = jnp.where(active, g0 - lin - 1e-3, UNCONSTRAINED)
    a_qp = _dual_qp(a0, G, b, f.amax, f.iterations)

    brake = tuple(-x for x in planar.bound(tuple(x / f.hold for x in v), f.brake_amax))
    if w is not None:  # the command that makes the plant brake: the estimate cancelled
        brake = planar.sub(brake, w)
    cands = [a0, a_qp]
    cands += [
        planar.add(brake, planar.scale(planar.sub(a_qp, brake), t)) for t in (0.75, 0.5, 0.25)
    ]
    cands.append(brake)
    if f.predator and state.pred_pos.shape[1] > 0:
        # Out of the predator's way: away from it, and sideways off its line of travel.
        first = (1.0,) + (0.0,) * (f.dim - 1)
        pp, pv = planar.planes(state.pred_pos[:, :1]), planar.planes(state.pred_vel[:, :1])
        rel = planar.sub(p, pp)
        n0 = planar.unit(rel, first)
        u_p = planar.unit(tuple(jnp.broadcast_to(x, rel[0].shape) for x in pv), n0)
        side = planar.unit(planar.sub(rel, planar.scale(u_p, planar.dot(rel, u_p))), n0)
        lateral = planar.unit(planar.add(side, n0), n0)
        cands += [
            planar.scale(n0, f.amax),
            planar.scale(side, f.amax),
            planar.scale(lateral, f.amax),
        ]
    C = tuple(jnp.stack([c[i] for c in cands], -1) for i in range(f.dim))  # (B, m, NC)
    hard, pred = values(C)
    hard_ok = jnp.all(hard >= -ROUND_OFF, axis=-1)
    pred_ok = pred >= 0.0
    diff = planar.sub(C, tuple(x[..., None] for x in a0))
    dist2 = planar.dot(diff, diff)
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


def _dual_qp(a0: Vec, G: Vec, b: Array, amax: float, iterations: int) -> Vec:
    """Approximately ``argmin |a - a0|^2`` s.t. ``G a <= b``, ``|a| <= amax`` per agent, by
    accelerated projected gradient ascent on the dual (the reference's ``dual_qp``, whose
    docstring derives it) on components: ``a0`` ``(B, m)`` each, rows ``G`` ``(B, m, L)``
    each, ``b (B, m, L)``; the same iteration, every agent at once."""
    sq = planar.dot(G, G)
    ok = sq > 1e-18  # |G_i| > 1e-9
    norm = jnp.sqrt(jnp.maximum(sq, 1e-18))
    G = tuple(jnp.where(ok, x / norm, 0.0) for x in G)
    b = jnp.where(ok, b / norm, jnp.abs(b))
    gram = planar.dot(tuple(x[..., :, None] for x in G), tuple(x[..., None, :] for x in G))
    step = 1.0 / (jnp.max(jnp.sum(jnp.abs(gram), -1), -1) + 1e-9)  # (B, m): Gershgorin

    def primal(lam: Array) -> Vec:
        return planar.bound(
            tuple(a - jnp.sum(g * lam, -1) for a, g in zip(a0, G, strict=True)), amax
        )

    def body(i: int, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        lam, y = carry
        u = primal(y)
        grad = planar.dot(G, tuple(x[..., None] for x in u)) - b
        new = jnp.maximum(y + step[..., None] * grad, 0.0)
        y = new + (i / (i + 3.0)) * (new - lam)
        return new, y

    lam0 = jnp.zeros_like(b)
    lam, _ = jax.lax.fori_loop(0, iterations, body, (lam0, lam0))
    return primal(lam)


def _predator_value(
    f: CBFFilter, p: Vec, v: Vec, ps: list[Vec], v3: Vec, state: FlockState, ndim: int
) -> Array:
    """The predator's constraint value ``(B, n)`` (>= 0 holds) for substeps ``ps`` and
    final velocity ``v3`` (as ``constraints`` in the reference's ``agent_filter``)."""
    # The predator (B, 1, ...): broadcast against the agents' (B, m[, C]).
    shape = (state.batch,) + (1,) * (ndim - 1)
    ppos = tuple(x.reshape(shape) for x in planar.planes(state.pred_pos[:, 0]))
    pvel = tuple(x.reshape(shape) for x in planar.planes(state.pred_vel[:, 0]))
    dp = f.dpred_min + f.margin
    first = (1.0,) + (0.0,) * (f.dim - 1)
    rel = planar.sub(p, ppos)
    sq = planar.dot(rel, rel)
    d0 = jnp.where(sq > TINY, jnp.sqrt(jnp.maximum(sq, TINY)), 0.0)
    n0 = planar.unit(rel, first)
    c0 = -planar.dot(n0, planar.sub(v, pvel))
    h_pred = d0 - dp - f.pred_headway * jnp.maximum(c0, 0.0)
    rhs_pred = (1.0 - f.pred_gamma) * h_pred
    steps = jnp.arange(1, f.eta + 1, dtype=jnp.float32)
    t_hat = steps * f.dt
    r_hat = f.dt**2 * f.pred_amax * steps * (steps + 1) / 2.0
    dists = []
    for s, q in enumerate(ps):
        gap = planar.sub(q, planar.add(ppos, planar.scale(pvel, t_hat[s])))
        dists.append(jnp.sqrt(planar.dot(gap, gap) + TINY) - r_hat[s])
    n3 = planar.unit(gap, n0)
    c3 = -planar.dot(n3, planar.sub(v3, pvel)) + f.hold * f.pred_amax
    h3 = dists[-1] - dp - f.pred_headway * jnp.maximum(c3, 0.0)
    low = dists[0]
    for x in dists[1:]:
        low = jnp.minimum(low, x)
    return jnp.minimum(low - dp, h3 - rhs_pred)
