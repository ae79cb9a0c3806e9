r"""Centralized and distributed MPC (paper Sec. II-A, Eq. 5-8, 10; SPEC section 3).

**CMPC** optimises all agents' acceleration sequences of each flock jointly against the
flock-wide objective (J1-J4, chosen by the scenario), predicting the agents with the
point-mass model and the predator with its known pursuit rule (or constant velocity).
**DMPC** gives every agent its own problem over its own sequence and its N nearest
neighbours, predicted at zero acceleration (constant velocity); all agents' problems
of all flocks are solved at once.

.. math::
    \min_{|a(k+t|k)| \le \bar a} \sum_{t=1}^{T} J(p(k+t \mid k))
        + \lambda \sum_{t=0}^{T-1} \|a(k+t \mid k)\|^2

Both solve by projected gradient descent (:mod:`neuroflock.controllers.solver`),
warm-started from the previous solution shifted by one control step (the last step
repeated).

Implementation (why it is fast):

- positions, velocities and accelerations are stored as one plane per spatial
  component (``x`` and ``y`` arrays of shape ``(T, B, n)``, not ``(T, B, n, 2)``
  pairs), so every pairwise quantity is a dense ``(T, B, n, n)`` array vectorised
  along agents;
- the prediction is a ``lax.scan`` over the T control steps with the eta time steps
  unrolled inside (XLA on CPU compiles an unrolled, stacked horizon several times
  slower);
- the gradient is derived by hand: the stage costs' analytic gradients, then a reverse
  sweep through the bounded double integrator (and, for CMPC's pursuing predator,
  through its rule); pair-term gradients are summed into one weight matrix ``w`` and
  applied as ``p_i sum_j w_ij - (w p)_i`` (a matrix-vector product, cheaper for XLA on
  CPU than reducing ``w_ij (p_i - p_j)`` over ``j``, and insensitive to its YNNPACK
  fusions). ``jax.grad`` of the reference objective
  (:mod:`neuroflock.costs.objectives`) is the test oracle (``tests/test_mpc.py``) and
  the ``gradient = "autodiff"`` option.

The decision variable ``x`` of both controllers is ``(T, d, B, n)``: control step,
component, flock, agent (the horizon leads: it is scanned over). CMPC has one problem
per flock (costs ``(B,)``); DMPC one per agent (costs ``(B, n)``). The prediction omits
the plant's acceleration bound: the solver keeps every acceleration inside the amax
ball, where the bound is the identity.

The open choices (r, separation in J2-J4, penalty form, solver rule, step, decay,
iterations) are calibrated in closed loop; the values and one-line reasons are in the
field docstrings of :class:`neuroflock.core.config.MPCConfig`, the measurements in
``docs/mpc.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.controllers.solver import SolverSettings, autodiff, solve
from neuroflock.core.config import MPCConfig, RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.neighbors import gather, knn
from neuroflock.core.state import Array, FlockState
from neuroflock.costs import terms
from neuroflock.costs.objectives import CostWeights, agent_horizon_cost, horizon_cost
from neuroflock.plants.point_mass import PointMass, point_mass_substeps
from neuroflock.scenarios import Scenario
from neuroflock.scenarios.obstacles import FAR, signed_distance_and_closest
from neuroflock.scenarios.predator import pursuit_acceleration

Vec = tuple[Array, ...]
"""One array per spatial component (the planar layout), all of the same shape."""

GRADIENTS: tuple[str, ...] = ("analytic", "autodiff")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MPCCarry:
    """Carried between control steps: the last solution and solver diagnostics.

    ``x``: the acceleration sequences ``(T, d, B, n)`` (length / time^2);
    ``cost``: final objective per problem (CMPC ``(B,)``; DMPC ``(B, n)``);
    ``iterations``: iterations the solver ran in the last control step.
    """

    x: Array
    cost: Array
    iterations: Array


class Context(NamedTuple):
    """Everything one control step's objective needs, in the planar layout.

    ``p0``, ``v0``: agents now, ``(B, n)`` per component; ``pred``: the predator's
    position, velocity and last acceleration, ``(B, P)`` per component (P = 0 or 1);
    ``obstacles``: ``(B, M, 6)``; ``target``: ``(B,)`` per component; ``nbr``: DMPC's
    neighbours predicted at constant velocity, ``(T, B, n, N)`` per component (empty
    for CMPC).
    """

    p0: Vec
    v0: Vec
    pred: tuple[Vec, Vec, Vec]
    obstacles: Array
    target: Vec
    nbr: Vec


def planes(a: Array) -> Vec:
    """``(..., d)`` -> one ``(...)`` array per component."""
    return tuple(a[..., k] for k in range(a.shape[-1]))


def _dot(a: Vec, b: Vec) -> Array:
    out = a[0] * b[0]
    for ak, bk in zip(a[1:], b[1:], strict=True):
        out = out + ak * bk
    return out


def _add(a: Vec, b: Vec) -> Vec:
    return tuple(ak + bk for ak, bk in zip(a, b, strict=True))


def warm_start(x: Array) -> Array:
    """The previous solution ``(T, d, B, n)`` shifted by one control step.

    The applied first step is dropped and the last one repeated.
    """
    return jnp.concatenate([x[1:], x[-1:]], axis=0)


def _speed_bound(u: Vec, vmax: float) -> tuple[Array, Array, Array]:
    """``|u|^2``, whether ``|u| > vmax``, and the factor that rescales ``u`` to the bound."""
    usq = _dot(u, u)
    over = usq > vmax * vmax
    return usq, over, jnp.where(over, vmax * jax.lax.rsqrt(jnp.where(over, usq, 1.0)), 1.0)


def _substeps(p: Vec, v: Vec, a: Vec, dt: float, eta: int, vmax: float) -> tuple:
    """Hold ``a`` for ``eta`` semi-implicit Euler steps; returns ``(p, v, tape)``.

    The tape keeps only the unbounded velocities ``u``: the reverse sweep recomputes the
    rest (cheaper than storing it).
    """
    tape = []
    for _ in range(eta):
        u = tuple(vk + dt * ak for vk, ak in zip(v, a, strict=True))
        scale = _speed_bound(u, vmax)[2]
        v = tuple(uk * scale for uk in u)
        p = tuple(pk + dt * vk for pk, vk in zip(p, v, strict=True))
        tape.append(u)
    return p, v, tape


def _substeps_back(gp: Vec, gv: Vec, tape: list, dt: float, vmax: float) -> tuple[Vec, Vec, Vec]:
    """Reverse sweep of :func:`_substeps`: cotangents of ``(p, v)`` after -> before, and ``a``.

    The speed bound ``v = vmax u / |u|`` (when ``|u| > vmax``) has the symmetric Jacobian
    ``vmax / |u| (I - u u^T / |u|^2)``.
    """
    ga = None
    for u in reversed(tape):
        usq, over, scale = _speed_bound(u, vmax)
        gvp = tuple(gvk + dt * gpk for gvk, gpk in zip(gv, gp, strict=True))
        coef = jnp.where(over, _dot(u, gvp) / jnp.where(over, usq, 1.0), 0.0)
        gv = tuple(scale * (g - coef * uk) for g, uk in zip(gvp, u, strict=True))
        ga = gv if ga is None else _add(ga, gv)
    return gp, gv, tuple(dt * g for g in ga)


def rollout(p0: Vec, v0: Vec, acc: Vec, plant: PointMass) -> tuple[Vec, Any]:
    """Agents' positions at the end of each control step and the reverse-sweep tape.

    A ``lax.scan`` over the horizon: XLA compiles an unrolled, stacked horizon far worse.

    Args:
      p0, v0: ``(..., n)`` per component (length, length / time).
      acc: ``(T, ..., n)`` per component, each vector inside the amax ball.
    Returns:
      ``(P, tape)`` with ``P`` ``(T, ..., n)`` per component.
    """

    def body(c: tuple, a: Vec) -> tuple:
        p, v, tape = _substeps(*c, a, plant.dt, plant.eta, plant.vmax)
        return (p, v), (p, tape)

    _, (P, tape) = jax.lax.scan(body, (p0, v0), acc)
    return P, tape


def rollback(G: Vec, tape: Any, plant: PointMass) -> Vec:
    """Gradient wrt the accelerations ``(T, ..., n)`` given ``G = dC/dP`` ``(T, ..., n)``."""

    def body(c: tuple, inp: tuple) -> tuple:
        gp, gv = c
        g, tp = inp
        gp, gv, ga = _substeps_back(_add(gp, g), gv, tp, plant.dt, plant.vmax)
        return (gp, gv), ga

    zero = tuple(jnp.zeros_like(g[0]) for g in G)
    return jax.lax.scan(body, (zero, zero), (G, tape), reverse=True)[1]


def _penalty(s: Array, form: str) -> tuple[Array, Array]:
    """Penalty ``P(s)`` of the summed squared violations ``s`` and its slope ``dP/ds``.

    Same forms as :func:`neuroflock.costs.terms.penalty`; the exact form's slope is 0 at
    ``s = 0`` (where ``ds`` is 0 too), so the gradient is finite everywhere.
    """
    if form == "smooth":
        return s, jnp.ones_like(s)
    if form == "eps":
        e = terms.PENALTY_EPS
        root = jnp.sqrt(s + e * e)
        return root - e, 0.5 / root
    pos = s > 0.0
    root = jnp.sqrt(jnp.where(pos, s, 1.0))
    return jnp.where(pos, root, 0.0), jnp.where(pos, 0.5 / root, 0.0)


def _violation(d2: Array, limit: float, mask: Array | None = None) -> tuple[Array, Array]:
    """Violations ``max(limit - |d|, 0)`` from squared distances, and their gradient weight.

    ``w`` is such that ``d(viol^2) / d(diff) = w * diff``.

    Coincident points (``d2 = 0``) violate by ``limit`` with a zero gradient, as the safe
    norm of :mod:`neuroflock.costs.terms` does.
    """
    close = d2 < limit * limit
    if mask is not None:
        close = close & mask
    inv = jax.lax.rsqrt(jnp.where(close & (d2 > 0.0), d2, 1.0))
    viol = jnp.where(close, limit - d2 * jnp.where(d2 > 0.0, inv, 0.0), 0.0)
    # d viol^2 = 2 viol d viol, d |diff| / d diff = diff / |diff|.
    w = jnp.where(close & (d2 > 0.0), -2.0 * viol * inv, 0.0)
    return viol, w


def _separation(d2: Array, w: CostWeights, mask: Array | None = None) -> tuple[Array, Array]:
    """J_sep's pair terms and their gradient weight ``wp`` (``d term / d diff = wp diff``).

    ``omega`` is applied to both; pairs closer than ``r`` (and inside ``mask``) count.
    """
    r2 = w.r * w.r
    inside = d2 < r2
    if mask is not None:
        inside = inside & mask
    inv = 1.0 / jnp.maximum(d2, terms.D2_FLOOR)
    sep = jnp.where(inside, inv - (1.0 / r2 if w.smooth_cutoff else 0.0), 0.0)
    wp = jnp.where(inside & (d2 > terms.D2_FLOOR), -2.0 * w.omega * inv * inv, 0.0)
    return w.omega * sep, wp


def obstacle_distance(px: Array, py: Array, obstacles: Array) -> tuple[Array, Array, Array]:
    """Signed distance of 2D points to every obstacle and its gradient, planar layout.

    Same encoding and values as
    :func:`neuroflock.scenarios.obstacles.signed_distance_and_closest` (circles,
    rotated rectangles, padding rows at :data:`FAR` with zero gradient).

    Args:
      px, py: ``(...)`` point coordinates (length).
      obstacles: ``(..., M, 6)``, leading axes broadcasting against ``px``'s.
    Returns:
      ``(dist, gx, gy)`` each ``(..., M)``: signed distance (negative inside) and its
      gradient wrt the point.
    """
    kind, cx, cy, p1, p2, th = (obstacles[..., k] for k in range(6))
    pad = kind < -0.5
    rect = kind > 0.5
    dx = px[..., None] - cx
    dy = py[..., None] - cy
    tiny = float(jnp.finfo(dx.dtype).tiny)
    # Circle: |p - c| - r, gradient the unit vector (zero at the centre).
    sq = dx * dx + dy * dy
    nz = sq > tiny
    inv = jax.lax.rsqrt(jnp.where(nz, sq, 1.0))
    dist_c = jnp.where(nz, sq * inv, 0.0) - p1
    gcx = jnp.where(nz, dx * inv, 0.0)
    gcy = jnp.where(nz, dy * inv, 0.0)
    # Rectangle in its local frame q = R^T (p - c); e > 0 beyond a pair of faces.
    cos, sin = jnp.cos(th), jnp.sin(th)
    qx = cos * dx + sin * dy
    qy = -sin * dx + cos * dy
    ex = jnp.abs(qx) - p1
    ey = jnp.abs(qy) - p2
    mx, my = jnp.maximum(ex, 0.0), jnp.maximum(ey, 0.0)
    osq = mx * mx + my * my
    onz = osq > tiny
    oinv = jax.lax.rsqrt(jnp.where(onz, osq, 1.0))
    emax = jnp.maximum(ex, ey)
    dist_r = jnp.where(onz, osq * oinv, 0.0) + jnp.minimum(emax, 0.0)
    inside = emax < 0.0
    dex = jnp.where(onz, mx * oinv, 0.0) + jnp.where(inside & (ex > ey), 1.0, 0.0)
    dey = jnp.where(onz, my * oinv, 0.0) + jnp.where(inside & (ey > ex), 1.0, 0.0)
    gqx = jnp.sign(qx) * dex
    gqy = jnp.sign(qy) * dey
    grx = cos * gqx - sin * gqy
    gry = sin * gqx + cos * gqy
    dist = jnp.where(pad, FAR, jnp.where(rect, dist_r, dist_c))
    gx = jnp.where(pad, 0.0, jnp.where(rect, grx, gcx))
    gy = jnp.where(pad, 0.0, jnp.where(rect, gry, gcy))
    return dist, gx, gy


def _obstacle_terms(P: Vec, obstacles: Array, dmin: float) -> tuple[Array, Vec]:
    """Squared obstacle violations summed over obstacles and their gradient wrt ``P``.

    ``P``: ``(T, B, n)`` per component; ``obstacles``: ``(B, M, 6)``. Returns ``(T, B, n)``.
    """
    dist, gx, gy = obstacle_distance(P[0], P[1], obstacles[:, None])
    viol = jnp.maximum(dmin - dist, 0.0)
    w = -2.0 * viol
    return jnp.sum(viol * viol, axis=-1), (jnp.sum(w * gx, axis=-1), jnp.sum(w * gy, axis=-1))


def _predator_terms(P: Vec, Q: Vec, dpred: float) -> tuple[Array, Vec, Vec]:
    """Agent-predator violations ``s (T, B, n)`` summed over predators, ``ds/dP``, ``ds/dQ``.

    ``P``: agents ``(T, B, n)``; ``Q``: predators ``(T, B, P)`` per component.
    """
    diff = tuple(p[..., :, None] - q[..., None, :] for p, q in zip(P, Q, strict=True))
    viol, w = _violation(_dot(diff, diff), dpred)
    wd = tuple(w * dk for dk in diff)
    return (
        jnp.sum(viol * viol, axis=-1),
        tuple(jnp.sum(x, axis=-1) for x in wd),
        tuple(-jnp.sum(x, axis=-2) for x in wd),
    )


def _constant_velocity(p: Vec, v: Vec, horizon: int, cdt: float) -> Vec:
    """Positions ``(T, ...)`` after each control step at constant velocity, from ``(...)``."""
    steps = cdt * jnp.arange(1, horizon + 1, dtype=p[0].dtype)
    steps = steps.reshape(horizon, *(1,) * p[0].ndim)
    return tuple(pk + steps * vk for pk, vk in zip(p, v, strict=True))


@dataclass(frozen=True)
class _MPCBase:
    """Fields and helpers shared by CMPC and DMPC (hashable static config)."""

    plant: PointMass
    """Prediction model (the point mass, whatever plant flies the agents)."""
    scenario: Scenario
    weights: CostWeights
    horizon: int
    solver: SolverSettings
    warm_start: bool
    gradient: str = "analytic"
    """``analytic`` (hand-derived, fast) or ``autodiff`` (``jax.vjp`` of the reference)."""
    cohesion: float = 1.0
    """Weight of J_cohes: 1 in every paper objective (0 makes CMPC separable: tests)."""
    separation_all: bool = False
    """Keep J1's ``omega J_sep`` in J2-J4 too (paper Eq. 10b-d drop it)."""

    def init(self, params: Any, state: FlockState) -> MPCCarry:
        b, n, d = state.pos.shape
        return MPCCarry(
            jnp.zeros((self.horizon, d, b, n), state.pos.dtype),
            jnp.zeros(self._cost_shape(b, n), state.pos.dtype),
            jnp.array(0),
        )

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        raise NotImplementedError

    def context(self, state: FlockState) -> Context:
        """The control step's :class:`Context` of ``state``."""
        return Context(
            p0=planes(state.pos),
            v0=planes(state.vel),
            pred=(planes(state.pred_pos), planes(state.pred_vel), planes(state.pred_acc)),
            obstacles=state.obstacles,
            target=planes(state.target),
            nbr=(),
        )

    def value_and_grad(self, x: Array, ctx: Context) -> tuple[Array, Array]:
        """Per-problem objective of ``x (T, d, B, n)`` and its gradient (hand-derived)."""
        acc = tuple(x[:, k] for k in range(x.shape[1]))
        P, tape = rollout(ctx.p0, ctx.v0, acc, self.plant)
        val, G = self._stage(P, ctx)
        g = rollback(G, tape, self.plant)
        lam = self.weights.lam
        effort = _dot(acc, acc)
        grad = jnp.stack([gk + 2.0 * lam * ak for gk, ak in zip(g, acc, strict=True)], axis=1)
        return val + lam * self._problem_sum(effort), grad

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        raise NotImplementedError

    def _problem_sum(self, a: Array) -> Array:
        raise NotImplementedError

    def reference_cost(self, x: Array, state: FlockState) -> Array:
        raise NotImplementedError

    def step(self, params: Any, state: FlockState, carry: MPCCarry) -> tuple[Array, MPCCarry]:
        """Solve this control step's problems; the first accelerations ``(B, n, d)``."""
        x0 = warm_start(carry.x) if self.warm_start else jnp.zeros_like(carry.x)
        if self.gradient == "autodiff":
            fg = autodiff(lambda x: self.reference_cost(x, state))
        else:
            ctx = self.context(state)
            fg = lambda x: self.value_and_grad(x, ctx)  # noqa: E731
        sol = solve(fg, x0, self.solver)
        acc = jnp.transpose(sol.x[0], (1, 2, 0))
        return acc, MPCCarry(sol.x, sol.cost, sol.iterations)


@dataclass(frozen=True)
class CMPC(_MPCBase):
    """Centralized MPC over each whole flock; costs per flock ``(B,)``."""

    predator_model: str = "pursuit"
    predator_vmax: float = 2.5
    predator_amax: float = 1.875
    name: str = "cmpc"

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        return (b,)

    def _problem_sum(self, a: Array) -> Array:
        return jnp.sum(a, axis=(0, 2))

    def _predator(self, P: Vec, ctx: Context) -> tuple[Vec, Any]:
        """Predicted predator positions ``(T, B, P)`` and the pursuit rule's tape."""
        pp, pv, pa = ctx.pred
        plant = self.plant
        if self.predator_model == "constant_velocity":
            return _constant_velocity(pp, pv, self.horizon, plant.eta * plant.dt), None
        # The rule chases the centroid of the agents at the start of each step.
        cent = tuple(
            jnp.concatenate(
                [jnp.mean(q, axis=-1, keepdims=True)[None], jnp.mean(p[:-1], -1, keepdims=True)]
            )
            for q, p in zip(ctx.p0, P, strict=True)
        )  # (T, B, 1)

        def body(c: tuple, cen: Vec) -> tuple:
            pp, pv, pa = c
            delta = tuple(ck - q for ck, q in zip(cen, pp, strict=True))
            dsq = _dot(delta, delta)
            nz = dsq > 1e-12
            inv = jax.lax.rsqrt(jnp.where(nz, dsq, 1.0))
            amax = self.predator_amax
            a = tuple(jnp.where(nz, amax * dk * inv, ak) for dk, ak in zip(delta, pa, strict=True))
            pp, pv, sub = _substeps(pp, pv, a, plant.dt, plant.eta, self.predator_vmax)
            return (pp, pv, a), (pp, (delta, nz, inv, sub))

        _, (Q, tape) = jax.lax.scan(body, (pp, pv, pa), cent)
        return Q, tape

    def _predator_back(self, GQ: Vec, tape: Any, n: int) -> Vec:
        """Pull ``dC/dQ`` back through the pursuit rule onto the agents: ``(T, B, 1)``."""

        def body(c: tuple, inp: tuple) -> tuple:
            gpp, gpv, carry = c
            gq, (delta, nz, inv, sub) = inp
            gpp, gpv, ga = _substeps_back(
                _add(gpp, gq), gpv, sub, self.plant.dt, self.predator_vmax
            )
            ga = _add(ga, carry)
            # a = amax delta / |delta| (Jacobian amax / |delta| (I - dhat dhat^T)), or the
            # previous acceleration when delta vanishes.
            proj = _dot(delta, ga) * inv * inv
            amax = self.predator_amax
            gdelta = tuple(
                jnp.where(nz, amax * inv * (g - proj * dk), 0.0)
                for g, dk in zip(ga, delta, strict=True)
            )
            carry = tuple(jnp.where(nz, 0.0, g) for g in ga)
            gpp = tuple(g - gd for g, gd in zip(gpp, gdelta, strict=True))
            gc = tuple(jnp.sum(gd, axis=-1, keepdims=True) / n for gd in gdelta)
            return (gpp, gpv, carry), gc

        zero = tuple(jnp.zeros_like(g[0]) for g in GQ)
        gc = jax.lax.scan(body, (zero, zero, zero), (GQ, tape), reverse=True)[1]
        # Step t's centroid is that of P[t - 1]; step 0's is the constant p0.
        return tuple(jnp.concatenate([g[1:], jnp.zeros_like(g[:1])]) for g in gc)

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        """Sum over the horizon of J_k ``(B,)`` and its gradient wrt ``P (T, B, n)``."""
        w, sc = self.weights, self.scenario
        n = P[0].shape[-1]
        val = jnp.zeros(P[0].shape[1], P[0].dtype)
        G = tuple(jnp.zeros_like(p) for p in P)
        # Positions relative to the centroid: the cohesion term's, and better conditioned for
        # the pair terms far from the origin.
        c = tuple(p - jnp.mean(p, axis=-1, keepdims=True) for p in P)
        if self.cohesion:
            # J_cohes = 2/(n(n-1)) sum_{i<j} |p_ij|^2 = 2/(n-1) sum_i |p_i - mean p|^2.
            k = 2.0 * self.cohesion / (n - 1)
            val = val + k * jnp.sum(_dot(c, c), axis=(0, 2))
            G = tuple(g + 2.0 * k * ck for g, ck in zip(G, c, strict=True))
        # Full (n, n) pair matrices: each unordered pair appears twice (halve the value).
        # All pair terms' gradients are summed into one weight matrix, reduced once.
        diff = tuple(p[..., :, None] - p[..., None, :] for p in c)  # (T, B, n, n)
        d2 = _dot(diff, diff)
        off = ~jnp.eye(n, dtype=bool)
        pair_w = None
        if sc.objective == "J1" or self.separation_all:
            sep, pair_w = _separation(d2, w, off)
            val = val + 0.5 * jnp.sum(sep, axis=(0, 2, 3))
        if sc.objective != "J1":
            viol, wv = _violation(d2, w.dmin, off)
            s = 0.5 * jnp.sum(viol * viol, axis=(-2, -1))  # (T, B)
            ds: Vec = tuple(jnp.zeros_like(p) for p in P)
            if sc.has_obstacles:
                so, dso = _obstacle_terms(P, ctx.obstacles, w.dmin)
                s = s + jnp.sum(so, axis=-1)
                ds = _add(ds, dso)
            if sc.has_predator:
                Q, ptape = self._predator(P, ctx)
                sp, dsp, dsq = _predator_terms(P, Q, w.dpred_min)
                s = s + jnp.sum(sp, axis=-1)
                ds = _add(ds, dsp)
            pen, slope = _penalty(s, w.penalty_form)
            val = val + w.rho * jnp.sum(pen, axis=0)
            k = w.rho * slope[..., None]
            wv = k[..., None] * wv
            pair_w = wv if pair_w is None else pair_w + wv
            G = tuple(g + k * d for g, d in zip(G, ds, strict=True))
            if sc.has_predator and ptape is not None:
                GQ = tuple(k * d for d in dsq)
                G = _add(G, self._predator_back(GQ, ptape, n))
        # sum_j w_ij (p_i - p_j) = p_i sum_j w_ij - (w p)_i: a matrix-vector product is
        # cheaper for XLA on CPU than reducing w_ij (p_i - p_j) over j.
        wsum = jnp.sum(pair_w, axis=-1)
        G = tuple(
            g + p * wsum - jnp.einsum("tbij,tbj->tbi", pair_w, p) for g, p in zip(G, c, strict=True)
        )
        if sc.has_target:
            gd = tuple(p - g[:, None] for p, g in zip(P, ctx.target, strict=True))
            val = val + (w.omega_t / n) * jnp.sum(_dot(gd, gd), axis=(0, 2))
            G = tuple(g + (2.0 * w.omega_t / n) * dk for g, dk in zip(G, gd, strict=True))
        return val, G

    def reference_cost(self, x: Array, state: FlockState) -> Array:
        """The same objective from :func:`neuroflock.costs.objectives.horizon_cost` ``(B,)``.

        ``x``: ``(T, d, B, n)``. Differentiable with ``jax.grad``: the test oracle.
        """
        sc = self.scenario
        xr = jnp.transpose(x, (2, 0, 3, 1))  # (B, T, n, d)

        def one(xb, pos, vel, pp, pv, pa, obstacles, target):
            ps, _ = self.plant.predict(pos, vel, xb)  # (T, n, d)
            kw = {}
            if sc.has_obstacles:
                kw["obs_dist"] = signed_distance_and_closest(ps, obstacles[None])[0]
            if sc.has_predator:
                kw["pred_pos"] = self._reference_predator(pos, ps, pp, pv, pa)
            if sc.has_target:
                kw["target"] = target
            cost = horizon_cost(sc.objective, ps, xb, self.weights, **kw)
            if self.separation_all and sc.objective != "J1":
                w = self.weights
                sep = terms.separation(ps, w.r, smooth=w.smooth_cutoff)
                cost = cost + w.omega * jnp.sum(sep, axis=-1)
            return cost

        s = state
        return jax.vmap(one)(
            xr, s.pos, s.vel, s.pred_pos, s.pred_vel, s.pred_acc, s.obstacles, s.target
        )

    def _reference_predator(self, pos0: Array, ps: Array, pp: Array, pv: Array, pa: Array) -> Array:
        """Predator positions ``(T, P, d)`` of one flock, with the library's own functions."""
        plant = self.plant
        if self.predator_model == "constant_velocity":
            steps = jnp.arange(1, self.horizon + 1, dtype=pp.dtype)[:, None, None]
            return pp + steps * plant.eta * plant.dt * pv
        starts = jnp.concatenate([pos0[None], ps[:-1]])

        def one(c, agents):
            p, v, a = c
            a = pursuit_acceleration(agents, p, a, self.predator_amax)
            p, v, _, _ = point_mass_substeps(
                p,
                v,
                a,
                dt=plant.dt,
                eta=plant.eta,
                vmax=self.predator_vmax,
                amax=self.predator_amax,
            )
            return (p, v, a), p

        return jax.lax.scan(one, (pp, pv, pa), starts)[1]


@dataclass(frozen=True)
class DMPC(_MPCBase):
    """Distributed MPC: every agent over its own sequence and N nearest neighbours.

    Costs per agent ``(B, n)``. Neighbours are chosen once per control step (the N
    nearest now) and predicted at zero acceleration, as is the predator.
    """

    neighbors: int = 5
    name: str = "dmpc"

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        return (b, n)

    def _problem_sum(self, a: Array) -> Array:
        return jnp.sum(a, axis=0)

    def _neighbours(self, state: FlockState) -> tuple[Array, Array]:
        """Neighbour positions and velocities ``(B, n, N, d)``."""
        idx = knn(state.pos, self.neighbors)
        return gather(state.pos, idx), gather(state.vel, idx)

    def context(self, state: FlockState) -> Context:
        cdt = self.plant.eta * self.plant.dt
        npos, nvel = self._neighbours(state)
        nbr = _constant_velocity(planes(npos), planes(nvel), self.horizon, cdt)  # (T, B, n, N)
        return super().context(state)._replace(nbr=nbr)

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        """Per-agent sum over the horizon of J^D ``(B, n)`` and its gradient wrt ``P``."""
        w, sc = self.weights, self.scenario
        diff = tuple(p[..., None] - q for p, q in zip(P, ctx.nbr, strict=True))  # (T, B, n, N)
        d2 = _dot(diff, diff)
        nn = diff[0].shape[-1]
        # Eq. 8's cohesion: 1/N sum_j |p_ij|^2.
        k = self.cohesion / nn
        stage = k * jnp.sum(d2, axis=-1)  # (T, B, n)
        pair_w = 2.0 * k * jnp.ones_like(d2)  # the cohesion term's
        if sc.objective == "J1" or self.separation_all:
            sep, wp = _separation(d2, w)
            stage = stage + jnp.sum(sep, axis=-1)
            pair_w = pair_w + wp
        if sc.objective != "J1":
            viol, wv = _violation(d2, w.dmin)
            s = jnp.sum(viol * viol, axis=-1)
            ds: Vec = tuple(jnp.zeros_like(p) for p in P)
            if sc.has_obstacles:
                so, dso = _obstacle_terms(P, ctx.obstacles, w.dmin)
                s = s + so
                ds = _add(ds, dso)
            if sc.has_predator:
                pp, pv, _ = ctx.pred
                Q = _constant_velocity(pp, pv, self.horizon, self.plant.eta * self.plant.dt)
                sp, dsp, _ = _predator_terms(P, Q, w.dpred_min)
                s = s + sp
                ds = _add(ds, dsp)
            pen, slope = _penalty(s, w.penalty_form)
            stage = stage + w.rho * pen
            k = w.rho * slope
            pair_w = pair_w + k[..., None] * wv
            G = tuple(k * d for d in ds)
        else:
            G = tuple(jnp.zeros_like(p) for p in P)
        G = tuple(g + jnp.sum(pair_w * dk, axis=-1) for g, dk in zip(G, diff, strict=True))
        if sc.has_target:
            gd = tuple(p - g[:, None] for p, g in zip(P, ctx.target, strict=True))
            stage = stage + w.omega_t * _dot(gd, gd)
            G = tuple(g + 2.0 * w.omega_t * dk for g, dk in zip(G, gd, strict=True))
        return jnp.sum(stage, axis=0), G

    def reference_cost(self, x: Array, state: FlockState) -> Array:
        """The same objective from :func:`~neuroflock.costs.objectives.agent_horizon_cost`.

        ``x``: ``(T, d, B, n)``; returns ``(B, n)``. The test oracle.
        """
        sc, plant = self.scenario, self.plant
        cdt = plant.eta * plant.dt
        npos, nvel = self._neighbours(state)
        steps = jnp.arange(1, self.horizon + 1, dtype=state.pos.dtype)
        nbr = npos[:, :, None] + steps[None, None, :, None, None] * cdt * nvel[:, :, None]
        xr = jnp.transpose(x, (2, 3, 0, 1))  # (B, n, T, d)
        ps, _ = plant.predict(state.pos, state.vel, jnp.moveaxis(xr, 2, 0))
        own = jnp.moveaxis(ps, 0, 2)  # (B, n, T, d)
        kw = {}
        if sc.has_obstacles:
            kw["obs_dist_i"] = signed_distance_and_closest(own, state.obstacles[:, None])[0]
        if sc.has_predator:
            pred = (
                state.pred_pos[:, None]
                + steps[None, :, None, None] * cdt * (state.pred_vel[:, None])
            )  # (B, T, P, d)
            kw["pred_pos"] = jnp.broadcast_to(pred[:, None], (*own.shape[:2], *pred.shape[1:]))
        if sc.has_target:
            kw["target"] = jnp.broadcast_to(state.target[:, None], own.shape[:2] + own.shape[-1:])
        cost = agent_horizon_cost(sc.objective, own, nbr, xr, self.weights, **kw)
        if self.separation_all and sc.objective != "J1":
            w = self.weights
            d2 = jnp.sum((own[..., None, :] - nbr) ** 2, axis=-1)  # (B, n, T, N)
            sep = terms.separation_pair_term(d2, w.r, smooth=w.smooth_cutoff)
            cost = cost + w.omega * jnp.sum(sep, axis=(-2, -1))
        return cost


def cost_weights(m: MPCConfig, cfg: RunConfig) -> CostWeights:
    """The objective's weights from an MPC config and the scenario's thresholds."""
    return CostWeights(
        omega=m.omega,
        r=m.r,
        smooth_cutoff=m.smooth_cutoff,
        rho=m.rho,
        penalty_form=m.penalty_form,
        omega_t=m.omega_t,
        lam=m.lam,
        dmin=cfg.scenario.dmin,
        dpred_min=cfg.scenario.dpred_min,
    )


def _common(m: MPCConfig, cfg: RunConfig, scenario: Scenario, problem_axes: tuple) -> dict:
    if m.gradient not in GRADIENTS:
        raise ConfigError(f"MPC gradient must be analytic or autodiff, got {m.gradient!r}")
    p = cfg.plant
    # MPC predicts with the point mass even when another plant flies the agents.
    plant = PointMass(dim=scenario.dim, dt=p.dt, eta=p.eta, vmax=p.vmax, amax=p.amax)
    solver = SolverSettings(
        rule=m.rule,
        iterations=m.iterations,
        step=m.step,
        decay=m.decay,
        tol=m.tol,
        amax=p.amax,
        vector_axis=1,
        problem_axes=problem_axes,
    )
    return dict(
        plant=plant,
        scenario=scenario,
        weights=cost_weights(m, cfg),
        horizon=m.horizon,
        solver=solver,
        warm_start=m.warm_start,
        gradient=m.gradient,
        separation_all=m.separation_all,
    )


@register_controller("cmpc")
def make_cmpc(cfg: RunConfig, scenario: Scenario) -> tuple[CMPC, tuple]:
    """CMPC from ``cfg.cmpc`` for ``scenario``."""
    m = cfg.cmpc
    f = cfg.scenario.predator_factor
    ctrl = CMPC(
        **_common(m, cfg, scenario, (2,)),
        predator_model=m.predator_model,
        predator_vmax=f * cfg.plant.vmax,
        predator_amax=f * cfg.plant.amax,
    )
    return ctrl, ()


@register_controller("dmpc")
def make_dmpc(cfg: RunConfig, scenario: Scenario) -> tuple[DMPC, tuple]:
    """DMPC from ``cfg.dmpc`` for ``scenario``."""
    m = cfg.dmpc
    ctrl = DMPC(
        **_common(m, cfg, scenario, (2, 3)),
        neighbors=min(m.neighbors, cfg.scenario.agents - 1),
    )
    return ctrl, ()
